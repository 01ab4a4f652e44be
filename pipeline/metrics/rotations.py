"""Rotation and pose helpers shared by the IMC metrics, batched over leading axes.

All poses are world-to-camera: ``x_cam = R @ x_world + t``.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-15
"""The epsilon of the official IMC 2022/2023 evaluation code."""


def quaternion_from_matrix(M: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of rotation matrices (..., 3, 3) or (..., 4, 4).

    The eigenvector method of ``transformations.py`` used by the official IMC code.
    """
    M = np.asarray(M, dtype=np.float64)[..., :3, :3]
    m00, m01, m02 = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    m10, m11, m12 = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    m20, m21, m22 = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    K = np.zeros(M.shape[:-2] + (4, 4))
    K[..., 0, 0] = m00 - m11 - m22
    K[..., 1, 0] = m01 + m10
    K[..., 1, 1] = m11 - m00 - m22
    K[..., 2, 0] = m02 + m20
    K[..., 2, 1] = m12 + m21
    K[..., 2, 2] = m22 - m00 - m11
    K[..., 3, 0] = m21 - m12
    K[..., 3, 1] = m02 - m20
    K[..., 3, 2] = m10 - m01
    K[..., 3, 3] = m00 + m11 + m22
    K /= 3.0
    w, V = np.linalg.eigh(K)  # reads the lower triangle, as the original does
    best = np.argmax(w, axis=-1)
    q = np.take_along_axis(V, best[..., None, None], axis=-1)[..., 0]
    q = q[..., [3, 0, 1, 2]]
    return np.where(q[..., :1] < 0, -q, q)


def rotation_error_deg(q_gt: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angle in degrees between rotations given as quaternions (..., 4), as the IMC code computes it."""
    q_gt = np.asarray(q_gt, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    q_gt = q_gt / (np.linalg.norm(q_gt, axis=-1, keepdims=True) + EPS)
    q = q / (np.linalg.norm(q, axis=-1, keepdims=True) + EPS)
    loss_q = np.maximum(EPS, 1.0 - np.sum(q * q_gt, axis=-1) ** 2)
    return np.degrees(np.arccos(1.0 - 2.0 * loss_q))


def relative_pose(R_i: np.ndarray, t_i: np.ndarray, R_j: np.ndarray, t_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of camera j relative to camera i: ``dR = R_j R_i^T``, ``dT = t_j - dR t_i``."""
    dR = np.asarray(R_j) @ np.swapaxes(np.asarray(R_i), -1, -2)
    dT = np.asarray(t_j) - (dR @ np.asarray(t_i)[..., None])[..., 0]
    return dR, dT


def translation_error(dT_gt: np.ndarray, dT: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Sign-free translation-direction error, in units of the (scaled) GT baseline length.

    The prediction is rescaled to the GT baseline ``|dT_gt| * scale``; the error is
    ``min(|gt - pred|, |gt + pred|)`` (IMC 2022 with ``scale``, IMC 2023 with scale 1).
    """
    dT_gt = np.asarray(dT_gt, dtype=np.float64)
    dT = np.asarray(dT, dtype=np.float64)
    gt_norm = np.linalg.norm(dT_gt, axis=-1, keepdims=True)
    gt_scaled = dT_gt * scale
    pred_scaled = dT * gt_norm * scale / (np.linalg.norm(dT, axis=-1, keepdims=True) + EPS)
    return np.minimum(
        np.linalg.norm(gt_scaled - pred_scaled, axis=-1), np.linalg.norm(gt_scaled + pred_scaled, axis=-1)
    )


def camera_centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centres ``c = -R^T t`` of world-to-camera poses (..., 3, 3), (..., 3)."""
    return -(np.swapaxes(np.asarray(R, dtype=np.float64), -1, -2) @ np.asarray(t, dtype=np.float64)[..., None])[..., 0]


ROTATION_TOLERANCE = 1e-3
"""Largest ``||R R^T - I||`` (Frobenius) for a matrix to count as a rotation (``pose_problems``)."""


def pose_problems(R: np.ndarray, t: np.ndarray, tolerance: float = ROTATION_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Masks (...,) of poses that are not usable: ``(non_finite, not_rotation)``, never both.

    ``non_finite``: a NaN or infinite entry in ``R`` (..., 3, 3) or ``t`` (..., 3). ``not_rotation``:
    finite, but ``||R R^T - I||_F > tolerance`` or ``det(R) < 0`` (a reflection).
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    non_finite = ~(np.all(np.isfinite(R), axis=(-2, -1)) & np.all(np.isfinite(t), axis=-1))
    safe = np.where(non_finite[..., None, None], np.eye(3), R)
    with np.errstate(over="ignore", invalid="ignore"):
        off = np.linalg.norm(safe @ np.swapaxes(safe, -1, -2) - np.eye(3), axis=(-2, -1))
        not_rotation = ~non_finite & ~((off <= tolerance) & (np.linalg.det(safe) > 0))
    return non_finite, not_rotation
