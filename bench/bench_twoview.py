"""Two-view benchmark of our matchers on the shared ground-truth pairs.

* ScanNet pairs (``scannet/pairs_gt.csv``: R_0to1, t_0to1, K0, K1): the essential matrix is estimated
  from the matches with the GT intrinsics (``pipeline.metrics.twoview.pose_error_from_matches``,
  RANSAC threshold 0.5 px), the error is max(rotation, translation-direction) angle; AUC@5/10/20 deg.
* Homography pairs (``homography/pairs_gt.csv``: H_0to1): H is estimated with RANSAC (3 px) and
  the error is the mean distance of image 0's four corners warped by the GT and by the estimate;
  AUC@3/5/10 px.

Matchers: SIFT with the settings of ``configs/default.yaml`` (``matcher.sift``), and TopicFM with
``--topicfm-weights`` when that file exists (otherwise its rows say "weights not available").
Per pair the number of matches and the matching wall time (feature extraction included) are recorded.

    python bench/bench_twoview.py --json bench/results_twoview.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.config import load_config  # noqa: E402
from pipeline.io.images import read_image  # noqa: E402
from pipeline.matchers import load_matcher  # noqa: E402
from pipeline.metrics.tables import read_pairs  # noqa: E402
from pipeline.metrics.twoview import (  # noqa: E402
    homography_auc,
    homography_error_from_matches,
    pose_auc,
    pose_error_from_matches,
)

logger = logging.getLogger("bench_twoview")

DEFAULT_PAIRS = REPO.parent / "shared" / "data" / "pairs"
KINDS = ("scannet", "homography")


def evaluate_matcher(matcher: Any, pairs_dir: Path, kind: str, seed: int = 0) -> dict[str, Any]:
    """Match every pair of ``pairs_dir/<kind>/pairs_gt.csv`` and score it.

    Returns ``{"kind", "auc": {"auc@..": float}, "pairs": [{image0, image1, matches, time_s, error}],
    "mean_matches", "mean_time_s", "median_time_s"}``; errors are degrees (scannet) or pixels
    (homography), ``inf`` when estimation failed.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    folder = Path(pairs_dir) / kind
    pairs = read_pairs(folder / "pairs_gt.csv")
    rows = []
    for pair in pairs:
        image0 = read_image(folder / "images" / str(pair["image0"]))
        image1 = read_image(folder / "images" / str(pair["image1"]))
        t0 = time.perf_counter()
        out = matcher.match(image0, image1)
        elapsed = time.perf_counter() - t0
        k0, k1 = out["keypoints0"], out["keypoints1"]
        if kind == "scannet":
            error = pose_error_from_matches(k0, k1, pair["K0"], pair["K1"], pair["R_0to1"], pair["t_0to1"])
        else:
            h, w = image0.shape[:2]
            error = homography_error_from_matches(k0, k1, pair["H_0to1"], w, h, seed=seed)
        rows.append({"image0": pair["image0"], "image1": pair["image1"], "matches": int(len(k0)),
                     "time_s": round(elapsed, 4), "error": float(error)})
        logger.info("%s %s-%s: %d matches, %.2fs, error %.3f", kind, pair["image0"], pair["image1"],
                    len(k0), elapsed, error)
    errors = [r["error"] for r in rows]
    auc = pose_auc(errors) if kind == "scannet" else homography_auc(errors)
    times = [r["time_s"] for r in rows]
    return {
        "kind": kind,
        "auc": auc,
        "pairs": rows,
        "mean_matches": float(np.mean([r["matches"] for r in rows])) if rows else 0.0,
        "mean_time_s": float(np.mean(times)) if rows else 0.0,
        "median_time_s": float(statistics.median(times)) if rows else 0.0,
    }


def _fmt_err(e: float) -> str:
    return "fail" if not np.isfinite(e) else f"{e:.2f}"


def markdown(results: dict[str, dict[str, Any]], skipped: dict[str, str]) -> str:
    """AUC tables per kind, then per-pair rows (matches, time, error)."""
    lines: list[str] = []
    for kind, unit in (("scannet", "deg"), ("homography", "px")):
        entries = {m: r[kind] for m, r in results.items() if kind in r}
        if not entries and not skipped:
            continue
        keys = next(iter(entries.values()))["auc"].keys() if entries else (
            ("auc@5", "auc@10", "auc@20") if kind == "scannet" else ("auc@3px", "auc@5px", "auc@10px"))
        n = len(next(iter(entries.values()))["pairs"]) if entries else 0
        title = "ScanNet relative pose" if kind == "scannet" else "Homography corner error"
        lines += [f"{title} ({n} pairs; error in {unit}; AUC in %):", "",
                  "| matcher | " + " | ".join(keys) + " | mean matches | mean time/pair |",
                  "|---|" + "---|" * (len(keys) + 2)]
        for method, r in entries.items():
            aucs = " | ".join(f"{100 * r['auc'][k]:.1f}" for k in keys)
            lines.append(f"| {method} | {aucs} | {r['mean_matches']:.0f} | {r['mean_time_s']:.2f}s |")
        for method, why in skipped.items():
            lines.append(f"| {method} | " + " | ".join("-" for _ in keys) + f" | - | {why} |")
        lines.append("")
    lines += ["Per pair:", "", "| matcher | kind | pair | matches | time | error |", "|---|---|---|---|---|---|"]
    for method, r in results.items():
        for kind in KINDS:
            for p in r.get(kind, {}).get("pairs", []):
                unit = "deg" if kind == "scannet" else "px"
                lines.append(f"| {method} | {kind} | {p['image0']} / {p['image1']} | {p['matches']} | "
                             f"{p['time_s']:.2f}s | {_fmt_err(p['error'])} {unit} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=Path, default=DEFAULT_PAIRS, help=f"folder with scannet/ and homography/ (default {DEFAULT_PAIRS})")
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    p.add_argument("--config", type=Path, default=REPO / "configs" / "default.yaml", help="matcher settings come from here")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--topicfm-weights", type=Path, default=None, help="TopicFM checkpoint; TopicFM runs only if it exists")
    p.add_argument("--json", type=Path, default=None, help="write all results here")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the tables."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    import cv2

    cv2.setRNGSeed(args.seed)
    np.random.seed(args.seed)
    config = load_config(str(args.config), args.overrides)
    matchers: dict[str, Any] = {"sift": load_matcher("sift", **config["matcher"]["sift"])}
    skipped: dict[str, str] = {}
    weights = args.topicfm_weights
    if weights is not None and weights.is_file():
        import torch

        torch.manual_seed(args.seed)
        tconf = {**config["matcher"]["topicfm"], "weights": str(weights.resolve())}
        if tconf.get("device") == "auto":
            tconf["device"] = "cuda" if torch.cuda.is_available() else "cpu"
        matchers["topicfm"] = load_matcher("topicfm", **tconf)
    else:
        skipped["topicfm"] = "weights not available"
        logger.warning("topicfm: weights not available (%s)", weights or "no --topicfm-weights")

    results: dict[str, dict[str, Any]] = {}
    for name, matcher in matchers.items():
        results[name] = {kind: evaluate_matcher(matcher, args.pairs, kind, args.seed) for kind in args.kinds}
    table = markdown(results, skipped)
    print(table)
    if args.json:
        payload = {"date": datetime.date.today().isoformat(), "cpus": os.cpu_count(), "loadavg": os.getloadavg(),
                   "config": str(args.config), "overrides": args.overrides,
                   "sift": config["matcher"]["sift"], "results": results, "skipped": skipped, "markdown": table}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1))
        logger.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
