"""Stage 4: geometric verification: a fundamental matrix per pair with OpenCV USAC_MAGSAC.

``verified.h5`` holds, per kept pair, ``/<name0>/<name1>/F`` (3x3, in the pixel coordinates of the
original images, pixel centres at integers) and ``inliers`` (uint32 (K, 2) indices into the merged
keypoints of ``keypoints.h5``). Pairs with fewer than ``min_inliers`` inliers are not stored.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from pipeline.atomic import atomic_path
from pipeline.keypoints import read_all_merged_matches, read_keypoints
from pipeline.pairs import Pair

logger = logging.getLogger(__name__)

default_conf = {"threshold_px": 1.0, "confidence": 0.9999, "max_iters": 10000, "min_inliers": 15}


def estimate_fundamental(
    pts0: np.ndarray, pts1: np.ndarray, threshold_px: float, confidence: float, max_iters: int, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """MAGSAC fundamental matrix; return (F or None, boolean inlier mask)."""
    mask = np.zeros(len(pts0), dtype=bool)
    if len(pts0) < 8:
        return None, mask
    cv2.setRNGSeed(seed)
    F, inl = cv2.findFundamentalMat(
        np.ascontiguousarray(pts0, dtype=np.float64),
        np.ascontiguousarray(pts1, dtype=np.float64),
        cv2.USAC_MAGSAC,
        float(threshold_px),
        float(confidence),
        int(max_iters),
    )
    if F is None or F.shape != (3, 3) or inl is None:
        return None, mask
    return F, inl.ravel().astype(bool)


def verify_pairs(keypoints_path: Path, pairs: list[Pair], out_path: Path, conf: dict, seed: int = 0) -> dict[str, int]:
    """Verify every pair's merged matches; write ``verified.h5`` atomically; return counts."""
    conf = {**default_conf, **conf}
    keypoints = read_keypoints(keypoints_path)
    merged = read_all_merged_matches(keypoints_path, pairs)
    kept = 0
    with atomic_path(out_path, suffix=".h5") as tmp, h5py.File(tmp, "w") as fh:
        for a, b in tqdm(pairs, desc="verify", unit="pair", leave=False):
            matches = merged.get((a, b))
            if matches is None or len(matches) < conf["min_inliers"]:
                continue
            pts0 = keypoints[a][matches[:, 0]]
            pts1 = keypoints[b][matches[:, 1]]
            F, mask = estimate_fundamental(pts0, pts1, conf["threshold_px"], conf["confidence"], conf["max_iters"], seed)
            if F is None or mask.sum() < conf["min_inliers"]:
                continue
            g = fh.create_group(f"{a}/{b}")
            g.create_dataset("F", data=F)
            g.create_dataset("inliers", data=matches[mask].astype(np.uint32))
            g.attrs["num_matches"] = len(matches)
            kept += 1
    return {"verified": kept}


def read_verified(path: Path) -> dict[Pair, tuple[np.ndarray, np.ndarray]]:
    """All verified pairs: {(name0, name1): (F, inlier index pairs)}."""
    out = {}
    with h5py.File(path, "r") as fh:
        for a in sorted(fh):
            for b in sorted(fh[a]):
                out[(a, b)] = (fh[a][b]["F"][()], fh[a][b]["inliers"][()])
    return out
