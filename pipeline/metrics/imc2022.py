"""IMC 2022: one fundamental matrix per image pair, scored by rotation / translation mAA.

Reimplements ``EvaluateSubmission`` of the official validation code: F is decomposed
without correspondences, the better of the two rotations is scored, and the translation
direction is compared in metres of GT baseline (times the scene's scaling factor). :func:`score_submission`
scores a whole submission against an IMC2022 train folder (``python -m pipeline evaluate --metric imc2022``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.infra.failures import shorten
from pipeline.infra.paths import check_name
from pipeline.metrics.rotations import quaternion_from_matrix, relative_pose, rotation_error_deg, translation_error
from pipeline.metrics.tables import TableError, read_table, require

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


def _numbers(text: str, count: int, where: str) -> np.ndarray:
    """``count`` space-separated numbers (the IMC2022 files' separator); TableError naming ``where`` otherwise."""
    try:
        values = np.array([float(v) for v in str(text).split()], dtype=np.float64)
    except ValueError:
        values = np.zeros(0)
    if len(values) != count:
        raise TableError(f"{where}: expected {count} space-separated numbers, got {shorten(repr(text))}")
    return values


def read_calibration(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Image id -> (K, R, T) of a scene's ``calibration.csv`` (``image_id,camera_intrinsics,rotation_matrix,
    translation_vector``, space-separated, world-to-camera)."""
    frame, name, lines = read_table(path, "calibration")
    require(frame, name, ("image_id", "camera_intrinsics", "rotation_matrix", "translation_vector"))
    out = {}
    for line, r in zip(lines.tolist(), frame.to_dict("records")):
        where = f"{name}, line {line}"
        out[str(r["image_id"]).strip()] = (_numbers(r["camera_intrinsics"], 9, where).reshape(3, 3),
                                           _numbers(r["rotation_matrix"], 9, where).reshape(3, 3),
                                           _numbers(r["translation_vector"], 3, where))
    return out


def score_submission(train: Path, submission: Path) -> dict:
    """The IMC2022 score of a ``sample_id,fundamental_matrix`` submission whose ``sample_id`` is
    ``<dataset>;<scene>;<image_1_id>-<image_2_id>``, against the ground truth of the IMC2022 train folder
    ``train`` (``<scene>/calibration.csv`` and ``scaling_factors.csv``): per scene the mAA of the submitted
    pairs, the mean over scenes. The result has the shape of :func:`pipeline.metrics.evaluate.evaluate`'s."""
    train = Path(train)
    scaling_frame, scaling_name, _ = read_table(train / "scaling_factors.csv", "scaling factors")
    require(scaling_frame, scaling_name, ("scene", "scaling_factor"))
    scaling = {str(r["scene"]).strip(): float(r["scaling_factor"]) for r in scaling_frame.to_dict("records")}
    frame, name, lines = read_table(submission, "submission")
    require(frame, name, ("sample_id", "fundamental_matrix"))
    errors: dict[tuple[str, str], list[tuple[float, float]]] = {}
    calibrations: dict[str, dict] = {}
    for line, r in zip(lines.tolist(), frame.to_dict("records")):
        where = f"{name}, line {line}"
        parts = str(r["sample_id"]).strip().split(";")
        if len(parts) != 3 or parts[2].count("-") != 1:
            raise TableError(f"{where}: sample_id {shorten(repr(r['sample_id']))} is not <dataset>;<scene>;<id1>-<id2>")
        dataset, scene, pair = parts
        check_name(scene, f"{where}: scene")
        if scene not in scaling:
            raise TableError(f"{where}: scene {shorten(scene)} is not in {scaling_name}")
        if scene not in calibrations:
            calibrations[scene] = read_calibration(train / scene / "calibration.csv")
        id1, id2 = pair.split("-")
        cal = calibrations[scene]
        missing = [i for i in (id1, id2) if i not in cal]
        if missing:
            raise TableError(f"{where}: image {shorten(missing[0])} is not in {train / scene / 'calibration.csv'}")
        F = _numbers(r["fundamental_matrix"], 9, where).reshape(3, 3)
        (K1, R1, T1), (K2, R2, T2) = cal[id1], cal[id2]
        errors.setdefault((dataset, scene), []).append(evaluate_fundamental(F, K1, R1, T1, K2, R2, T2, scaling[scene]))
    if not errors:
        raise TableError(f"{name}: no pairs to score")
    scenes = {f"{d}/{s}": mean_average_accuracy(*zip(*errs)) for (d, s), errs in sorted(errors.items())}
    datasets: dict[str, list[float]] = {}
    for key, value in scenes.items():
        datasets.setdefault(key.split("/")[0], []).append(value)
    means = {d: float(np.mean(v)) for d, v in datasets.items()}
    return {"metric": "imc2022", "mean": float(np.mean(list(scenes.values()))), "datasets": means, "scenes": scenes}
