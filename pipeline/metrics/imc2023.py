"""IMC 2023: absolute poses per image, scored by the mAA of all pairwise relative poses.

Reimplements ``eval_submission`` / ``compute_mAA`` of the official evaluation: no
registration, so the prediction's global frame and scale do not matter; comparisons are
``<=`` and the (rotation, translation) thresholds are zipped.
"""

from __future__ import annotations

import numpy as np

from pipeline.metrics.rotations import (
    quaternion_from_matrix,
    relative_pose,
    rotation_error_deg,
    translation_error,
)


def pairwise_errors(
    gt_R: np.ndarray, gt_t: np.ndarray, pred_R: np.ndarray, pred_t: np.ndarray, registered: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (degrees) and translation (metres) errors of every pair i < j, in row-major pair order.

    A predicted camera outside ``registered`` (default: all), or whose pose has a non-finite
    entry, is unregistered: every pair with it gets infinite errors, so it fails every threshold.
    GT poses must be finite (``ValueError`` otherwise).
    """
    gt_R, gt_t = np.asarray(gt_R, dtype=np.float64), np.asarray(gt_t, dtype=np.float64).reshape(-1, 3)
    pred_R, pred_t = np.asarray(pred_R, dtype=np.float64), np.asarray(pred_t, dtype=np.float64).reshape(-1, 3)
    if gt_R.shape != pred_R.shape or gt_t.shape != pred_t.shape:
        raise ValueError(f"GT and prediction shapes differ: {gt_R.shape}/{gt_t.shape} vs {pred_R.shape}/{pred_t.shape}")
    if not (np.isfinite(gt_R).all() and np.isfinite(gt_t).all()):
        raise ValueError("GT poses must be finite")
    ok = np.all(np.isfinite(pred_R), axis=(1, 2)) & np.all(np.isfinite(pred_t), axis=1)
    if registered is not None:
        ok &= np.asarray(registered, dtype=bool).reshape(-1)
    pred_R = np.where(ok[:, None, None], pred_R, np.eye(3))  # placeholders, their pairs are overwritten
    pred_t = np.where(ok[:, None], pred_t, 0.0)
    i, j = np.triu_indices(len(gt_R), k=1)
    dR_gt, dT_gt = relative_pose(gt_R[i], gt_t[i], gt_R[j], gt_t[j])
    with np.errstate(over="ignore", invalid="ignore"):  # huge finite entries: their pairs fail
        dR, dT = relative_pose(pred_R[i], pred_t[i], pred_R[j], pred_t[j])
        usable = ok[i] & ok[j] & np.all(np.isfinite(dR), axis=(1, 2)) & np.all(np.isfinite(dT), axis=1)
        dR = np.where(usable[:, None, None], dR, np.eye(3))
        dT = np.where(usable[:, None], dT, 0.0)
        err_q = rotation_error_deg(quaternion_from_matrix(dR_gt), quaternion_from_matrix(dR))
        err_t = translation_error(dT_gt, dT)
    usable &= np.isfinite(err_q) & np.isfinite(err_t)
    return np.where(usable, err_q, np.inf), np.where(usable, err_t, np.inf)


def mean_average_accuracy(
    err_q: np.ndarray, err_t: np.ndarray, rot_thresholds_deg: np.ndarray, trans_thresholds_m: np.ndarray
) -> float:
    """``compute_mAA``: mean over the zipped thresholds of the fraction of pairs with both errors ``<=``."""
    thq = np.asarray(rot_thresholds_deg, dtype=np.float64)
    tht = np.asarray(trans_thresholds_m, dtype=np.float64)
    if thq.shape != tht.shape or thq.ndim != 1:
        raise ValueError(f"need equally long 1-D threshold lists, got {thq.shape} and {tht.shape}")
    err_q = np.asarray(err_q, dtype=np.float64).reshape(-1, 1)
    err_t = np.asarray(err_t, dtype=np.float64).reshape(-1, 1)
    if err_q.size == 0:
        return 0.0
    ok = (err_q <= thq[None]) & (err_t <= tht[None])
    return float(np.mean(np.mean(ok, axis=0)))


def score_scene(
    gt_R: np.ndarray,
    gt_t: np.ndarray,
    pred_R: np.ndarray,
    pred_t: np.ndarray,
    rot_thresholds_deg: np.ndarray,
    trans_thresholds_m: np.ndarray,
    registered: np.ndarray | None = None,
) -> float:
    """IMC2023 mAA of one scene from aligned GT and predicted poses (N, 3, 3), (N, 3).

    Cameras outside ``registered`` (N,) bool, default all, or with non-finite poses are unregistered.
    """
    err_q, err_t = pairwise_errors(gt_R, gt_t, pred_R, pred_t, registered)
    return mean_average_accuracy(err_q, err_t, rot_thresholds_deg, trans_thresholds_m)
