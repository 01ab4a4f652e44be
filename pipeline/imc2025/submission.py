"""The IMC2025 submission: ``image_id,dataset,scene,image,rotation_matrix,translation_vector``.

One row per expected row, in order; ``scene`` is a cluster label (``cluster<k>``) or ``outliers``;
R (9 values, row-major) and t (3 values) world-to-camera, ';'-separated at full precision; an
image without a pose gets ``nan`` (9 and 3 of them). Written atomically.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.imc2025.layout import IMC2025_COLUMNS, Imc2025Row
from pipeline.io.atomic import write_csv_atomic
from pipeline.metrics.imc2025 import NAN_ROTATION, NAN_TRANSLATION, OUTLIERS
from pipeline.outputs.submission import earlier_records, format_array, parse_pose
from pipeline.sfm.geometry import Pose

Assigned = dict[tuple[str, str], tuple[str, Pose | None]]
"""(dataset, image name) -> (scene label, pose or None)."""


def submission_rows(rows: list[Imc2025Row], assigned: Assigned) -> list[list[str]]:
    """The CSV rows for ``rows``: an image not in ``assigned`` is an outlier without a pose."""
    out = []
    for row in rows:
        scene, pose = assigned.get((row.dataset, row.name), (OUTLIERS, None))
        R, t = (format_array(pose[0]), format_array(pose[1])) if pose is not None else (NAN_ROTATION, NAN_TRANSLATION)
        out.append([row.image_id, row.dataset, scene, row.image, R, t])
    return out


def write_imc2025_submission(path: str | Path, rows: list[Imc2025Row], assigned: Assigned) -> None:
    """Write the submission CSV atomically."""
    write_csv_atomic(path, IMC2025_COLUMNS, submission_rows(rows, assigned))


def read_previous_imc2025(path: str | Path, rows: list[Imc2025Row]) -> Assigned:
    """The clustered rows (not ``outliers``) of an earlier IMC2025 submission at ``path`` for the rows of this run.

    Rows this run does not expect are ignored; an unreadable file gives nothing (with a warning).
    """
    wanted = {(r.image_id, r.dataset, r.image): (r.dataset, r.name) for r in rows}
    out: Assigned = {}
    for rec in earlier_records(path):
        key = wanted.get((rec.get("image_id") or "", rec.get("dataset") or "", rec.get("image") or ""))
        scene = (rec.get("scene") or "").strip()
        if key is not None and scene and scene != OUTLIERS:
            out[key] = (scene, parse_pose(rec))
    return out
