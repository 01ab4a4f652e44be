"""The IMC2023/2024 submission rows, written atomically.

Columns: ``image_path,dataset,scene,rotation_matrix,translation_vector``; R (row-major, 9 values)
and t (3 values) world-to-camera, ';'-separated. Unregistered images get the documented fallback:
R = identity, t = zero.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from pipeline.infra.failures import InputError
from pipeline.io.atomic import write_csv_atomic
from pipeline.io.limits import MAX_TABLE_BYTES, open_text
from pipeline.layout import SUBMISSION_COLUMNS, Row
from pipeline.sfm.geometry import Pose

logger = logging.getLogger(__name__)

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


def parse_pose(rec: dict[str, str]) -> Pose | None:
    """The finite pose of a submission CSV record (``rotation_matrix``, ``translation_vector``), or None
    (nan, malformed or missing)."""
    try:
        R = np.array([float(v) for v in (rec.get("rotation_matrix") or "").split(";")]).reshape(3, 3)
        t = np.array([float(v) for v in (rec.get("translation_vector") or "").split(";")]).reshape(3)
    except ValueError:
        return None
    return (R, t) if np.all(np.isfinite(R)) and np.all(np.isfinite(t)) else None


def earlier_records(path: str | Path) -> list[dict[str, str]]:
    """The records of an earlier submission CSV at ``path``; none when it is absent, and none (with a
    warning) when it is unreadable, so a broken old file never stops a run."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        with open_text(path, MAX_TABLE_BYTES, "earlier submission") as fh:
            return list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error, InputError) as exc:
        logger.warning("%s: earlier submission unreadable (%s); not keeping its rows", path, exc)
        return []


def read_previous_submission(path: str | Path, rows: list[Row]) -> dict[tuple[str, str, str], Pose]:
    """The registered poses of an earlier submission at ``path`` for the rows of this run.

    Rows with the fallback pose, rows this run does not expect and malformed rows are ignored.
    """
    wanted = {(r.image_path, r.dataset, r.scene): (r.dataset, r.scene, r.name) for r in rows}
    poses: dict[tuple[str, str, str], Pose] = {}
    for rec in earlier_records(path):
        key = wanted.get((rec.get("image_path") or "", rec.get("dataset") or "", rec.get("scene") or ""))
        pose = parse_pose(rec) if key is not None else None
        if pose is not None and not all(np.array_equal(a, b) for a, b in zip(pose, FALLBACK_POSE)):
            poses[key] = pose
    return poses
