"""Benchmark TopicFM-fast / TopicFM+ inference: the optimisation steps side by side, with match counts.

Modes (each (variant, size, mode, device) runs in a FRESH subprocess, so its peak RSS
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` is its own):

* ``raw``: the network as loaded, without :meth:`TopicFM.prepare_for_inference`: BatchNorm unfused,
  NCHW, no fused conv + GELU, the whole 1/2 fine map, topic maps computed, fp32. (The coarse
  matching and the chunked fine refinement are today's code in every mode.)
* ``after``: the matcher's fp32 path: ``prepare_for_inference()`` (BatchNorm folded into the
  convolutions, channels_last, each convolution and its GELU one oneDNN call), the fine map only on
  the tiles holding the matches' windows (when they are at most 70% of the map), no topic maps.
* ``bf16``: ``after`` under bfloat16 autocast (what ``precision: auto`` picks on an AMX /
  AVX-512 BF16 CPU); skipped on a CPU where torch runs no bf16 convolution.
* ``fp16``: ``after`` under float16 autocast, CUDA only (what ``precision: auto`` picks on a GPU with
  tensor cores).
* ``authors``: only with ``--authors-src PATH`` (a checkout of github.com/TruongKhang/TopicFM;
  nothing is downloaded): their ``src.models.topic_fm.TopicFM`` with the same weights, fp32. Their
  imports must resolve in this interpreter (einops, yacs, loguru, kornia 0.6.x, the version
  their requirements pin; ``timm`` is only imported by their ConvNeXt backbone, unused by TopicFM-fast
  and TopicFM+). The ``this / authors`` column is the issue's ratio.

Weights: published widths, random init (seed 0), every backbone convolution weight scaled by
``--weight-gain`` (default sqrt(6): PyTorch's default init shrinks the signal ~6x in variance per
conv + GELU, so unscaled random features are nearly constant and give no match at all, which
would leave the fine stage idle and overstate gains). With ``--thr 0.01`` (default) the smooth
random texture and its shifted copy (``make_pair``) give >10k matches at 1472x1104. Every row
prints its match count. Wall time and process CPU time are both reported: on a shared machine the
CPU time is the steadier figure.

``--agreement`` instead measures how far bf16 (and the fused fp32 path) lands from fp32: on the
authors' fixture pair with their small weights (``../shared/fixtures/topicfm_reference``, when
present) and on the textured pair with the scaled random weights at ``--sizes``: share of the
reference's coarse matches found again, and the median / max refined keypoint difference (px) over
those common matches.

    python bench/bench_topicfm.py                                   # fast, 640x480 + 1472x1104
    python bench/bench_topicfm.py --variants fast plus --sizes 1472x1104 --runs 2
    python bench/bench_topicfm.py --agreement --sizes 1472x1104
    python bench/bench_topicfm.py --authors-src ~/src/TopicFM --sizes 640x480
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
SIZES = ("640x480", "1472x1104")
MODES = ("raw", "after", "bf16", "fp16")
FIXTURES = REPO.parent / "shared" / "fixtures" / "topicfm_reference"
DEFAULT_GAIN = 6**0.5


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


def random_model(variant: str, gain: float, thr: float):
    """Published-width TopicFM, random weights (seed 0), backbone convolutions scaled by ``gain``."""
    import torch

    sys.path.insert(0, str(REPO))
    from pipeline.topicfm.model import TopicFM, default_conf

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = TopicFM(default_conf(variant)).eval()
    with torch.no_grad():
        for module in model.backbone.modules():
            if isinstance(module, torch.nn.Conv2d):
                module.weight.mul_(gain)
    model.conf["match"]["thr"] = thr
    return model


def authors_model(src: str, variant: str, state: dict, thr: float):
    """The authors' TopicFM from a local checkout ``src``, with our (identically named) weights."""
    sys.path.insert(0, str(Path(src).expanduser().resolve()))
    from src.config.default import get_cfg_defaults  # type: ignore[import-not-found]
    from src.models.topic_fm import TopicFM as AuthorsTopicFM  # type: ignore[import-not-found]
    from yacs.config import CfgNode  # the authors' config dependency

    def lower(cfg):  # their src.utils.misc.lower_config, without its other imports
        return {k.lower(): lower(v) for k, v in cfg.items()} if isinstance(cfg, CfgNode) else cfg

    cfg = get_cfg_defaults()
    coarse = cfg.MODEL.COARSE
    if variant == "fast":  # configs/megadepth_test_topicfmfast.py on the published defaults
        coarse.NHEAD, coarse.ATTENTION, coarse.N_TOPIC_TRANSFORMERS, coarse.N_SAMPLES = 2, "full", 1, 0
    else:
        coarse.NHEAD, coarse.ATTENTION, coarse.N_TOPIC_TRANSFORMERS, coarse.N_SAMPLES = 8, "linear", 2, 8
    cfg.MODEL.MATCH_COARSE.THR = thr
    cfg.MODEL.LOSS.FINE_TYPE = "sym_epi"
    model = AuthorsTopicFM(config=lower(cfg)["model"]).eval()
    model.load_state_dict(state, strict=True)
    return model


