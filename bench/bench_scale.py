"""How a run's time and memory grow with the number of photos: rendered street scenes of N views
(``python -m pipeline synth --layout street``: each view overlaps only its neighbours, exact ground truth), each
reconstructed by the command line as a user runs it (SIFT), one after the other.

Per N: the time of every stage, pairs (selected, verified), the peak RSS of the whole process tree (the run and its
COLMAP children, sampled every 0.2 s from /proc), registered images, IMC2023 / IMC2024 mAA, and how the mapping
went (parts, the camera check's decision); then the fitted growth exponent of each stage and of the whole run
(least squares of log time on log N), and the time budget's prediction (:func:`pipeline.run.cost.predict_scene`,
from the image count, the image size and the config) next to the measured time.

    python bench/bench_scale.py --sizes 100 200 400 800 --profile cheap --json scale.json
    python bench/bench_scale.py --sizes 400 --mapping incremental partitioned     # the two mappers at one size
    python bench/bench_scale.py --sizes 100 200 400 --profile default
    python bench/bench_scale.py --from-json scale.json inc.json     # the tables again (predictions recomputed)

Rendered scenes are kept under ``--work`` (same seed: the same images) and reused by later invocations.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.infra.hardware import describe  # noqa: E402
from pipeline.run.cost import predict_scene  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402

logger = logging.getLogger("bench_scale")

PROFILES = {  # --set overrides of each profile (the matcher is SIFT in both)
    "default": [],
    "cheap": ["matcher.sift.max_keypoints=2000", "pairs.retrieval.max_keypoints=500", "pairs.retrieval.top_k=12"],
}
MAPPING = {"default": [], "partitioned": ["mapping.partition.above=300"], "incremental": ["mapping.partition.above=0"]}


def _tree_rss(root: int) -> int:
    """Resident bytes of ``root`` and all its descendants now (from /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(entry))
            rss[int(entry)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo += children.get(pid, [])
    return total


def run_measured(cmd: list[str], log: Path) -> tuple[int, float, int]:
    """Run ``cmd`` (output to ``log``); its exit code, wall seconds and peak RSS of its process tree."""
    peak = [0]
    with open(log, "w") as out:
        start = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], _tree_rss(proc.pid))
                done.wait(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        code = proc.wait()
        done.set()
        sampler.join()
    return code, time.monotonic() - start, peak[0]


def scene(work: Path, n: int, seed: int) -> Path:
    """The rendered street of ``n`` views (rendered once, then reused)."""
    root = work / f"street-{n}-s{seed}"
    if not (root / "train" / "train_labels.csv").is_file():
        t = time.monotonic()
        make_scene(root, n_images=n, seed=seed, layout="street", scene="street")
        logger.info("rendered %d views in %.0f s", n, time.monotonic() - t)
    return root


def predicted(row: dict) -> float:
    """The time budget's prediction of a row's whole run (640 x 480 images, SIFT, its profile and mapping)."""
    config = load_config(None, ["matcher.name=sift", *PROFILES[row["profile"]], *MAPPING[row["mapping"]],
                                *row.get("extra", [])])
    return predict_scene(row["n"], 640 * 480 / 1e6, config).total


def measure(work: Path, n: int, seed: int, profile: str, mapping: str, extra: list[str]) -> dict:
    """One reconstruction of the street of ``n`` views; its row."""
    data = scene(work, n, seed)
    run_dir = work / f"run-{n}-s{seed}-{profile}-{mapping}"
    sets = [*PROFILES[profile], *MAPPING[mapping], *extra]
    cmd = [sys.executable, "-m", "pipeline", "reconstruct", "--data", str(data), "--work", str(run_dir / "work"),
           "--out", str(run_dir / "submission.csv"), "--matcher", "sift", "--fresh"]
    for s in sets:
        cmd += ["--set", s]
    run_dir.mkdir(parents=True, exist_ok=True)
    code, wall, peak = run_measured(cmd, run_dir / "log.txt")
    summary = json.loads((run_dir / "work" / "summary.json").read_text())
    (unit,) = summary["scenes"]
    scene_work = run_dir / "work" / "synthetic" / "street"
    mapped = json.loads((scene_work / "mapped.done.json").read_text()) if (scene_work / "mapped.done.json").is_file() else {}
    checked = json.loads((scene_work / "sparse.done.json").read_text()) if (scene_work / "sparse.done.json").is_file() else {}
    row = {"n": n, "profile": profile, "mapping": mapping, "exit": code, "wall_s": round(wall, 1),
           "peak_rss_mb": round(peak / 2**20), "times": unit["times"], "pairs": unit["pairs"],
           "verified": unit["pairs_verified"], "registered": unit["registered"], "images": unit["images"],
           "mAA2023": summary["scores"]["imc2023"]["mean"], "mAA2024": summary["scores"]["imc2024"]["mean"],
           "parts": mapped.get("parts"), "camera_check": checked.get("fallback"), "extra": extra}
    logger.info("N=%d %s/%s: %s", n, profile, mapping, json.dumps(row))
    return row


def exponent(rows: list[dict], value: Callable[[dict], float | None]) -> float | None:
    """Least-squares slope of log(value) on log(N) over the rows (None with fewer than 2 usable rows)."""
    pts = [(math.log(r["n"]), math.log(v)) for r in rows if (v := value(r)) and v > 0]
    if len(pts) < 2:
        return None
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)


