"""Pair selection by fast low-resolution matching: SIFT at ~480 px, MAGSAC-verified inlier count per pair.

Features are extracted once per image; every candidate pair is matched (mutual NN + ratio test)
and verified with a fundamental matrix; pairs with at least ``min_inliers`` inliers are kept.
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

from pipeline.io.pairs_file import Pair
from pipeline.matchers.lowres_sift import LowResSift

logger = logging.getLogger(__name__)

def prematch_inliers(image_dir: Path, names: list[str], conf: dict) -> dict[Pair, int]:
    """Verified inlier count of every pair of ``names``; ``conf``: ``pairs.prematch``."""
    look = LowResSift(image_dir, names, conf["max_size"], conf["max_keypoints"])
    return {p: int(mask.sum()) if F is not None else 0
            for p, _, F, mask in look.verified(itertools.combinations(sorted(names), 2), conf["threshold_px"],
                                              conf["max_iters"])}


def prematch_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs of ``names`` with at least ``conf['min_inliers']`` verified low-resolution inliers."""
    min_inliers = int(conf["min_inliers"])
    counts = prematch_inliers(image_dir, names, conf)
    kept = [p for p, n in counts.items() if n >= min_inliers]
    logger.info("prematch: %d of %d pairs have >= %d inliers", len(kept), len(counts), min_inliers)
    return kept