def build(mode: str, variant: str, gain: float, thr: float, device: str, authors_src: str | None = None):
    """(model, run) for a mode: ``run(image0, image1)`` returns the output dict (``mconf`` etc.)."""
    import torch

    model = random_model(variant, gain, thr)
    if mode == "authors":
        if not authors_src:
            raise ValueError("mode 'authors' needs --authors-src PATH")
        model = authors_model(authors_src, variant, model.state_dict(), thr).to(device)

        def run_authors(image0, image1):
            data = {"image0": image0, "image1": image1}
            with torch.inference_mode():
                model(data)
            return data

        return model, run_authors
    model = model.to(device)
    if mode == "raw":
        model.sparse_fine_max_share = 0.0  # the whole fine map
    else:
        model.prepare_for_inference()
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(mode, torch.float32)

    def run(image0, image1):
        with torch.inference_mode(), torch.autocast(device, dtype=dtype, enabled=dtype != torch.float32):
            return model({"image0": image0, "image1": image1}, with_topics=mode == "raw")

    return model, run


def worker(args: argparse.Namespace, variant: str, size: str, mode: str, device: str) -> dict:
    """Time one configuration in this process; return latency (median s), CPU time and peak memory."""
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    width, height = (int(v) for v in size.split("x"))
    _, run = build(mode, variant, args.weight_gain, args.thr, device, args.authors_src)
    image0, image1 = (t.to(device) for t in make_pair(width, height))
    times, cpu_times = [], []
    n_matches = 0
    for i in range(args.warmup + args.runs):
        if device == "cuda":
            torch.cuda.synchronize()
        start, cpu_start = time.perf_counter(), time.process_time()
        out = run(image0, image1)
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= args.warmup:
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
        "thr": args.thr,
        "weight_gain": args.weight_gain,
        "threads": torch.get_num_threads(),
    }
    if device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def run_config(args: argparse.Namespace, variant: str, size: str, mode: str, device: str) -> dict | None:
    """Run one configuration in a fresh subprocess and parse its JSON line (None on failure)."""
    cmd = [sys.executable, __file__, "--worker", "--variants", variant, "--sizes", size, "--modes", mode,
           "--devices", device, "--runs", str(args.runs), "--warmup", str(args.warmup), "--thr", str(args.thr),
           "--weight-gain", str(args.weight_gain)]
    cmd += ["--threads", str(args.threads)] if args.threads else []
    cmd += ["--authors-src", args.authors_src] if args.authors_src else []
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"FAILED {variant} {size} {mode} {device}: {proc.stderr.strip()[-800:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def markdown(results: list[dict]) -> str:
    """Markdown table; speed-up and RSS ratio against the ``raw`` row, time ratio to the ``authors`` row."""
    base = {(r["variant"], r["size"], r["device"]): r for r in results if r["mode"] == "raw"}
    authors = {(r["variant"], r["size"], r["device"]): r for r in results if r["mode"] == "authors"}
    lines = [
        "| variant | size | device | mode | matches | median s/pair | median CPU s/pair | peak RSS MB | peak CUDA MB"
        " | speed-up vs raw (wall / CPU) | RSS raw / this | this / authors (wall / CPU) |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---|---|---|",
    ]
    for r in results:
        key = (r["variant"], r["size"], r["device"])
        b, a = base.get(key), authors.get(key)
        speed = f"{b['median_s'] / r['median_s']:.2f}x / {b['median_cpu_s'] / r['median_cpu_s']:.2f}x" if b else ""
        ratio = f"{b['peak_rss_mb'] / r['peak_rss_mb']:.2f}x" if b else ""
        vs_authors = f"{r['median_s'] / a['median_s']:.2f} / {r['median_cpu_s'] / a['median_cpu_s']:.2f}" if a else ""
        cuda = f"{r['peak_cuda_mb']:.0f}" if "peak_cuda_mb" in r else ""
        lines.append(
            f"| {r['variant']} | {r['size']} | {r['device']} | {r['mode']} | {r['matches']} | {r['median_s']:.2f} | "
            f"{r['median_cpu_s']:.2f} | {r['peak_rss_mb']:.0f} | {cuda} | {speed} | {ratio} | {vs_authors} |"
        )
    return "\n".join(lines)


