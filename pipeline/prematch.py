"""Pair selection by fast low-resolution matching: SIFT at ~480 px, MAGSAC-verified inlier count per pair.

Features are extracted once per image; every candidate pair is matched (mutual NN + ratio test)
and verified with a fundamental matrix; pairs with at least ``min_inliers`` inliers are kept.
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

from pipeline.images import read_image
from pipeline.matchers.sift import SiftMatcher
from pipeline.pairs import Pair
from pipeline.verification import estimate_fundamental

logger = logging.getLogger(__name__)

default_conf = {
    "max_size": 480,  # longest side of the fast matching
    "max_keypoints": 1000,
    "min_inliers": 30,  # pairs with fewer MAGSAC inliers are dropped
    "threshold_px": 1.5,  # MAGSAC threshold in pixels of the downscaled image
    "max_iters": 1000,
}
SEED = 0


def prematch_inliers(image_dir: Path, names: list[str], conf: dict, candidates: list[Pair] | None = None) -> dict[Pair, int]:
    """Verified inlier count of every candidate pair (default: all pairs of ``names``)."""
    conf = {**default_conf, **conf}
    sift = SiftMatcher(max_size=int(conf["max_size"]), max_keypoints=int(conf["max_keypoints"]))
    features, scales = {}, {}
    for name in sorted(names):
        image = read_image(Path(image_dir) / name)
        features[name] = sift.extract(image)
        scales[name] = max(1.0, max(image.shape[:2]) / float(conf["max_size"]))
    pairs = candidates if candidates is not None else list(itertools.combinations(sorted(names), 2))
    inliers = {}
    for a, b in pairs:
        m = sift.match_features(features[a], features[b])
        threshold = float(conf["threshold_px"]) * max(scales[a], scales[b])
        F, mask = estimate_fundamental(m["keypoints0"], m["keypoints1"], threshold, 0.999, int(conf["max_iters"]), SEED)
        inliers[(a, b)] = int(mask.sum()) if F is not None else 0
    return inliers


def prematch_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs of ``names`` with at least ``conf['min_inliers']`` verified low-resolution inliers."""
    min_inliers = int({**default_conf, **conf}["min_inliers"])
    counts = prematch_inliers(image_dir, names, conf)
    kept = [p for p, n in counts.items() if n >= min_inliers]
    logger.info("prematch: %d of %d pairs have >= %d inliers", len(kept), len(counts), min_inliers)
    return kept
