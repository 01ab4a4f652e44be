"""``images.json``: what the images stage found of each image of a scene: its content identity (SHA-1 of its
bytes), size and EXIF (focal in pixels, make, model, orientation), by image name."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.infra.failures import InputError
from pipeline.io.atomic import write_text_atomic
from pipeline.io.limits import MAX_TABLE_BYTES, read_text


@dataclass(frozen=True)
class ImageInfo:
    """What the pipeline knows of one image file: its content identity, size and EXIF focal (pixels)."""

    sha1: str
    width: int
    height: int
    exif_focal: float | None
    make: str = ""
    model: str = ""
    orientation: int = 1

    @property
    def identity(self) -> str:
        """The image's identity in cache keys: a hash of its bytes."""
        return self.sha1


class SurveyError(InputError):
    """An ``images.json`` that cannot be read (asked for strictly); the message names it."""


def read_survey(path: Path, strict: bool = False) -> dict[str, ImageInfo]:
    """A previous survey (``images.json``), or nothing when it is absent or unreadable (``strict``: a
    SurveyError naming the file instead, for commands that read a scene's files as they are)."""
    try:
        if Path(path).is_symlink():
            raise OSError(f"{path}: a symbolic link")
        data = json.loads(read_text(path, MAX_TABLE_BYTES, "image survey"))
        return {str(name): ImageInfo(**info) for name, info in data.items()}
    except (OSError, ValueError, TypeError, AttributeError, InputError) as exc:
        if strict:
            raise SurveyError(f"{path}: not a readable image survey ({type(exc).__name__}: "
                              f"{str(exc)[:200]}); rerun the scene to make it again") from None
        return {}


def write_survey(path: Path, infos: dict[str, ImageInfo]) -> None:
    """Write ``images.json`` atomically."""
    write_text_atomic(path, json.dumps({n: asdict(i) for n, i in sorted(infos.items())}, indent=1, sort_keys=True))
