"""``orientation.json``: how each image of a scene is turned in its file, ``{"rotations": {name: degrees}}``
(90, 180 or 270; images stored upright are left out). Matchers that are not rotation invariant match
those images turned upright (:mod:`pipeline.stages.orientation`)."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.io.atomic import write_text_atomic
from pipeline.io.limits import MAX_TABLE_BYTES, read_text


def write_rotations(path: Path, rotations: dict[str, int]) -> None:
    """Write ``orientation.json`` atomically (only the turned images)."""
    write_text_atomic(path, json.dumps({"rotations": {n: d for n, d in sorted(rotations.items()) if d}}, indent=1))


def read_rotations(path: Path) -> dict[str, int]:
    """The turn of every image that is stored turned (degrees)."""
    return {str(n): int(d) for n, d in json.loads(read_text(path, MAX_TABLE_BYTES, "orientation file"))["rotations"].items()}
