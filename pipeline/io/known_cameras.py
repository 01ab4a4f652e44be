"""Known intrinsics, read from COLMAP's ``cameras.txt`` (one camera per image size: every image of that size
gets it) or from a per-image CSV in the layout of IMC's ``calibration.csv`` (an ``image``, ``image_path`` or
``image_name`` column, matched by file name, and ``calibration_matrix``: K's 9 numbers ``;``-joined, pixel
centres at integers). The cameras come back in COLMAP's convention (the image corner is the origin)."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from pipeline.infra.failures import InputError
from pipeline.io.limits import MAX_TABLE_BYTES, read_text

IMAGE_COLUMNS = ("image", "image_path", "image_name")


class KnownCamerasError(InputError):
    """A known-cameras file that cannot be used; the message names it and the line."""


@dataclass(frozen=True)
class KnownCamera:
    """One camera as COLMAP describes it: model name, size and parameters (COLMAP's pixel origin)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]


def read_known_cameras(path: Path, sizes: dict[str, tuple[int, int]]) -> dict[str, KnownCamera]:
    """The known camera of each image of ``sizes`` (name -> (width, height)) that the file gives one."""
    text = read_text(path, MAX_TABLE_BYTES, "known cameras file")
    if path.suffix.lower() == ".txt":
        by_size: dict[tuple[int, int], KnownCamera] = {}
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.startswith("#"):
                continue
            fields = line.split()
            try:
                camera = KnownCamera(fields[1], int(fields[2]), int(fields[3]), tuple(float(v) for v in fields[4:]))
            except (IndexError, ValueError):
                raise KnownCamerasError(f"{path}, line {n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...") from None
            if (camera.width, camera.height) in by_size and by_size[(camera.width, camera.height)] != camera:
                raise KnownCamerasError(f"{path}, line {n}: a second camera of {camera.width}x{camera.height}: "
                                        "which images use which cannot be told by size; give a per-image CSV")
            by_size[(camera.width, camera.height)] = camera
        return {name: by_size[size] for name, size in sizes.items() if size in by_size}
    rows = list(csv.DictReader(io.StringIO(text, newline="")))
    column = next((c for c in IMAGE_COLUMNS if rows and c in rows[0]), None)
    if column is None or "calibration_matrix" not in (rows[0] if rows else {}):
        raise KnownCamerasError(f"{path}: expected an image column ({', '.join(IMAGE_COLUMNS)}) and calibration_matrix")
    wanted = {PurePosixPath(n).name: n for n in sizes}
    out = {}
    for n, row in enumerate(rows, 2):
        name = wanted.get(PurePosixPath(str(row[column]).replace("\\", "/")).name)
        if name is None:
            continue
        try:
            k = [float(v) for v in str(row["calibration_matrix"]).split(";")]
        except ValueError:
            k = []
        if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
            raise KnownCamerasError(f"{path}, line {n}: calibration_matrix must be 9 ';'-joined numbers, fx and fy > 0")
        width, height = sizes[name]
        out[name] = KnownCamera("PINHOLE", width, height, (k[0], k[4], k[2] + 0.5, k[5] + 0.5))
    return out