def compare(ref: dict, out: dict) -> dict:
    """Agreement of ``out`` with ``ref``: shared coarse matches, refined keypoint differences (px)."""
    import torch

    ref_pairs = {(int(i), int(j)): n for n, (i, j) in enumerate(zip(ref["i_ids"].tolist(), ref["j_ids"].tolist()))}
    common_ref, common_out = [], []
    for n, (i, j) in enumerate(zip(out["i_ids"].tolist(), out["j_ids"].tolist())):
        if (i, j) in ref_pairs:
            common_ref.append(ref_pairs[(i, j)])
            common_out.append(n)
    result = {"matches_ref": len(ref_pairs), "matches": int(out["i_ids"].numel()), "common": len(common_ref)}
    result["share_of_ref"] = len(common_ref) / max(1, len(ref_pairs))
    if common_ref:
        a, b = torch.tensor(common_ref), torch.tensor(common_out)
        d0 = (ref["mkpts0_f"][a] - out["mkpts0_f"][b]).norm(dim=1)
        d1 = (ref["mkpts1_f"][a] - out["mkpts1_f"][b]).norm(dim=1)
        d = torch.cat([d0, d1]).float()
        result.update(
            {
                "kpt_median_px": float(d.median()),
                "kpt_p99_px": float(d.quantile(0.99)) if d.numel() > 1 else float(d.max()),
                "kpt_max_px": float(d.max()),
                "conf_max_diff": float((ref["mconf"][a] - out["mconf"][b].float()).abs().max()),
            }
        )
    return result


