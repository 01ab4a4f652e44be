"""The verification stage: a fundamental matrix per pair with OpenCV USAC_MAGSAC.

Reads the merged keypoints and matches of ``keypoints.h5``; writes ``verified.h5`` (format:
:mod:`pipeline.io.verified_h5`). Pairs with fewer than ``min_inliers`` inliers are not stored.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.infra.progress import progress
from pipeline.io.keypoints_h5 import read_keypoints, read_merged_matches
from pipeline.io.matches_h5 import read_facts
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.io.survey import ImageInfo, read_survey
from pipeline.io.verified_h5 import Verified, write_verified
from pipeline.sfm.geometry import estimate_fundamental
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def working_scales(infos: dict[str, ImageInfo], matches: Path) -> dict[str, float]:
    """Original / working size of each image for the matches' matcher, from the matches file (at least 1:
    matchers that upsample small images do not make them more precise than their pixels)."""
    size = read_facts(matches).get("max_size")
    return {n: max(1.0, max(i.width, i.height) / float(size)) if size else 1.0 for n, i in infos.items()}


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Verify the scene's merged matches into ``out`` (see the module docstring)."""
    scales = working_scales(read_survey(inputs["images"]), inputs["matches"])
    counts = verify(conf["verification"], inputs["keypoints"], read_pairs(inputs["pairs"]), out,
                    seed=int(conf["run"]["seed"]), scales=scales, stop=inputs.context.stop("verification"))
    note(out, **counts)
    return out


def best_of_draws(pts0: np.ndarray, pts1: np.ndarray, threshold: float, conf: dict, seed: int
                  ) -> tuple[np.ndarray | None, np.ndarray]:
    """The MAGSAC fundamental matrix with the most inliers over ``conf["draws"]`` runs (seeds ``seed``,
    ``seed + 1``, ...: each shuffles the matches into another order, :func:`estimate_fundamental`), the
    first on ties; (None, no inliers) when no run finds one."""
    best: tuple[np.ndarray | None, np.ndarray] = (None, np.zeros(len(pts0), dtype=bool))
    for draw in range(int(conf["draws"])):
        F, mask = estimate_fundamental(pts0, pts1, threshold, float(conf["confidence"]), int(conf["max_iters"]),
                                       seed + draw)
        if F is not None and (best[0] is None or mask.sum() > best[1].sum()):
            best = (F, mask)
    return best


def verify(conf: dict, keypoints_path: Path, pairs: list[Pair], out: Path, seed: int = 0,
           scales: dict[str, float] | None = None, stop: Callable[[], bool] | None = None) -> dict[str, int]:
    """Verify every pair's merged matches (``conf``: the ``verification`` section); write ``out``; return counts.

    ``threshold_px`` is in original-image pixels, or, with ``scale_threshold``, in pixels of the
    matcher's working resolution: multiplied per pair by the mean of the two images' ``scales``
    (original / working size, never below 1). Once ``stop()`` is true (the time budget's end) the pairs left
    are not verified: the output then says ``complete: false`` and the next run verifies them all.
    """
    keypoints = read_keypoints(keypoints_path)
    merged = read_merged_matches(keypoints_path, pairs)
    verified: Verified = {}
    num_matches: dict[Pair, int] = {}
    min_inliers = int(conf["min_inliers"])
    skipped = 0
    for n, (a, b) in enumerate(progress(pairs, desc="verify", unit="pair")):
        if stop is not None and stop():
            skipped = len(pairs) - n
            logger.warning("time budget: %d of %d pairs left unverified", skipped, len(pairs))
            break
        matches = merged.get((a, b))
        if matches is None or len(matches) < min_inliers:
            continue
        pts0 = keypoints[a][matches[:, 0]]
        pts1 = keypoints[b][matches[:, 1]]
        threshold = float(conf["threshold_px"])
        if conf["scale_threshold"] and scales:
            threshold *= 0.5 * (scales.get(a, 1.0) + scales.get(b, 1.0))
        F, mask = best_of_draws(pts0, pts1, threshold, conf, seed)
        if F is None or mask.sum() < min_inliers:
            continue
        verified[(a, b)] = (F, matches[mask].astype(np.uint32))
        num_matches[(a, b)] = len(matches)
    write_verified(out, verified, num_matches)
    return {"verified": len(verified), **({"skipped": skipped, "complete": False} if skipped else {})}
