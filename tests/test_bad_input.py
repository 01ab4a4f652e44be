"""Bad input: corrupt images, empty scenes, one-image scenes, missing folders, malformed CSVs."""

from __future__ import annotations

import csv
import logging
import shutil
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.config import load_config
from pipeline.run.runner import run
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop


def fast_config() -> dict:
    return load_config("configs/fast_cpu.yaml", ["matcher.sift.max_keypoints=2000"])


@pytest.fixture(scope="module")
def synth_images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    return make_scene(root, n_images=6, seed=1).image_dir


def _scene(root: Path, dataset: str, scene: str, images: list[Path]) -> Path:
    folder = root / "train" / dataset / scene / "images"
    folder.mkdir(parents=True)
    for path in images:
        shutil.copy(path, folder / path.name)
    return folder


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def bad_run(synth_images: Path, tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("bad")
    images = sorted(synth_images.glob("*.png"))
    _scene(root, "d", "good", images)
    corrupt = _scene(root, "d", "corrupt", images)
    (corrupt / images[2].name).write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    _scene(root, "d", "empty", [])
    _scene(root, "d", "single", images[:1])
    (root / "train" / "d" / "noimages").mkdir(parents=True)
    out = root / "submission.csv"
    summary = run(root, out, fast_config(), work=root / "work")
    return summary, out, images


def test_other_scenes_still_run(bad_run) -> None:
    summary, _, images = bad_run
    by_key = {s.key: s for s in summary.scenes}
    assert set(by_key) == {"d/good", "d/corrupt", "d/empty", "d/single", "d/noimages"}
    assert by_key["d/good"].registered == len(images)
    assert by_key["d/corrupt"].registered == len(images) - 1


def test_problems_name_the_file(bad_run) -> None:
    summary, _, images = bad_run
    by_key = {s.key: s for s in summary.scenes}
    corrupt_msgs = " ".join(by_key["d/corrupt"].problems)
    assert images[2].name in corrupt_msgs and "cannot decode" in corrupt_msgs
    assert any("empty scene" in p and "empty" in p for p in by_key["d/empty"].problems)
    assert any("at least 2" in p for p in by_key["d/single"].problems)
    assert any("missing images/ folder" in p and "noimages" in p for p in by_key["d/noimages"].problems)
    assert all(s.error is None for s in summary.scenes)


def test_affected_images_still_get_rows(bad_run) -> None:
    _, out, images = bad_run
    rows = {(r["scene"], Path(r["image_path"]).name): r for r in _rows(out)}
    for scene in ("good", "corrupt"):
        assert all((scene, p.name) in rows for p in images)
    assert ("single", images[0].name) in rows
    broken = rows[("corrupt", images[2].name)]
    assert broken["rotation_matrix"] == "1.0;0.0;0.0;0.0;1.0;0.0;0.0;0.0;1.0"
    assert broken["translation_vector"] == "0.0;0.0;0.0"
    assert rows[("corrupt", images[0].name)]["rotation_matrix"] != broken["rotation_matrix"]


def test_sample_submission_decides_rows_and_order(synth_images: Path, tmp_path: Path) -> None:
    images = sorted(synth_images.glob("*.png"))
    _scene(tmp_path, "d", "s", images[:4])
    (tmp_path / "test").mkdir()  # sample_submission rows name train scenes here via --split
    wanted = [f"d/s/images/{images[i].name}" for i in (3, 0, 2)] + ["d/missing/images/x.png"]
    with open(tmp_path / "sample_submission.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        for p in wanted:
            w.writerow([p, "d", p.split("/")[1], "0;0;0;0;0;0;0;0;0", "0;0;0"])
    out = tmp_path / "sub.csv"
    summary = run(tmp_path, out, fast_config(), work=tmp_path / "work", split="train")
    assert [r["image_path"] for r in _rows(out)] == wanted
    by_key = {s.key: s for s in summary.scenes}
    assert by_key["d/s"].images == 3 and by_key["d/s"].registered == 3
    assert any("does not exist" in p for p in by_key["d/missing"].problems)


def test_malformed_sample_submission_is_a_clear_error(synth_images: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    _scene(tmp_path, "d", "s", sorted(synth_images.glob("*.png"))[:2])
    bad = tmp_path / "sample_submission.csv"
    bad.write_text("image,dataset,scene_name\nd/s/images/0000.png,d,s\n")
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "reconstruct", "--data", str(tmp_path), "--out", str(tmp_path / "o.csv"),
         "--work", str(tmp_path / "w"), "--matcher", "sift"],
        capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], timeout=300,
    )
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "missing column(s) image_path" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o.csv").exists()


def test_scene_filter_keeps_every_sample_submission_row(synth_images: Path, tmp_path: Path) -> None:
    images = sorted(synth_images.glob("*.png"))
    for scene in ("a", "b"):
        _scene(tmp_path, "d", scene, images[:3])
    with open(tmp_path / "sample_submission.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        for scene in ("a", "b"):
            for p in images[:3]:
                w.writerow([f"d/{scene}/images/{p.name}", "d", scene, "0", "0"])
    out = tmp_path / "sub.csv"
    summary = run(tmp_path, out, fast_config(), work=tmp_path / "work", split="train", scenes=["d/a"])
    assert [s.key for s in summary.scenes] == ["d/a"]
    assert len(_rows(out)) == 6  # scene b was not run but keeps its (fallback) rows


def test_no_verified_pairs_never_reuses_an_older_model(synth_images: Path, tmp_path: Path) -> None:
    images = sorted(synth_images.glob("*.png"))
    _scene(tmp_path, "d", "s", images)
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    assert run(tmp_path, out, fast_config(), work=work).scenes[0].registered == len(images)
    strict = load_config("configs/fast_cpu.yaml", ["matcher.sift.max_keypoints=2000", "verification.min_inliers=100000"])
    for _ in range(2):  # computed, then cached: both must give no model
        res = run(tmp_path, out, strict, work=work).scenes[0]
        assert res.registered == 0 and res.pairs_verified == 0
        assert not list((work / "d" / "s" / "sparse").iterdir())


def test_unknown_config_key_is_a_clear_error(tmp_path: Path, caplog) -> None:
    with caplog.at_level(logging.ERROR):
        code = main(["reconstruct", "--data", str(tmp_path), "--out", str(tmp_path / "o.csv"), "--set", "matcher.sift.max_sise=3"])
    assert code == 2
    assert "no key 'max_sise' in matcher.sift" in caplog.text and "max_size" in caplog.text


def test_the_help_names_the_console_script_and_a_missing_opencv_is_one_line(monkeypatch, capsys, caplog) -> None:
    import importlib.util
    import subprocess
    import sys

    monkeypatch.setattr(sys, "argv", ["/usr/local/bin/topicfm-sfm", "--help"])
    assert main(["--help"]) == 0
    assert capsys.readouterr().out.startswith("usage: topicfm-sfm <command>")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "cv2" else real(name, *a))
    with caplog.at_level(logging.ERROR):
        assert main(["reconstruct", "--help"]) == 2
    assert "topicfm-sfm reconstruct: OpenCV is not installed" in caplog.text and "pip install" in caplog.text
    # the package itself imports without OpenCV (only the modules that use it need it)
    code = "import sys; sys.modules['cv2'] = None; import pipeline, pipeline.cli, pipeline.config; print('ok')"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.stdout.strip() == "ok", done.stderr
