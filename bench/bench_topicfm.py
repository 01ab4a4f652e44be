"""Benchmark TopicFM-fast / TopicFM+ inference: per-pair latency and peak memory, chunked vs full matrix.

Every (variant, size, mode, device) runs in a FRESH subprocess so that its peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own. Models use the full published widths
with random weights (seed 0); the inputs are a deterministic smooth random texture and a shifted
copy of it. ``chunked`` is the matcher's path (coarse matching without the dual-softmax matrix);
``full`` materialises the whole matrix as the authors' code does (baseline). Wall time and
process CPU time are both reported: on a shared machine the CPU time is the steadier figure.

    python bench/bench_topicfm.py                                  # everything below
    python bench/bench_topicfm.py --variants fast --sizes 1472x1104 --runs 3
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SIZES = ("640x480", "1200x896", "1472x1104")


def make_pair(width: int, height: int):
    """A deterministic textured image pair (1, 1, H, W) in [0, 1]: smooth noise and a shifted copy."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed(0)
    noise = torch.rand(1, 1, height // 4 + 8, width // 4 + 8, generator=gen)
    big = F.interpolate(noise, scale_factor=4, mode="bicubic", align_corners=False).clamp(0, 1)
    image0 = big[..., :height, :width].contiguous()
    image1 = big[..., 16 : height + 16, 24 : width + 24].contiguous()
    return image0, image1


def worker(
    variant: str, size: str, mode: str, device: str, runs: int, warmup: int, thr: float, threads: int | None
) -> dict:
    """Time one configuration in this process; return latency (median s) and peak memory."""
    import torch

    if threads:
        torch.set_num_threads(threads)

    sys.path.insert(0, str(REPO))
    from pipeline.topicfm.model import TopicFM, default_conf

    torch.manual_seed(0)
    width, height = (int(v) for v in size.split("x"))
    model = TopicFM(default_conf(variant)).eval().to(device)
    model.conf["match"]["thr"] = thr
    image0, image1 = (t.to(device) for t in make_pair(width, height))
    chunk = 1024 if mode == "chunked" else None
    use_fp16 = device == "cuda"
    times, cpu_times = [], []
    n_matches = 0
    for i in range(warmup + runs):
        if device == "cuda":
            torch.cuda.synchronize()
        start, cpu_start = time.perf_counter(), time.process_time()
        with torch.inference_mode(), torch.autocast(device, dtype=torch.float16, enabled=use_fp16):
            out = model({"image0": image0, "image1": image1}, chunk_size=chunk)
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
        n_matches = int(out["mconf"].numel())
    result = {
        "variant": variant,
        "size": size,
        "mode": mode,
        "device": device,
        "median_s": statistics.median(times),
        "median_cpu_s": statistics.median(cpu_times),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "matches": n_matches,
        "thr": thr,
        "threads": torch.get_num_threads(),
    }
    if device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def run_config(args: argparse.Namespace, variant: str, size: str, mode: str, device: str) -> dict | None:
    """Run one configuration in a fresh subprocess and parse its JSON line (None on failure)."""
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        "--variants",
        variant,
        "--sizes",
        size,
        "--modes",
        mode,
        "--devices",
        device,
        "--runs",
        str(args.runs),
        "--warmup",
        str(args.warmup),
        "--thr",
        str(args.thr),
    ] + (["--threads", str(args.threads)] if args.threads else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"FAILED {variant} {size} {mode} {device}: {proc.stderr.strip()[-500:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def markdown(results: list[dict]) -> str:
    """Markdown table, with the chunked path's speed-up and memory saving against the full baseline."""
    full = {(r["variant"], r["size"], r["device"]): r for r in results if r["mode"] == "full"}
    lines = [
        "| variant | size | device | mode | median s/pair | median CPU s/pair | peak RSS MB | peak CUDA MB"
        " | matches | speed-up vs full (wall / CPU) | RSS ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        base = full.get((r["variant"], r["size"], r["device"]))
        speed = (
            f"{base['median_s'] / r['median_s']:.2f}x / {base['median_cpu_s'] / r['median_cpu_s']:.2f}x"
            if base and r["mode"] == "chunked"
            else ""
        )
        ratio = f"{base['peak_rss_mb'] / r['peak_rss_mb']:.2f}x" if base and r["mode"] == "chunked" else ""
        cuda = f"{r['peak_cuda_mb']:.0f}" if "peak_cuda_mb" in r else ""
        lines.append(
            f"| {r['variant']} | {r['size']} | {r['device']} | {r['mode']} | {r['median_s']:.2f} | "
            f"{r['median_cpu_s']:.2f} | {r['peak_rss_mb']:.0f} | {cuda} | {r['matches']} | {speed} | {ratio} |"
        )
    return "\n".join(lines)


def main() -> None:
    """Parse arguments; as parent, run every configuration in a subprocess and print the table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["fast", "plus"], choices=["fast", "plus"])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES))
    parser.add_argument("--modes", nargs="+", default=["chunked", "full"], choices=["chunked", "full"])
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda when present")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--thr", type=float, default=0.25, help="coarse threshold (0: every row goes to pass 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        config = (args.variants[0], args.sizes[0], args.modes[0], args.devices[0])
        result = worker(*config, args.runs, args.warmup, args.thr, args.threads)
        print(json.dumps(result))
        return
    devices = args.devices
    if devices is None:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    results = []
    for device in devices:
        for variant in args.variants:
            for size in args.sizes:
                for mode in args.modes:
                    result = run_config(args, variant, size, mode, device)
                    if result is not None:
                        results.append(result)
                        print(json.dumps(result), file=sys.stderr, flush=True)
    print(markdown(results))


if __name__ == "__main__":
    main()
