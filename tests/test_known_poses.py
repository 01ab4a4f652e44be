"""``python -m pipeline triangulate``: points from known poses, the poses kept exactly (COLMAP's
point_triangulator), from an IMC-format CSV or COLMAP's images.txt."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.cli import main
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

FAST = ["--config", "configs/fast_cpu.yaml", "--set", "matcher.sift.max_keypoints=2000"]


def test_known_poses_are_kept_exactly_and_points_triangulated(tmp_path: Path) -> None:
    scene = make_scene(tmp_path / "data", n_images=8, seed=4)
    labels = tmp_path / "data" / "train" / "train_labels.csv"
    model = tmp_path / "model"
    assert main(["triangulate", str(scene.image_dir), "--poses", str(labels), "--model-out", str(model),
                 "--work", str(tmp_path / "work"), *FAST]) == 0
    rec = pycolmap.Reconstruction(str(model / "sparse" / "0"))
    assert rec.num_reg_images() == 8 and rec.num_points3D() > 1000 and rec.compute_mean_reprojection_error() < 0.5
    for image in rec.images.values():
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), scene.R[image.name], atol=1e-12)
        np.testing.assert_allclose(pose.translation, scene.t[image.name], atol=1e-12)
    with open(tmp_path / "data" / "train" / "calibration.csv", newline="") as fh:
        focal = float(next(csv.DictReader(fh))["calibration_matrix"].split(";")[0])
    (camera,) = rec.cameras.values()
    assert abs(camera.mean_focal_length() / focal - 1) < 0.01  # the intrinsics refined, the poses fixed
    # COLMAP's images.txt gives the same poses; an image without one is left out (exit 3)
    rec.write_text(str(tmp_path))
    lines = (tmp_path / "images.txt").read_text().splitlines()
    header = [line for line in lines if line.startswith("#")]
    body = [line for line in lines if not line.startswith("#")]
    dropped = next(i for i in range(0, len(body), 2) if body[i].split()[-1] == scene.names[0])
    (tmp_path / "poses.txt").write_text("\n".join(header + body[:dropped] + body[dropped + 2:]) + "\n")
    again = tmp_path / "again"
    assert main(["triangulate", str(scene.image_dir), "--poses", str(tmp_path / "poses.txt"), "--model-out", str(again),
                 "--work", str(tmp_path / "work"), *FAST]) == 3
    rec2 = pycolmap.Reconstruction(str(again / "sparse" / "0"))
    assert rec2.num_reg_images() == 7 and scene.names[0] not in {im.name for im in rec2.images.values() if im.has_pose}
    for image in rec2.images.values():
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), scene.R[image.name], atol=1e-9)
