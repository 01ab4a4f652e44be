"""``scene.json``: what a run says of one scene before its stages run (its dataset and name, the folder its
images are read from, and its images), so that every stage, and ``python -m pipeline stage``, finds them
in the scene's work folder."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.infra.failures import InputError
from pipeline.io.atomic import write_text_atomic
from pipeline.io.limits import MAX_TABLE_BYTES, read_text


class SceneFileError(InputError):
    """A ``scene.json`` that is missing or cannot be read; the message names it."""


@dataclass(frozen=True)
class SceneFile:
    """One scene: ``dataset/scene``, its image folder and its images (file names in that folder)."""

    dataset: str
    scene: str
    image_dir: Path
    names: tuple[str, ...]

    @property
    def key(self) -> str:
        """``dataset/scene``."""
        return f"{self.dataset}/{self.scene}"


def write_scene_file(path: Path, scene: SceneFile) -> None:
    """Write ``scene.json`` atomically (the image folder as an absolute path)."""
    write_text_atomic(path, json.dumps({"dataset": scene.dataset, "scene": scene.scene,
                                        "image_dir": str(Path(scene.image_dir).resolve()),
                                        "names": sorted(scene.names)}, indent=1))


def read_scene_file(path: Path) -> SceneFile:
    """Read ``scene.json``; SceneFileError naming it when it is missing or malformed."""
    try:
        data = json.loads(read_text(path, MAX_TABLE_BYTES, "scene file"))
        return SceneFile(str(data["dataset"]), str(data["scene"]), Path(data["image_dir"]),
                         tuple(str(n) for n in data["names"]))
    except FileNotFoundError:
        raise SceneFileError(f"{path}: no scene file (not a scene's work folder, or its run has not started)") from None
    except (OSError, ValueError, KeyError, TypeError, InputError) as exc:
        raise SceneFileError(f"{path}: not a readable scene file ({type(exc).__name__}: {str(exc)[:200]})") from None
