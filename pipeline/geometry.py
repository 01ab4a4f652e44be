"""Two-view and pose geometry shared by the stages: MAGSAC fundamental matrices, pixel-origin shifts, poses.

Our pixel convention: pixel centres at integer coordinates (the first pixel's centre is (0, 0)).
COLMAP's puts the origin at the image corner (first centre at (0.5, 0.5)).
"""

from __future__ import annotations

import cv2
import numpy as np

Pose = tuple[np.ndarray, np.ndarray]  # world-to-camera (R 3x3, t 3): x_cam = R x_world + t

PIXEL_SHIFT = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])  # ours -> COLMAP's pixels


def estimate_fundamental(
    pts0: np.ndarray, pts1: np.ndarray, threshold_px: float, confidence: float, max_iters: int, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """MAGSAC (OpenCV ``USAC_MAGSAC``) fundamental matrix; return (F or None, boolean inlier mask)."""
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


def shift_fundamental(F: np.ndarray) -> np.ndarray:
    """Express F (pixel centres at integers) in COLMAP's corner-origin coordinates: T^-T F T^-1."""
    inv = np.linalg.inv(PIXEL_SHIFT)
    return inv.T @ F @ inv

