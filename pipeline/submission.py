"""Stage 7: IMC2023/2024 submission rows, written atomically.

Columns: ``image_path,dataset,scene,rotation_matrix,translation_vector``; R (row-major, 9 values)
and t (3 values) world-to-camera, ';'-separated. Unregistered images get the documented fallback:
R = identity, t = zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.atomic import write_csv_atomic
from pipeline.layout import SUBMISSION_COLUMNS, Row

Pose = tuple[np.ndarray, np.ndarray]
FALLBACK_POSE: Pose = (np.eye(3), np.zeros(3))


def format_array(a: np.ndarray) -> str:
    """Join the values of ``a`` (row-major) with ';' at full float precision."""
    return ";".join(repr(float(x)) for x in np.asarray(a, dtype=np.float64).reshape(-1))


def submission_rows(rows: list[Row], poses: dict[tuple[str, str, str], Pose]) -> list[list[str]]:
    """The CSV rows for ``rows``; ``poses`` maps (dataset, scene, image name) to (R, t)."""
    out = []
    for row in rows:
        R, t = poses.get((row.dataset, row.scene, row.name), FALLBACK_POSE)
        out.append([row.image_path, row.dataset, row.scene, format_array(R), format_array(t)])
    return out


def write_submission(path: str | Path, rows: list[Row], poses: dict[tuple[str, str, str], Pose]) -> None:
    """Write the submission CSV atomically."""
    write_csv_atomic(path, SUBMISSION_COLUMNS, submission_rows(rows, poses))
