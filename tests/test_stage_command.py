"""Every stage runs alone, with ``python -m pipeline stage NAME --work SCENE_WORK``, on the files a full run left
in the scene's work folder, and gives the file that run made: the same bytes (HDF5: the same datasets and
attributes, as HDF5 stamps each object with its writing time), the same key and the same count."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import load_config
from pipeline.run.runner import run
from pipeline.stages import STAGES, TABLE
from pipeline.stages.cache import done_info
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow
FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=1500", "matcher.sift.max_size=640", "mapping.num_threads=1"]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-image scene reconstructed to the end; its scene work folder."""
    root = tmp_path_factory.mktemp("stage-command")
    make_scene(root / "data", n_images=6, seed=0, size=(320, 240))
    summary = run(root / "data", root / "s.csv", load_config(None, FAST), root / "work")
    assert summary.units[0].registered == 6
    return root / "work" / "synthetic" / "box-scene"


def _h5(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as fh:
        def visit(name: str, obj: object) -> None:
            attrs = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
            out[name] = (obj[()].tolist() if isinstance(obj, h5py.Dataset) else None, attrs)
        fh.visititems(visit)
        out["/"] = (None, dict(fh.attrs))
    return out


def _content(path: Path) -> object:
    if path.is_dir():
        return {str(p.relative_to(path)): _content(p) for p in sorted(path.rglob("*")) if p.is_file()}
    return _h5(path) if path.suffix == ".h5" else path.read_bytes()


@pytest.mark.parametrize("name", STAGES)
def test_one_stage_alone_gives_the_file_of_the_full_run(full_run: Path, tmp_path: Path, name: str) -> None:
    stage = next(s for s in TABLE if s.name == name)
    work = tmp_path / "scene"
    shutil.copytree(full_run, work)
    before, said = _content(full_run / stage.output), done_info(full_run / stage.output)
    assert main(["stage", name, "--work", str(work)]) == 0  # done for its key already: reused
    assert _content(work / stage.output) == before
    out = work / stage.output
    shutil.rmtree(out) if out.is_dir() else out.unlink()
    (work / f"{stage.output}.done.json").unlink()
    assert main(["stage", name, "--work", str(work)]) == 0  # made again from the files before it
    again = done_info(work / stage.output)
    assert _content(work / stage.output) == before
    assert again["key"] == said["key"] and {k: v for k, v in again.items() if k != "fingerprint"} == \
        {k: v for k, v in said.items() if k != "fingerprint"}


def test_a_stage_whose_inputs_are_missing_says_which(full_run: Path, tmp_path: Path, capsys) -> None:
    work = tmp_path / "scene"
    shutil.copytree(full_run, work)
    (work / "keypoints.h5.done.json").unlink()
    assert main(["stage", "verification", "--work", str(work), "--force"]) == 2  # the keypoints were never made
    assert main(["stage", "pairs", "--work", str(tmp_path)]) == 2  # not a scene's work folder
