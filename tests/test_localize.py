"""``python -m pipeline localize``: new images' poses in a model written by ``reconstruct --model-out``, the
model unchanged, checked against a synthetic scene's exact ground truth."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.sfm.geometry import similarity
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

FAST = ["--config", "configs/fast_cpu.yaml", "--set", "matcher.sift.max_keypoints=2000"]
QUERIES = ("0004.png", "0007.png")


def _digest(folder: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def test_queries_are_localized_within_a_degree_and_the_model_is_unchanged(tmp_path: Path) -> None:
    scene = make_scene(tmp_path / "data", n_images=10, seed=2)
    photos, queries = tmp_path / "photos", tmp_path / "queries"
    photos.mkdir()
    queries.mkdir()
    for name in scene.names:
        shutil.copy(scene.image_dir / name, (queries if name in QUERIES else photos) / name)
    (queries / "notes.txt").write_text("not an image")  # ignored: only images are queries
    shutil.copy(scene.image_dir / "0000.png", queries / "blank.png")
    import cv2

    cv2.imwrite(str(queries / "blank.png"), np.full((480, 640), 90, np.uint8))  # nothing to match: no pose
    model = tmp_path / "model"
    assert main(["reconstruct", str(photos), "--work", str(tmp_path / "work"), "--model-out", str(model), *FAST]) == 0
    before = _digest(model)
    out = tmp_path / "poses.csv"
    assert main(["localize", "--model", str(model), "--out", str(out), str(queries), *FAST[2:]]) == 3  # one failed
    assert _digest(model) == before
    with open(out, newline="") as fh:
        rows = {r["image"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {*QUERIES, "blank.png"}
    assert rows["blank.png"]["rotation_matrix"] == "" and rows["blank.png"]["inliers"] == "0"
    # The model's frame is a similarity of the ground truth's: found from the model's own cameras.
    import pycolmap

    from pipeline.io.models import poses_by_name

    poses = poses_by_name(pycolmap.Reconstruction(str(model / "sparse" / "0")))
    names = sorted(poses)
    centre = {n: -poses[n][0].T @ poses[n][1] for n in names}
    scale, R, t = similarity(np.array([centre[n] for n in names]), np.array([scene.centre(n) for n in names]))
    extent = np.ptp(np.array([scene.centre(n) for n in scene.names]), axis=0).max()
    for q in QUERIES:
        Rq = np.array([float(v) for v in rows[q]["rotation_matrix"].split(";")]).reshape(3, 3)
        tq = np.array([float(v) for v in rows[q]["translation_vector"].split(";")])
        assert int(rows[q]["inliers"]) > 100
        # rotation: the query's camera axes taken to the GT frame
        err = Rq @ R.T @ scene.R[q].T
        angle = np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1)))
        assert angle < 1.0, (q, angle)
        position = scale * R @ (-Rq.T @ tq) + t
        assert np.linalg.norm(position - scene.centre(q)) < 0.01 * extent, q
