"""Tests of ``python -m pipeline evaluate`` and ``pipeline.metrics.evaluate.evaluate``."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.metrics.evaluate import evaluate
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
    _, thresholds_csv, labels = small_labels(tmp_path)
    renamed = labels.rename(columns={"image_path": "image_name"})
    renamed["image_name"] = renamed["image_name"].str.rsplit("/", n=1).str[-1]  # bare file names
    submission = as_submission(labels, prefix="test/").iloc[1:]  # one of 6 images missing
    with pytest.raises(TableError, match="is missing from the submission"):
        evaluate(renamed, thresholds_csv, submission, metric="imc2024")
    result = evaluate(renamed, thresholds_csv, submission, metric="imc2024", allow_missing=True)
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
    # the missing camera is unregistered: its 5 pairs out of 15 fail every threshold
    result = evaluate(labels_csv, thresholds_csv, submission, allow_missing=True)
    assert result["mean"] == pytest.approx(10 / 15)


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


# ---------------------------------------------------------------- unusable poses, missing images, bad files
METRICS = ["imc2023", "imc2024", "imc2025"]
BAD_POSES = {  # column, value: each makes the pose of one image unusable
    "nan_rotation": ("rotation_matrix", "nan;0;0;0;1;0;0;0;1"),
    "inf_translation": ("translation_vector", "inf;0;0"),
    "scaled_rotation": ("rotation_matrix", "2;0;0;0;2;0;0;0;2"),
    "reflection": ("rotation_matrix", "-1;0;0;0;1;0;0;0;1"),
}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """``python -m pipeline evaluate ARGS`` in-process: exit status, stdout, stderr."""
    rc = main(["evaluate", *args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def evaluate_args(labels: Path, thresholds: Path, submission: Path, metric: str, *extra: str) -> list[str]:
    return ["--labels", str(labels), "--thresholds", str(thresholds), "--submission", str(submission),
            "--metric", metric, *extra]


def evaluate_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "pipeline.metrics.evaluate" and r.levelno == logging.WARNING]


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("bad", list(BAD_POSES))
def test_unusable_pose_scores_as_unregistered(tmp_path, capsys, caplog, metric, bad):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    column, value = BAD_POSES[bad]
    sub = as_submission(labels)
    sub.loc[2, column] = value  # d/s/images/0002.jpg, line 4
    submission = tmp_path / "bad_pose.csv"
    sub.to_csv(submission, index=False)
    scores = tmp_path / "scores.json"
    with caplog.at_level(logging.WARNING, logger="pipeline.metrics.evaluate"):
        rc, _, err = run_cli(evaluate_args(labels_csv, thresholds_csv, submission, metric, "--json", str(scores)),
                             capsys)
    assert rc == 0 and "Traceback" not in err
    warnings = evaluate_warnings(caplog)
    assert len(warnings) == 1
    assert str(submission) in warnings[0] and "'d/s/images/0002.jpg' (line 4" in warnings[0]
    assert "1 " in warnings[0] and "unregistered" in warnings[0]
    score = json.loads(scores.read_text())["mean"]
    assert score < 1.0
    # the same as leaving the image out under --allow-missing
    assert score == evaluate(labels_csv, thresholds_csv, as_submission(labels).drop(index=2), metric,
                             allow_missing=True)["mean"]
    if metric == "imc2023":  # its 5 pairs out of 15 fail every threshold
        assert score == pytest.approx(10 / 15)


def test_imc2025_nan_poses_are_unregistered_not_errors(tmp_path, caplog):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    sub = as_submission(labels)
    sub.loc[[0, 3], ["rotation_matrix", "translation_vector"]] = [";".join(["nan"] * 9), "nan;nan;nan"]
    with caplog.at_level(logging.WARNING, logger="pipeline.metrics.evaluate"):
        result = evaluate(labels_csv, thresholds_csv, sub, metric="imc2025")
    (warning,) = evaluate_warnings(caplog)
    assert "2 unregistered (non-finite) pose(s)" in warning
    assert result["maa"]["d"] == pytest.approx((6 - 2 - 3) / (6 - 3)) and result["clusterness"]["d"] == 1.0


@pytest.mark.parametrize("metric", METRICS)
def test_missing_images_error_or_one_warning_for_every_metric(tmp_path, capsys, caplog, metric):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    submission = tmp_path / "sub.csv"
    as_submission(labels).drop(index=[1, 4]).to_csv(submission, index=False)
    args = evaluate_args(labels_csv, thresholds_csv, submission, metric)
    rc, out, err = run_cli(args, capsys)
    assert rc == 2 and out == "" and "Traceback" not in err
    assert err.count("\n") == 1 and err.startswith(f"error: {submission}: image 'd/s/images/0001.jpg'")
    assert "missing from the submission" in err and "--allow-missing" in err
    with caplog.at_level(logging.WARNING, logger="pipeline.metrics.evaluate"):
        rc, out, err = run_cli(args + ["--allow-missing"], capsys)
    assert rc == 0 and "mean over datasets" in out
    (warning,) = evaluate_warnings(caplog)
    assert warning.startswith(f"{submission}: 2 GT image(s) missing")
    assert "'d/s/images/0001.jpg' (d/s)" in warning and "'d/s/images/0004.jpg' (d/s)" in warning


def test_missing_images_warning_names_the_first_few(tmp_path, caplog):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    with caplog.at_level(logging.WARNING, logger="pipeline.metrics.evaluate"):
        evaluate(labels_csv, thresholds_csv, as_submission(labels).iloc[:1], "imc2024", allow_missing=True)
    (warning,) = evaluate_warnings(caplog)
    assert "5 GT image(s) missing" in warning and warning.endswith("and 2 more")


def _write(path: Path, data: str | bytes) -> Path:
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data)
    return path


HEADER = "image_path,dataset,scene,rotation_matrix,translation_vector\n"
BAD_FILES = {  # name: (which file, content or None for a folder, expected message part)
    "empty": ("submission", "", "the file is empty"),
    "blank_lines": ("submission", "\n \n", "the file is empty"),
    "not_utf8": ("submission", HEADER.encode() + "d/s/images/0000.jpg,d,s,\xe9".encode("latin-1"),
                 "not UTF-8 text (byte 0xe9"),
    "nul_bytes": ("submission", b"image_path\x00,dataset\n", "contains NUL bytes"),
    "a_folder": ("submission", None, "is not a regular file"),
    "too_many_fields": ("submission", HEADER + "d/s/images/0000.jpg,d,s,1;0;0;0;1;0;0;0;1,0;0;0,extra\n",
                        "line 2: 6 field(s) but the header (line 1) has 5"),
    "too_few_fields": ("submission", HEADER + "d/s/images/0000.jpg,d,s\n", "line 2: 3 field(s)"),
    "duplicate_column": ("submission", "image_path,dataset,scene,scene,rotation_matrix,translation_vector\n",
                         "names column(s) 'scene' more than once"),
    "no_image_column": ("submission", "dataset,scene,rotation_matrix,translation_vector\n",
                        "missing an image column"),
    "short_translation": ("submission", HEADER + "d/s/images/0000.jpg,d,s,1;0;0;0;1;0;0;0;1,0;0\n",
                          "line 2, column 'translation_vector': expected 3"),
    "text_in_matrix": ("submission", HEADER + "d/s/images/0000.jpg,d,s,1;0;0;0;one;0;0;0;1,0;0;0\n",
                       "line 2, column 'rotation_matrix': '1;0;0;0;one;0;0;0;1' is not"),
    "header_only": ("submission", HEADER, "missing from the submission"),
    "labels_empty": ("labels", "", "the file is empty"),
    "labels_header_only": ("labels", HEADER, "no labelled images"),
    "labels_nan_pose": ("labels", HEADER + "d/s/images/0000.jpg,d,s,nan;0;0;0;1;0;0;0;1,0;0;0\n",
                        "line 2: the GT pose of image 'd/s/images/0000.jpg' has a non-finite value"),
    "thresholds_not_utf8": ("thresholds", b"dataset,scene,thresholds\nd,s\xff,0.1\n", "not UTF-8 text"),
    "thresholds_no_column": ("thresholds", "dataset,scene,other\nd,s,1\n", "needs the column 'thresholds'"),
    "thresholds_other_scene": ("thresholds", "dataset,scene,thresholds\nx,y,0.1;0.2;0.5\n",
                               "no thresholds for scene d/s"),
}


@pytest.mark.parametrize("metric", ["imc2023", "imc2025"])
@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_file_is_one_line_and_exit_2(tmp_path, capsys, case, metric):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    paths = {"labels": labels_csv, "thresholds": thresholds_csv, "submission": tmp_path / "sub.csv"}
    as_submission(labels).to_csv(paths["submission"], index=False)
    which, content, expected = BAD_FILES[case]
    bad = tmp_path / f"bad_{case}.csv"
    if content is None:
        bad.mkdir()
    else:
        _write(bad, content)
    paths[which] = bad
    rc, out, err = run_cli(evaluate_args(paths["labels"], paths["thresholds"], paths["submission"], metric), capsys)
    assert rc == 2 and out == ""
    assert "Traceback" not in err and err.count("\n") == 1
    assert err.startswith("error: ") and str(bad) in err and expected in err


def test_unreadable_file_is_one_line(tmp_path, capsys, monkeypatch):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    submission = tmp_path / "locked.csv"
    as_submission(labels).to_csv(submission, index=False)
    import pipeline.io.limits

    def refusing_open(path, *args, **kwargs):
        if Path(path).name == "locked.csv":  # chmod 000 does not stop root: fake the refusal
            raise PermissionError(13, "Permission denied", str(path))
        return open(path, *args, **kwargs)

    monkeypatch.setattr(pipeline.io.limits, "open", refusing_open, raising=False)  # what the bounded reader opens with
    rc, _, err = run_cli(evaluate_args(labels_csv, thresholds_csv, submission, "imc2024"), capsys)
    assert rc == 2 and err == f"error: {submission}: cannot be read (Permission denied)\n"


def test_imc2025_needs_more_thresholds_than_it_skips(tmp_path, capsys):
    labels_csv, _, labels = small_labels(tmp_path)
    thresholds = _write(tmp_path / "th.csv", "dataset,scene,thresholds\nd,s,0.1;0.5\n")
    submission = tmp_path / "sub.csv"
    as_submission(labels).to_csv(submission, index=False)
    rc, _, err = run_cli(evaluate_args(labels_csv, thresholds, submission, "imc2025"), capsys)
    assert rc == 2 and "needs more than 2 'thresholds' per scene" in err and "Traceback" not in err


def test_unwritable_json_is_one_line(tmp_path, capsys):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    submission = tmp_path / "sub.csv"
    as_submission(labels).to_csv(submission, index=False)
    (tmp_path / "taken").write_text("a file, not a folder")
    target = tmp_path / "taken" / "scores.json"
    rc, _, err = run_cli(evaluate_args(labels_csv, thresholds_csv, submission, "imc2023", "--json", str(target)),
                         capsys)
    assert rc == 2 and err.startswith(f"error: {target}: cannot write") and "Traceback" not in err


@pytest.mark.slow
def test_nan_rotation_in_a_real_process_has_no_traceback(tmp_path):
    labels_csv, thresholds_csv, labels = small_labels(tmp_path)
    sub = as_submission(labels)
    sub.loc[0, "rotation_matrix"] = ";".join(["nan"] * 9)
    submission = tmp_path / "nan.csv"
    sub.to_csv(submission, index=False)
    bad = _write(tmp_path / "latin1.csv", HEADER.encode() + b"caf\xe9.jpg,d,s,1,1\n")
    repo = Path(__file__).resolve().parents[1]
    for path, rc in ((submission, 0), (bad, 2)):
        proc = subprocess.run([sys.executable, "-m", "pipeline", "evaluate",
                               *evaluate_args(labels_csv, thresholds_csv, path, "imc2023")],
                              check=False, cwd=repo, capture_output=True, text=True, timeout=60)
        assert proc.returncode == rc and "Traceback" not in proc.stderr, proc.stderr
    assert "error: " + str(bad) + ": not UTF-8 text" in proc.stderr


# ---------------------------------------------------------------- IMC2025 mAA with the scene size kept
def imc2025_files(tmp_path: Path) -> tuple[Path, Path, pd.DataFrame]:
    """Dataset d: GT scenes A (7 images), B (5 images), 1 outlier image with a NaN pose; IMC2025 layout."""
    frames = []
    for scene, n, seed in (("A", 7, 1), ("B", 5, 2)):
        rng = np.random.default_rng(seed)
        for k in range(n):
            q = rng.normal(size=4)
            w, x, y, z = q / np.linalg.norm(q)
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
            frames.append({"dataset": "d", "scene": scene, "image": f"{scene}{k}.png",
                           "rotation_matrix": ";".join(map(repr, R.ravel().tolist())),
                           "translation_vector": ";".join(map(repr, (rng.normal(size=3) * 2).tolist()))})
    frames.append({"dataset": "d", "scene": "outliers", "image": "junk.png",
                   "rotation_matrix": ";".join(["nan"] * 9), "translation_vector": "nan;nan;nan"})
    labels = pd.DataFrame(frames)
    labels_csv = tmp_path / "labels2025.csv"
    labels.to_csv(labels_csv, index=False)
    thresholds_csv = _write(tmp_path / "th2025.csv", "dataset,scene,thresholds\n"
                            "d,A,0.025;0.05;0.1;0.2;0.5;1.0\nd,B,0.025;0.05;0.1;0.2;0.5;1.0\n")
    return labels_csv, thresholds_csv, labels


def test_imc2025_reports_maa_with_the_scene_size_kept(tmp_path, capsys):
    labels_csv, thresholds_csv, labels = imc2025_files(tmp_path)
    sub = labels[["dataset", "scene", "image", "rotation_matrix", "translation_vector"]].copy()
    perfect = tmp_path / "perfect.csv"
    sub.to_csv(perfect, index=False)
    scores = tmp_path / "scores.json"
    rc, out, _ = run_cli(evaluate_args(labels_csv, thresholds_csv, perfect, "imc2025", "--json", str(scores)), capsys)
    result = json.loads(scores.read_text())
    assert rc == 0 and result["maa"] == result["maa_kept"] == {"d": 1.0} and result["mean"] == 1.0
    assert "mAA 1.0000, mAA (size kept) 1.0000, clusterness 1.0000" in out
    # every image of B labelled outliers, and outliers the first cluster of the file: B's best
    # cluster is the outliers column, whose size 0 drops B's 5 images from the official denominator
    sub.loc[sub["scene"] == "B", "scene"] = "outliers"
    corner = tmp_path / "corner.csv"
    pd.concat([sub[sub["scene"] == "outliers"], sub[sub["scene"] != "outliers"]]).to_csv(corner, index=False)
    rc, out, _ = run_cli(evaluate_args(labels_csv, thresholds_csv, corner, "imc2025", "--json", str(scores)), capsys)
    result = json.loads(scores.read_text())
    numerator = 4 * (7 - 3)  # 4 thresholds after the 2 skipped, A's 7 cameras registered
    assert result["maa"]["d"] == pytest.approx(numerator / (4 * (7 + 0 - 2 * 3)))  # 4.0: above 1
    assert result["maa_kept"]["d"] == pytest.approx(numerator / (4 * (7 + 5 - 2 * 3)))
    assert f"mAA 4.0000, mAA (size kept) {numerator / 24:.4f}, clusterness 1.0000" in out
    # with a real cluster first, B falls on it and both values agree
    sub.to_csv(corner, index=False)
    result = evaluate(labels_csv, thresholds_csv, corner, metric="imc2025")
    assert result["maa"]["d"] == result["maa_kept"]["d"] == pytest.approx(numerator / 24)
