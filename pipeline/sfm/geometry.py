"""Two-view and pose geometry shared by the stages: MAGSAC fundamental matrices, pixel-origin shifts, poses.

Our pixel convention: pixel centres at integer coordinates (the first pixel's centre is (0, 0)).
COLMAP's puts the origin at the image corner (first centre at (0.5, 0.5)).
"""

from __future__ import annotations

import cv2
import numpy as np

Pose = tuple[np.ndarray, np.ndarray]  # world-to-camera (R 3x3, t 3): x_cam = R x_world + t

PIXEL_SHIFT = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])  # ours -> COLMAP's pixels
_PIXEL_SHIFT_INV = np.linalg.inv(PIXEL_SHIFT)


def estimate_fundamental(
    pts0: np.ndarray, pts1: np.ndarray, threshold_px: float, confidence: float, max_iters: int, seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """MAGSAC (OpenCV ``USAC_MAGSAC``) fundamental matrix; return (F or None, boolean inlier mask).

    OpenCV's USAC draws its samples from a generator of its own with a fixed state (``cv2.setRNGSeed``
    does not reach it), so its result depends only on the order of the matches. ``seed`` 0 keeps the
    order given; another seed shuffles the matches by a seeded permutation first (the mask is returned
    in the order given), which is what makes ``run.seed`` draw other samples."""
    mask = np.zeros(len(pts0), dtype=bool)
    if len(pts0) < 8:
        return None, mask
    order = np.random.default_rng(seed).permutation(len(pts0)) if seed else np.arange(len(pts0))
    F, inl = cv2.findFundamentalMat(
        np.ascontiguousarray(np.asarray(pts0)[order], dtype=np.float64),
        np.ascontiguousarray(np.asarray(pts1)[order], dtype=np.float64),
        cv2.USAC_MAGSAC,
        float(threshold_px),
        float(confidence),
        int(max_iters),
    )
    if F is None or F.shape != (3, 3) or inl is None:
        return None, mask
    mask[order] = inl.ravel().astype(bool)
    return F, mask


def shift_fundamental(F: np.ndarray) -> np.ndarray:
    """Express F (pixel centres at integers) in COLMAP's corner-origin coordinates: T^-T F T^-1."""
    return _PIXEL_SHIFT_INV.T @ F @ _PIXEL_SHIFT_INV


def fit_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (s, R, t) with dst ~ s R src + t for (N, 3) point sets, N >= 3 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    var_s = float((a * a).sum()) / len(src)
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    sign = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        sign[2] = -1.0
    R = U @ np.diag(sign) @ Vt
    s = float((D * sign).sum() / var_s) if var_s > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def _sim3_inliers(src: np.ndarray, dst: np.ndarray, sim: tuple[float, np.ndarray, np.ndarray],
                  scale_src: np.ndarray, scale_dst: np.ndarray, max_error: float) -> np.ndarray:
    """Pairs within ``max_error`` relative error both ways (see :func:`ransac_sim3`)."""
    s, R, t = sim
    error = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
    return error <= max_error * np.minimum(scale_dst, s * scale_src)


def ransac_sim3(
    src: np.ndarray, dst: np.ndarray, scale_src: np.ndarray, scale_dst: np.ndarray, max_error: float,
    iterations: int = 1000, seed: int = 0,
) -> tuple[tuple[float, np.ndarray, np.ndarray] | None, np.ndarray]:
    """Robust similarity dst ~ s R src + t from 3-point samples; returns (s, R, t) refit on the inliers, inlier mask.

    A pair is an inlier when its error is at most ``max_error`` times its scale in BOTH directions:
    |dst - (s R src + t)| <= max_error * scale_dst and the same mapped back, <= max_error * s * scale_src
    (scales: per point, e.g. its depth in each model, so that the threshold is relative). Both ways,
    so that a transform shrinking everything onto a few points (s -> 0) cannot collect inliers.
    (None, all False) when fewer than 3 points or no sample gives 3 inliers. Deterministic per ``seed``.
    """
    n = len(src)
    none = np.zeros(n, dtype=bool)
    if n < 3:
        return None, none
    rng = np.random.default_rng(seed)
    best = none
    for _ in range(iterations):
        pick = rng.choice(n, 3, replace=False)
        sim = fit_sim3(src[pick], dst[pick])
        if not sim[0] > 0:
            continue
        inliers = _sim3_inliers(src, dst, sim, scale_src, scale_dst, max_error)
        if inliers.sum() > best.sum():
            best = inliers
            if best.all():
                break
    if best.sum() < 3:
        return None, none
    for _ in range(2):  # refit on the inliers, then re-select with the refined transform
        refined = _sim3_inliers(src, dst, fit_sim3(src[best], dst[best]), scale_src, scale_dst, max_error)
        if refined.sum() < best.sum():
            break
        best = refined
    sim = fit_sim3(src[best], dst[best])
    final = _sim3_inliers(src, dst, sim, scale_src, scale_dst, max_error)
    return (sim, final) if final.sum() >= 3 else (None, none)


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama's least-squares similarity (scale, R, t) with ``dst ~ scale * R @ src + t`` for points (N, 3)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    u, s, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)) or 1.0)])
    R = u @ d @ vt
    scale = float(np.trace(np.diag(s) @ d) / max((a ** 2).sum(axis=1).mean(), 1e-300))
    return scale, R, md - scale * R @ ms
