"""Benchmark pair selection on the synthetic scene: pairs kept, recall of covisible pairs, time, and
the full pipeline (SIFT, configs/fast_cpu.yaml + max_keypoints=2000) on exhaustive vs retrieval pairs; exhaustive
runs beyond ``--exhaustive-n`` are extrapolated (a straight line in the pair count), and labelled so.

Prints Markdown tables. Ground truth: exact covisibility from ``pipeline.synth.covisible_pairs``;
a pair is covisible at overlap t when both views see at least a fraction t of each other's pixels.

    python bench/bench_pairs.py            # strategies at 60 views; pipeline: exhaustive 30, 50; retrieval 50, 100, 150
    python bench/bench_pairs.py --exhaustive-n 50 100 --retrieval-n 50 100 200   # the full comparison (~40 min here)
    python bench/bench_pairs.py --imc ../shared/data/imc/train   # also real scenes vs exhaustive-verified pairs
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.io.verified_h5 import read_verified  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.pairing import select_pairs  # noqa: E402
from pipeline.run.runner import run  # noqa: E402
from pipeline.synth import SynthScene, covisible_pairs, make_scene  # noqa: E402

OVERLAPS = (0.1, 0.3, 0.5)
PIPELINE_OVERRIDES = ["matcher.sift.max_keypoints=2000"]


def recall(kept: set[tuple[str, str]], truth: set[tuple[str, str]]) -> str:
    """Fraction of ``truth`` in ``kept``, formatted."""
    return f"{len(kept & truth) / len(truth):.3f}" if truth else "-"


def strategy_table(scene: SynthScene) -> list[str]:
    """One row per strategy: pairs kept, recall at several overlaps, time."""
    overlap = {(a, b): o for a, b, o in covisible_pairs(scene, min_overlap=0.0)}
    truth = {t: {p for p, o in overlap.items() if o >= t} for t in OVERLAPS}
    n = len(scene.names)
    total = n * (n - 1) // 2
    lines = [
        f"Strategies on the synthetic ring, {n} views ({total} pairs; covisible pairs: "
        + ", ".join(f"{len(truth[t])} at overlap >= {t}" for t in OVERLAPS) + ")",
        "",
        "| strategy | pairs kept | % of all | " + " | ".join(f"recall @ov>={t}" for t in OVERLAPS) + " | time (s) |",
        "|---|---:|---:|" + "---:|" * len(OVERLAPS) + "---:|",
    ]
    kept: dict[str, set[tuple[str, str]]] = {}
    seconds: dict[str, float] = {}
    for strategy in ("exhaustive", "retrieval", "prematch"):
        conf = load_config(None, [f"pairs.strategies=[{strategy}]", "pairs.exhaustive_below=0"])["pairs"]
        t0 = time.perf_counter()
        kept[strategy] = set(select_pairs(scene.image_dir, scene.names, conf)[0])
        seconds[strategy] = time.perf_counter() - t0
    kept["retrieval + prematch"] = kept["retrieval"] | kept["prematch"]  # the union select_pairs would return
    seconds["retrieval + prematch"] = seconds["retrieval"] + seconds["prematch"]
    for name, pairs in kept.items():
        lines.append(
            f"| {name} | {len(pairs)} | {100 * len(pairs) / total:.1f} | "
            + " | ".join(recall(pairs, truth[t]) for t in OVERLAPS) + f" | {seconds[name]:.1f} |"
        )
    return lines


def pipeline_row(root: Path, strategy: str, work: Path) -> dict:
    """Run the full pipeline on one synthetic scene with one pair strategy; return what the table needs."""
    config = load_config("configs/fast_cpu.yaml", [*PIPELINE_OVERRIDES, f"pairs.strategies=[{strategy}]", "pairs.exhaustive_below=0"])
    out = work / "submission.csv"
    cpu0 = time.process_time()
    summary = run(root, out, config, work=work)
    cpu = time.process_time() - cpu0
    (scene,) = summary.scenes
    maa = evaluate(root / "train" / "train_labels.csv", root / "train" / "train_thresholds.csv", out, metric="imc2023")["mean"]
    return {"pairs": scene.pairs, "verified": scene.pairs_verified, "registered": scene.registered, "images": scene.images,
            "maa": maa, "total": summary.total_time, "cpu": cpu, "times": scene.times}


def pipeline_tables(exhaustive_sizes: list[int], retrieval_sizes: list[int], tmp: Path) -> list[str]:
    """Full pipeline with exhaustive and retrieval pairs; growth exponents; exhaustive extrapolated where not run."""
    rows: dict[tuple[str, int], dict] = {}
    for n in sorted(set(exhaustive_sizes) | set(retrieval_sizes)):
        root = tmp / f"synth{n}"
        make_scene(root, n_images=n, seed=0)
        for strategy, sizes in (("exhaustive", exhaustive_sizes), ("retrieval", retrieval_sizes)):
            if n in sizes:
                logging.getLogger("bench").info("pipeline: %d views, %s", n, strategy)
                rows[(strategy, n)] = pipeline_row(root, strategy, tmp / f"work-{strategy}-{n}")
    lines = [
        "Full pipeline on the synthetic ring (SIFT, fast_cpu + max_keypoints=2000, 640x480, 2 shared CPU cores)",
        "",
        "Wall times swing with the other jobs on the 2 shared cores; CPU time (all threads of the process) is the",
        "steadier measure of work, and the extrapolation uses it.",
        "",
        "| views | pairs | pairs kept | verified | registered | mAA (IMC2023) | pairs stage (s) | matching (s) | mapping (s) "
        "| total wall (s) | total CPU (s) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (strategy, n), r in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        t = r["times"]
        lines.append(
            f"| {n} | {strategy} | {r['pairs']} | {r['verified']} | {r['registered']}/{r['images']} | {r['maa']:.3f} | "
            f"{t.get('pairs', 0):.1f} | {t.get('matches', 0):.1f} | {t.get('mapping', 0):.1f} | {r['total']:.1f} | {r['cpu']:.1f} |"
        )
    exhaustive = sorted(n for s, n in rows if s == "exhaustive")
    if len(exhaustive) >= 2:
        n0, n1 = exhaustive[0], exhaustive[-1]
        e0, e1 = rows[("exhaustive", n0)], rows[("exhaustive", n1)]
        per_pair = (e1["cpu"] - e0["cpu"]) / (e1["pairs"] - e0["pairs"])
        fixed = e1["cpu"] - per_pair * e1["pairs"]
        for n in sorted(set(retrieval_sizes) - set(exhaustive)):
            pairs = n * (n - 1) // 2
            lines.append(f"| {n} | exhaustive (EXTRAPOLATED, not run) | {pairs} | - | - | - | - | - | - | - | "
                         f"~{fixed + per_pair * pairs:.0f} |")
        lines += ["", f"Extrapolated exhaustive CPU time = {fixed:.1f} s + {per_pair * 1000:.1f} s per 1000 pairs "
                  f"(straight line through the measured {n0}- and {n1}-view exhaustive runs)."]
    lines += ["", "Growth with N (log-log slope between the smallest and largest N run):", "",
              "| pairs | pair-count exponent | total-CPU-time exponent |", "|---|---:|---:|"]
    for strategy in ("exhaustive", "retrieval"):
        ns = sorted(n for s, n in rows if s == strategy)
        if len(ns) >= 2:
            a, b = rows[(strategy, ns[0])], rows[(strategy, ns[-1])]
            k = math.log(ns[-1] / ns[0])
            lines.append(f"| {strategy} ({ns[0]} -> {ns[-1]}) | {math.log(b['pairs'] / a['pairs']) / k:.2f} | "
                         f"{math.log(b['cpu'] / a['cpu']) / k:.2f} |")
    return lines


def imc_table(train: Path, tmp: Path, top_k: int = 5) -> list[str]:
    """Real scenes: retrieval (forced, exhaustive_below=0, small top_k) recall of the pairs exhaustive SIFT verifies."""
    lines = [f"Real scenes (retrieval forced with exhaustive_below=0, top_k={top_k}; truth = pairs verified after "
             "exhaustive SIFT matching, fast_cpu)",
             "", "| scene | images | all pairs | verified (exhaustive) | retrieval kept | recall of verified |",
             "|---|---:|---:|---:|---:|---:|"]
    data = tmp / "imc"
    (data).mkdir()
    (data / "train").symlink_to(train)
    config = load_config("configs/fast_cpu.yaml", ["pairs.strategies=[exhaustive]"])
    retrieval_conf = load_config(None, [
        "pairs.strategies=[retrieval]", "pairs.exhaustive_below=0", f"pairs.retrieval.top_k={top_k}",
        f"pairs.retrieval.min_pairs_per_image={top_k}"])["pairs"]
    for scene_dir in sorted(p for p in train.glob("*/*") if (p / "images").is_dir()):
        key = f"{scene_dir.parent.name}/{scene_dir.name}"
        work = tmp / "imc-work"
        summary = run(data, tmp / "imc.csv", config, work=work, scenes=[key], stop_after="verification")
        verified = set(read_verified(work / scene_dir.parent.name / scene_dir.name / "verified.h5"))
        names = sorted(p.name for p in (scene_dir / "images").iterdir() if p.is_file())
        kept = set(select_pairs(scene_dir / "images", names, retrieval_conf)[0])
        n = summary.scenes[0].images
        lines.append(f"| {key} | {n} | {n * (n - 1) // 2} | {len(verified)} | {len(kept)} | {recall(kept, verified)} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its Markdown tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategy-n", type=int, default=60, help="views of the strategy comparison (0: skip)")
    parser.add_argument("--exhaustive-n", type=int, nargs="*", default=[30, 50], help="views of the exhaustive runs")
    parser.add_argument("--retrieval-n", type=int, nargs="*", default=[50, 100, 150], help="views of the retrieval runs")
    parser.add_argument("--imc", type=Path, default=None, help="IMC train folder for the real-scene table")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("bench").setLevel(logging.INFO)
    logging.getLogger("pipeline.pairing").setLevel(logging.INFO)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_pairs_") as tmp_name:
        tmp = Path(tmp_name)
        if args.strategy_n:
            print("\n".join(strategy_table(make_scene(tmp / "strategies", n_images=args.strategy_n, seed=0))) + "\n", flush=True)
        if args.exhaustive_n or args.retrieval_n:
            print("\n".join(pipeline_tables(args.exhaustive_n, args.retrieval_n, tmp)) + "\n", flush=True)
        if args.imc:
            print("\n".join(imc_table(args.imc, tmp)) + "\n", flush=True)
    print(f"(benchmark wall time {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
