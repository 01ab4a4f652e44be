"""IMC 2022: one fundamental matrix per image pair, scored by rotation / translation mAA.

Reimplements ``EvaluateSubmission`` of the official validation code: F is decomposed
without correspondences, the better of the two rotations is scored, and the translation
direction is compared in metres of GT baseline (times the scene's scaling factor).
"""

from __future__ import annotations

import numpy as np

from pipeline.metrics.rotations import quaternion_from_matrix, relative_pose, rotation_error_deg, translation_error

THRESHOLDS_Q_DEG = np.linspace(1, 10, 10)
"""Rotation thresholds (degrees) of the scoring back-end."""
THRESHOLDS_T_M = np.geomspace(0.2, 5, 10)
"""Translation thresholds (metres) of the scoring back-end."""

_W = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def fundamental_from_poses(
    K1: np.ndarray, R1: np.ndarray, T1: np.ndarray, K2: np.ndarray, R2: np.ndarray, T2: np.ndarray
) -> np.ndarray:
    """Ground-truth F (x2^T F x1 = 0) of two world-to-camera poses and intrinsics."""
    dR, dT = relative_pose(R1, T1, R2, T2)
    tx = np.array([[0.0, -dT[2], dT[1]], [dT[2], 0.0, -dT[0]], [-dT[1], dT[0], 0.0]])
    return np.linalg.inv(K2).T @ tx @ dR @ np.linalg.inv(K1)


def decompose_fundamental(F: np.ndarray, K1: np.ndarray, K2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two candidate rotations and the translation direction of ``E = K2^T F K1`` (no cheirality test)."""
    E = np.asarray(K2).T @ np.asarray(F, dtype=np.float64) @ np.asarray(K1)
    U, _, Vh = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vh) < 0:
        Vh = -Vh
    return U @ _W @ Vh, U @ _W.T @ Vh, U[:, -1]


def evaluate_fundamental(
    F: np.ndarray,
    K1: np.ndarray,
    R1: np.ndarray,
    T1: np.ndarray,
    K2: np.ndarray,
    R2: np.ndarray,
    T2: np.ndarray,
    scale: float = 1.0,
) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (metres) of one predicted F against GT poses."""
    dR_gt, dT_gt = relative_pose(np.asarray(R1, float), np.asarray(T1, float).reshape(3),
                                 np.asarray(R2, float), np.asarray(T2, float).reshape(3))
    q_gt = quaternion_from_matrix(dR_gt)
    R_a, R_b, T = decompose_fundamental(F, K1, K2)
    err_q = min(float(rotation_error_deg(q_gt, quaternion_from_matrix(R_a))),
                float(rotation_error_deg(q_gt, quaternion_from_matrix(R_b))))
    err_t = float(translation_error(dT_gt, T, scale))
    return err_q, err_t


def mean_average_accuracy(
    err_q: np.ndarray,
    err_t: np.ndarray,
    thresholds_q: np.ndarray = THRESHOLDS_Q_DEG,
    thresholds_t: np.ndarray = THRESHOLDS_T_M,
) -> float:
    """Scene mAA: mean over the zipped thresholds of the fraction of pairs with both errors strictly below."""
    err_q = np.asarray(err_q, dtype=np.float64).reshape(-1, 1)
    err_t = np.asarray(err_t, dtype=np.float64).reshape(-1, 1)
    if err_q.size == 0:
        return 0.0
    ok = (err_q < np.asarray(thresholds_q)[None]) & (err_t < np.asarray(thresholds_t)[None])
    return float(np.mean(np.mean(ok, axis=0)))
