"""Two-view evaluation: relative-pose AUC (MegaDepth / ScanNet style) and homography AUC (HPatches style).

Pose: E is estimated from matches normalised by the GT intrinsics (RANSAC, threshold in
pixels divided by the mean focal length), the pose recovered with a cheirality check, and
the error is ``max(rotation angle, translation direction angle)`` in degrees, the latter
sign-free (``min(e, 180 - e)``). Homography: the mean distance of the four image corners
(0, 0), (w-1, 0), (0, h-1), (w-1, h-1) warped by the GT and by the estimated H. Failures
score an infinite error. AUC: the area under the recall-vs-error curve up to each threshold,
by the trapezoid rule over the sorted errors, divided by the threshold.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

POSE_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
HOMOGRAPHY_THRESHOLDS_PX = (3.0, 5.0, 10.0)


def error_auc(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float]) -> list[float]:
    """Area under the cumulative error curve up to each threshold, normalised by the threshold."""
    errors = np.sort(np.asarray(errors, dtype=np.float64).reshape(-1))
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    recall = np.r_[0.0, np.arange(1, len(errors) + 1) / len(errors)]
    errors = np.r_[0.0, errors]
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t))
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.sum((e[1:] - e[:-1]) * (r[1:] + r[:-1]) / 2.0) / t))
    return aucs


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two vectors."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    cos = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def relative_pose_error(R_gt: np.ndarray, t_gt: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """Rotation angle error and sign-free translation direction error, both in degrees."""
    cos = (np.trace(np.asarray(R).T @ np.asarray(R_gt)) - 1.0) / 2.0
    err_R = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    err_t = angle_between_deg(t, t_gt)
    return err_R, min(err_t, 180.0 - err_t)


def estimate_relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    threshold_px: float = 0.5,
    confidence: float = 0.99999,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """R, unit t (x1 ~ R x0 + t) and the inlier mask from pixel matches (N, 2), or None if it fails.

    Seeds OpenCV's RNG with ``seed`` so that RANSAC is repeatable.
    """
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if len(kpts0) < 5:
        return None
    K0, K1 = np.asarray(K0, dtype=np.float64), np.asarray(K1, dtype=np.float64)
    f_mean = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    n0 = (kpts0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    n1 = (kpts1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.RANSAC, prob=confidence,
                                   threshold=threshold_px / f_mean)
    if E is None or mask is None:
        return None
    best = None
    best_inliers = 0
    for E_k in np.split(E, len(E) // 3):
        n, R, t, _ = cv2.recoverPose(E_k, n0, n1, np.eye(3), 1e9, mask=mask.copy())
        if n > best_inliers:
            best_inliers, best = n, (R, t[:, 0], mask.ravel() > 0)
    return best


def pose_error_from_matches(
    kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
    threshold_px: float = 0.5,
) -> float:
    """``max(rotation error, translation error)`` in degrees of the pose estimated from matches; inf on failure."""
    estimate = estimate_relative_pose(kpts0, kpts1, K0, K1, threshold_px)
    if estimate is None:
        return float("inf")
    err_R, err_t = relative_pose_error(R_gt, t_gt, estimate[0], estimate[1])
    return max(err_R, err_t)


def pose_auc(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float] = POSE_THRESHOLDS_DEG) -> dict[str, float]:
    """Relative-pose AUC at each threshold, keyed ``auc@5`` etc."""
    return {f"auc@{t:g}": v for t, v in zip(thresholds, error_auc(errors, thresholds))}


def _warp(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a homography to points (N, 2)."""
    p = np.c_[pts, np.ones(len(pts))] @ np.asarray(H, dtype=np.float64).T
    return p[:, :2] / p[:, 2:]


def homography_corner_error(H_gt: np.ndarray, H: np.ndarray, width: int, height: int) -> float:
    """Mean pixel distance of the four image corners warped by ``H_gt`` and by ``H``."""
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], dtype=np.float64)
    return float(np.mean(np.linalg.norm(_warp(H_gt, corners) - _warp(H, corners), axis=1)))


def homography_error_from_matches(
    kpts0: np.ndarray, kpts1: np.ndarray, H_gt: np.ndarray, width: int, height: int,
    threshold_px: float = 3.0, seed: int = 0,
) -> float:
    """Corner error of the homography estimated (RANSAC) from matches (N, 2); inf on failure."""
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if len(kpts0) < 4:
        return float("inf")
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(kpts0, kpts1, cv2.RANSAC, threshold_px)
    if H is None:
        return float("inf")
    return homography_corner_error(H_gt, H, width, height)


def homography_auc(errors: Sequence[float] | np.ndarray,
                   thresholds: Sequence[float] = HOMOGRAPHY_THRESHOLDS_PX) -> dict[str, float]:
    """Homography corner-error AUC at each threshold, keyed ``auc@3px`` etc."""
    return {f"auc@{t:g}px": v for t, v in zip(thresholds, error_auc(errors, thresholds))}