def table(rows: list[dict]) -> str:
    """The Markdown table of the rows, then the growth exponents per profile and mapping."""
    stages = ["pairs", "matches", "verification", "mapping", "camera_check"]
    head = ("| N | profile | mapping | pairs | verified | " + " | ".join(f"{s} time" for s in stages)
            + " | whole run | predicted | peak RSS | registered | mAA 2023 / 2024 | parts |")
    lines = [head, "|" + "---:|" * 5 + "---:|" * len(stages) + "---:|---:|---:|---:|---:|---|"]
    for r in rows:
        times = " | ".join(f"{r['times'].get(s, 0):.0f} s" for s in stages)
        parts = ", ".join(map(str, r["parts"])) if r["parts"] else "-"
        guess = predicted(r)
        lines.append(f"| {r['n']} | {r['profile']} | {r['mapping']} | {r['pairs']} | {r['verified']} | {times} | "
                     f"{r['wall_s']:.0f} s | {guess:.0f} s ({r['wall_s'] / guess:.2f}x) | {r['peak_rss_mb']} MB | "
                     f"{r['registered']}/{r['images']} | {r['mAA2023']:.3f} / {r['mAA2024']:.3f} | {parts} |")
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["profile"], r["mapping"]), []).append(r)
    for (profile, mapping), group in groups.items():
        fits = {s: exponent(group, lambda r, s=s: r["times"].get(s)) for s in stages}
        fits["whole run"] = exponent(group, lambda r: r["wall_s"])
        fits["pairs (count)"] = exponent(group, lambda r: r["pairs"])
        text = ", ".join(f"{k} {v:.2f}" for k, v in fits.items() if v is not None)
        lines.append(f"\nGrowth exponents ({profile}, {mapping}; N {group[0]['n']}-{group[-1]['n']}): {text}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 400, 800])
    parser.add_argument("--profile", choices=sorted(PROFILES), nargs="+", default=["cheap"])
    parser.add_argument("--mapping", choices=sorted(MAPPING), nargs="+", default=["default"],
                        help="default: the config's mapping.partition; partitioned: in parts above 300 images; "
                             "incremental: never in parts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more config overrides")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_scale"))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--from-json", type=Path, nargs="+", default=None, help="only print the tables of these results")
    args = parser.parse_args()
    if args.from_json:
        saved = [json.loads(p.read_text()) for p in args.from_json]
        print(f"\nMachine: {saved[0]['machine']}\n")
        print(table([r for d in saved for r in d["rows"]]))
        return
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    args.work.mkdir(parents=True, exist_ok=True)
    machine = f"{describe()} ({platform.machine()}, {os.cpu_count()} cores)"
    logger.info("machine: %s", machine)
    rows = [measure(args.work, n, args.seed, p, m, args.set) for p in args.profile for m in args.mapping for n in args.sizes]
    print(f"\nMachine: {machine}\n")
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
