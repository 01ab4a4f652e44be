"""Pair selection by fast low-resolution matching: SIFT at ~480 px, MAGSAC-verified inlier count per pair.

Features are extracted once per image; every candidate pair is matched (mutual NN + ratio test)
and verified with a fundamental matrix; pairs with at least ``min_inliers`` inliers are kept.
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

from pipeline.geometry import estimate_fundamental
from pipeline.images import read_image
from pipeline.io.pairs_file import Pair
from pipeline.matchers.sift import SiftMatcher

logger = logging.getLogger(__name__)

SEED = 0


def prematch_inliers(image_dir: Path, names: list[str], conf: dict) -> dict[Pair, int]:
    """Verified inlier count of every pair of ``names``; ``conf``: ``pairs.prematch``."""
    sift = SiftMatcher(max_size=int(conf["max_size"]), max_keypoints=int(conf["max_keypoints"]))
    features, scales = {}, {}
    for name in sorted(names):
        image = read_image(Path(image_dir) / name)
        features[name] = sift.extract(image)
        scales[name] = max(1.0, max(image.shape[:2]) / float(conf["max_size"]))
    inliers = {}
    for a, b in itertools.combinations(sorted(names), 2):
        m = sift.match_features(features[a], features[b])
        threshold = float(conf["threshold_px"]) * max(scales[a], scales[b])
        F, mask = estimate_fundamental(m["keypoints0"], m["keypoints1"], threshold, 0.999, int(conf["max_iters"]), SEED)
        inliers[(a, b)] = int(mask.sum()) if F is not None else 0
    return inliers


def prematch_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs of ``names`` with at least ``conf['min_inliers']`` verified low-resolution inliers."""
    min_inliers = int(conf["min_inliers"])
    counts = prematch_inliers(image_dir, names, conf)
    kept = [p for p, n in counts.items() if n >= min_inliers]
    logger.info("prematch: %d of %d pairs have >= %d inliers", len(kept), len(counts), min_inliers)
    return kept
