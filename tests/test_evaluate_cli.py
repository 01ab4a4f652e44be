"""Tests of ``python -m pipeline evaluate`` and ``pipeline.evaluate.evaluate``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.evaluate import evaluate
from pipeline.metrics.tables import TableError, image_key

SUBMISSION_COLUMNS = ["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"]


def as_submission(labels: pd.DataFrame, prefix: str = "") -> pd.DataFrame:
    """A submission in the official column order built from labels (optionally prefixing image paths)."""
    sub = labels.rename(columns={"image_name": "image_path", "image": "image_path"})[SUBMISSION_COLUMNS].copy()
    sub["image_path"] = prefix + sub["image_path"]
    return sub


def small_labels(tmp_path: Path) -> tuple[Path, Path, pd.DataFrame]:
    """A 6-camera scene d/s in IMC2023 layout plus a thresholds file with every column."""
    rng = np.random.default_rng(0)
    rows = []
    for k in range(6):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        t = rng.normal(size=3) * 2
        rows.append({"dataset": "d", "scene": "s", "image_path": f"d/s/images/{k:04d}.jpg",
                     "rotation_matrix": ";".join(map(repr, R.ravel().tolist())),
                     "translation_vector": ";".join(map(repr, t.tolist()))})
    labels = pd.DataFrame(rows)
    labels_csv = tmp_path / "labels.csv"
    labels.to_csv(labels_csv, index=False)
    thresholds_csv = tmp_path / "thresholds.csv"
    pd.DataFrame([{"dataset": "d", "scene": "s", "thresholds": "0.025;0.05;0.1;0.2;0.5;1.0",
                   "rotation_thresholds_deg": ";".join(str(v) for v in range(1, 11)),
                   "translation_thresholds_m": ";".join(str(v) for v in np.geomspace(0.05, 0.5, 10))}]
                 ).to_csv(thresholds_csv, index=False)
    return labels_csv, thresholds_csv, labels


@pytest.mark.parametrize("metric", ["imc2023", "imc2024"])
def test_train_labels_against_themselves(imc_train, tmp_path, capsys, metric):
    labels = pd.read_csv(imc_train / "train_labels.csv", dtype=str)
    submission = tmp_path / "submission.csv"
    as_submission(labels, prefix="train/").to_csv(submission, index=False)
    out_json = tmp_path / "out" / "scores.json"
    rc = main(["evaluate", "--labels", str(imc_train / "train_labels.csv"),
               "--thresholds", str(imc_train / "train_thresholds.csv"), "--submission", str(submission),
               "--metric", metric, "--json", str(out_json)])
    assert rc == 0
    result = json.loads(out_json.read_text())
    assert set(result) == {"metric", "mean", "datasets", "scenes"}
    assert result["metric"] == metric and result["mean"] == 1.0
    assert set(result["datasets"]) == set(labels["dataset"])
    assert result["scenes"]["strecha/fountain-P11"] == 1.0 and len(result["scenes"]) == 3
    stdout = capsys.readouterr().out
    assert "| strecha | fountain-P11 | 1.0000 |" in stdout and "mean over datasets" in stdout


def test_train_labels_imc2025_clusters_equal_scenes(imc_train):
    labels = pd.read_csv(imc_train / "train_labels.csv", dtype=str)
    result = evaluate(imc_train / "train_labels.csv", imc_train / "train_thresholds.csv", as_submission(labels),
                      metric="imc2025")
    assert result["mean"] == 1.0 and result["clusterness"] == {"strecha": 1.0, "middlebury": 1.0}
    merged = as_submission(labels)
    merged["scene"] = "cluster0"  # fountain-P11 (11) and herzjesu-P8 (8) merged: clusterness 19 / 38
    result = evaluate(imc_train / "train_labels.csv", imc_train / "train_thresholds.csv", merged, metric="imc2025")
    assert result["clusterness"]["strecha"] == pytest.approx(0.5)
    assert result["datasets"]["strecha"] == pytest.approx(2 / 3)


def test_imc2024_labels_with_image_name_and_missing_images(tmp_path):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    renamed = labels.rename(columns={"image_path": "image_name"})
    renamed["image_name"] = renamed["image_name"].str.rsplit("/", n=1).str[-1]  # bare file names
    submission = as_submission(labels, prefix="test/").iloc[1:]  # one of 6 images missing
    result = evaluate(renamed, thresholds_csv, submission, metric="imc2024")
    assert result["mean"] == pytest.approx((6 - 1 - 3) / (6 - 3))


def test_imc2023_missing_image_is_an_error_unless_allowed(tmp_path, capsys):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    submission = tmp_path / "sub.csv"
    as_submission(labels).iloc[:-1].to_csv(submission, index=False)
    args = ["evaluate", "--labels", str(labels_csv), "--thresholds", str(thresholds_csv), "--submission", str(submission)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "d/s/images/0005.jpg" in err and "missing from the submission" in err and str(submission) in err
    assert main(args + ["--allow-missing"]) == 0
    # the identity pose of the missing camera breaks its 5 pairs out of 15
    result = evaluate(labels_csv, thresholds_csv, submission, allow_missing=True)
    assert result["mean"] <= 10 / 15 + 1e-12


def test_wrong_column_name_is_a_clear_error(tmp_path, capsys):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    submission = tmp_path / "bad_columns.csv"
    as_submission(labels).rename(columns={"rotation_matrix": "rotation"}).to_csv(submission, index=False)
    rc = main(["evaluate", "--labels", str(labels_csv), "--thresholds", str(thresholds_csv),
               "--submission", str(submission)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {submission}: missing column(s) 'rotation_matrix'")
    assert "Traceback" not in err


def test_malformed_rotation_names_file_line_and_column(tmp_path, capsys):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    sub = as_submission(labels)
    sub.loc[1, "rotation_matrix"] = "1;0;0;0;1;0;0;0"  # 8 numbers, data row 2 = line 3
    submission = tmp_path / "bad_rotation.csv"
    sub.to_csv(submission, index=False)
    rc = main(["evaluate", "--labels", str(labels_csv), "--thresholds", str(thresholds_csv),
               "--submission", str(submission), "--metric", "imc2024"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == (f"error: {submission}, line 3, column 'rotation_matrix': expected 9 "
                                               f"';'-separated numbers, got 8 in '1;0;0;0;1;0;0;0'")
    sub.loc[1, "rotation_matrix"] = "1;0;0;0;x;0;0;0;1"
    with pytest.raises(TableError, match=r"line 3, column 'rotation_matrix': '1;0;0;0;x;0;0;0;1' is not"):
        evaluate(labels_csv, thresholds_csv, sub)


def test_missing_thresholds_column_for_the_metric(tmp_path):
    labels_csv, _, labels = small_labels(tmp_path)
    thresholds_csv = tmp_path / "th2024.csv"
    pd.DataFrame([{"dataset": "d", "scene": "s", "thresholds": "0.1;0.2;0.5"}]).to_csv(thresholds_csv, index=False)
    assert evaluate(labels_csv, thresholds_csv, as_submission(labels), metric="imc2024")["mean"] == 1.0
    with pytest.raises(TableError, match="rotation_thresholds_deg"):
        evaluate(labels_csv, thresholds_csv, as_submission(labels), metric="imc2023")


def test_image_key_rule():
    for path in ("test/strecha/fountain-P11/images/0000.jpg", "strecha/fountain-P11/images/0000.jpg",
                 "train\\strecha\\fountain-P11\\images\\0000.jpg", "0000.jpg", "images/0000.jpg"):
        assert image_key(path, "strecha", "fountain-P11") == "0000.jpg"
    assert image_key("train/ETs/et000.png", "ETs") == "et000.png"
    assert image_key("strecha/fountain-P11/images/0000.jpg", "strecha") == "fountain-P11/images/0000.jpg"
