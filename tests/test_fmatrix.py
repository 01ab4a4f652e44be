"""IMC2022 fundamental-matrix submissions on synthetic pairs with exact ground truth."""

from __future__ import annotations

import csv
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.metrics.imc2022 import evaluate_fundamental, mean_average_accuracy
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop


def test_fmatrix_submission_recovers_relative_poses(tmp_path: Path) -> None:
    scene = make_scene(tmp_path / "synth", n_images=5, seed=2)
    batch = tmp_path / "imc2022" / "test_images" / "b1"
    batch.mkdir(parents=True)
    for name in scene.names:
        shutil.copy(scene.image_dir / name, batch / name)
    ids = [Path(n).stem for n in scene.names]
    pairs = [(ids[0], ids[1]), (ids[1], ids[2]), (ids[2], ids[3]), (ids[3], ids[4]), (ids[0], "missing")]
    with open(tmp_path / "imc2022" / "test.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["sample_id", "batch_id", "image_1_id", "image_2_id"])
        for a, b in pairs:
            w.writerow([f"phototourism;b1;{a}-{b}", "b1", a, b])
    out = tmp_path / "sub.csv"
    code = main(["fmatrix", "--data", str(tmp_path / "imc2022"), "--out", str(out), "--matcher", "sift",
                 "--work", str(tmp_path / "work"), "--set", "fmatrix.threshold_px=0.5"])
    assert code == 0
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["sample_id"] for r in rows] == [f"phototourism;b1;{a}-{b}" for a, b in pairs]
    errs = []
    for (a, b), row in zip(pairs[:-1], rows):
        values = row["fundamental_matrix"].split(" ")
        assert len(values) == 9
        F = np.array([float(v) for v in values]).reshape(3, 3)
        na, nb = f"{a}.png", f"{b}.png"
        errs.append(evaluate_fundamental(F, scene.K[na], scene.R[na], scene.t[na], scene.K[nb], scene.R[nb], scene.t[nb]))
    err_q, err_t = np.array(errs).T
    assert err_q.max() < 2.0, err_q
    # Synthetic units are metres at a 6 m rig: the IMC2022 thresholds (0.2-5 m) are loose here.
    assert mean_average_accuracy(err_q, err_t) > 0.7
    assert rows[-1]["fundamental_matrix"] == " ".join(["0.00000000e+00"] * 9)  # missing image: zero F


def test_fmatrix_missing_test_csv_is_a_clear_error(tmp_path: Path, caplog) -> None:
    with caplog.at_level(logging.ERROR):
        code = main(["fmatrix", "--data", str(tmp_path), "--out", str(tmp_path / "o.csv"), "--matcher", "sift"])
    assert code == 2 and "test.csv not found" in caplog.text


def test_the_seed_draws_other_samples_and_the_mask_keeps_the_input_order() -> None:
    from pipeline.sfm.geometry import estimate_fundamental

    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(4, 8, 300)]  # points in front of both cameras
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    angle = np.deg2rad(8)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    x0 = (K @ X.T).T
    x1 = (K @ (R @ X.T + np.array([[-1.0], [0.1], [0.2]]))).T
    pts0, pts1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    outliers = rng.random(300) < 0.3
    pts1[outliers] = rng.uniform(0, 640, (outliers.sum(), 2))
    results = {seed: estimate_fundamental(pts0, pts1, 1.0, 0.999, 10000, seed) for seed in (0, 1, 2)}
    for _, mask in results.values():  # each mask is in the order of the input: the true inliers, not the others
        assert mask[~outliers].mean() > 0.95 and mask[outliers].mean() < 0.05
    assert not np.array_equal(results[0][0], results[1][0]) and not np.array_equal(results[1][0], results[2][0])
    again = estimate_fundamental(pts0, pts1, 1.0, 0.999, 10000, 1)
    assert np.array_equal(again[0], results[1][0]) and np.array_equal(again[1], results[1][1])  # deterministic


def _imc2022_train(scene, root: Path, scale: float = 1.0) -> Path:
    """``scene`` written as an IMC2022 train folder: ``<scene>/calibration.csv`` (space-separated K, R, T per image
    id) and ``scaling_factors.csv``."""
    folder = root / "train" / "b1"
    folder.mkdir(parents=True)
    with open(folder / "calibration.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_id", "camera_intrinsics", "rotation_matrix", "translation_vector"])
        for name in scene.names:
            w.writerow([Path(name).stem] + [" ".join(repr(float(v)) for v in np.ravel(m))
                                            for m in (scene.K[name], scene.R[name], scene.t[name])])
    (root / "train" / "scaling_factors.csv").write_text(f"scene,scaling_factor\nb1,{scale}\n")
    return root / "train"


def test_an_fmatrix_submission_is_scored_with_the_imc2022_metric(tmp_path: Path, capsys) -> None:
    from pipeline.metrics.imc2022 import fundamental_from_poses

    scene = make_scene(tmp_path / "synth", n_images=5, seed=2)
    train = _imc2022_train(scene, tmp_path / "imc2022")
    names = scene.names
    exact, bad = tmp_path / "exact.csv", tmp_path / "bad.csv"
    for path, good in ((exact, True), (bad, False)):
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["sample_id", "fundamental_matrix"])
            for a, b in [(names[0], names[1]), (names[1], names[3]), (names[2], names[4])]:
                F = fundamental_from_poses(scene.K[a], scene.R[a], scene.t[a], scene.K[b], scene.R[b], scene.t[b])
                F = F if good else np.eye(3)
                w.writerow([f"phototourism;b1;{Path(a).stem}-{Path(b).stem}", " ".join(f"{v:.8e}" for v in F.ravel())])
    assert main(["evaluate", "--metric", "imc2022", "--labels", str(train), "--submission", str(exact),
                 "--json", str(tmp_path / "scores.json")]) == 0
    assert "| phototourism | b1 | 1.0000 |" in capsys.readouterr().out
    assert main(["evaluate", "--metric", "imc2022", "--labels", str(train), "--submission", str(bad)]) == 0
    assert "| phototourism | b1 | 0.0000 |" in capsys.readouterr().out
    (tmp_path / "wrong.csv").write_text("sample_id,fundamental_matrix\nphototourism;b1;0000-nope,1 0 0 0 1 0 0 0 1\n")
    assert main(["evaluate", "--metric", "imc2022", "--labels", str(train), "--submission", str(tmp_path / "wrong.csv")]) == 2
    with pytest.raises(SystemExit) as usage:  # the other metrics need their thresholds
        main(["evaluate", "--metric", "imc2023", "--labels", str(train), "--submission", str(exact)])
    assert usage.value.code == 2