def agreement(args: argparse.Namespace) -> list[dict]:
    """Agreement rows (fixture pair when available, then the textured pair at each size)."""
    import copy

    import torch

    sys.path.insert(0, str(REPO))
    from pipeline.topicfm import load_topicfm

    rows = []

    def cases(raw, image0, image1):
        """Reference raw fp32, fused fp32 and bf16 outputs of one model and pair."""
        data = {"image0": image0, "image1": image1}
        prepared = copy.deepcopy(raw).prepare_for_inference()
        with torch.inference_mode():
            ref = raw(data, with_topics=False)
            fp32 = prepared(data, with_topics=False)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                bf16 = prepared(data, with_topics=False)
        return ref, fp32, bf16

    fixtures = Path(args.fixtures)
    if (fixtures / "manifest.json").is_file():
        from safetensors.torch import load_file

        manifest = json.loads((fixtures / "manifest.json").read_text())["variants"]
        for variant in args.variants:
            model = load_topicfm(fixtures / f"topicfm_{variant}_small_state_dict.safetensors", variant)
            model.conf["match"]["thr"] = manifest[f"topicfm_{variant}"]["coarse_threshold"]
            io = load_file(str(fixtures / f"topicfm_{variant}_small_io.safetensors"))
            ref, fp32, bf16 = cases(model, io["image0"], io["image1"])
            rows.append({"pair": f"fixture {variant} (small weights)", "test": "fused fp32 vs raw fp32", **compare(ref, fp32)})
            rows.append({"pair": f"fixture {variant} (small weights)", "test": "bf16 vs fused fp32", **compare(fp32, bf16)})
    else:
        print(f"no fixtures at {fixtures}: fixture rows skipped", file=sys.stderr)
    for variant in args.variants:
        model = random_model(variant, args.weight_gain, args.thr)
        for size in args.sizes:
            width, height = (int(v) for v in size.split("x"))
            ref, fp32, bf16 = cases(model, *make_pair(width, height))
            pair = f"texture {size} {variant} (random x{args.weight_gain:.3g}, thr {args.thr})"
            rows.append({"pair": pair, "test": "fused fp32 vs raw fp32", **compare(ref, fp32)})
            rows.append({"pair": pair, "test": "bf16 vs fused fp32", **compare(fp32, bf16)})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def agreement_markdown(rows: list[dict]) -> str:
    """Markdown table of agreement rows."""
    lines = [
        "| pair | comparison | ref matches | matches | share of ref coarse matches kept"
        " | refined kpt diff median / p99 / max (px) | max conf diff |",
        "|---|---|---:|---:|---:|---|---:|",
    ]
    for r in rows:
        kpt = (f"{r['kpt_median_px']:.2g} / {r['kpt_p99_px']:.2g} / {r['kpt_max_px']:.2g}" if "kpt_max_px" in r else "-")
        conf = f"{r['conf_max_diff']:.2g}" if "conf_max_diff" in r else "-"
        lines.append(
            f"| {r['pair']} | {r['test']} | {r['matches_ref']} | {r['matches']} | {100 * r['share_of_ref']:.2f}% | {kpt} | {conf} |"
        )
    return "\n".join(lines)


def main() -> None:
    """Parse arguments; as parent, run every configuration in a subprocess and print the table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["fast"], choices=["fast", "plus"])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES))
    parser.add_argument("--modes", nargs="+", default=None, choices=[*MODES, "authors"],
                        help="default: raw after bf16 (+ authors with --authors-src)")
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda when present")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--thr", type=float, default=0.01, help="coarse threshold (0.01: >10k matches at 1472x1104)")
    parser.add_argument("--weight-gain", type=float, default=DEFAULT_GAIN, help="scale of the random backbone conv weights")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--authors-src", default=None, help="local checkout of the authors' TopicFM: also time it")
    parser.add_argument("--agreement", action="store_true", help="measure bf16 / fused agreement instead of timing")
    parser.add_argument("--fixtures", default=str(FIXTURES), help="the authors' fixture tensors (agreement)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args, args.variants[0], args.sizes[0], args.modes[0], args.devices[0])))
        return
    sys.path.insert(0, str(REPO))
    from pipeline.infra import hardware

    print(f"hardware: {hardware.describe()}")
    print(f"precision: auto picks {' / '.join(hardware.topicfm_precision('auto', 'cpu'))} on the CPU\n")
    if args.agreement:
        print(agreement_markdown(agreement(args)))
        return
    modes = args.modes or [*MODES, *(["authors"] if args.authors_src else [])]
    devices = args.devices
    if devices is None:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    results = []
    for device in devices:
        for variant in args.variants:
            for size in args.sizes:
                for mode in modes:
                    if mode == "fp16" and device != "cuda":
                        continue  # fp16 autocast is for CUDA
                    if mode == "bf16" and device == "cpu" and not hardware.bf16_convolution_runs():
                        continue  # torch runs no bf16 convolution on this CPU
                    result = run_config(args, variant, size, mode, device)
                    if result is not None:
                        results.append(result)
                        print(json.dumps(result), file=sys.stderr, flush=True)
    print(markdown(results))


if __name__ == "__main__":
    main()
