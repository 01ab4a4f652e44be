"""The fault cases of a careful new user: odd file names, bad config values, unusable weights, images
changed under the same name, killed reruns, Ctrl-C, unwritable and full disks, duplicate sample rows,
tiny images, EXIF orientation. Every case ends with one clear line (no traceback) and loses no work."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import load_config
from pipeline.run.runner import run
from pipeline.synth import make_scene
from tests.cli_helpers import REPO, cli, copy_data, registered_rows, scene_images

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=2000", "matcher.sift.max_size=640", "mapping.num_threads=1"]


def fast_config(*more: str) -> dict:
    return load_config(None, FAST + list(more))


@pytest.fixture(scope="module")
def scene8(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An 8-image synthetic IMC2023 dataset at 320x240 (root folder)."""
    root = tmp_path_factory.mktemp("scene8")
    make_scene(root, n_images=8, seed=0, size=(320, 240))
    return root


@pytest.mark.slow
def test_any_file_name_works_in_every_stage(scene8: Path, tmp_path: Path) -> None:
    folder = tmp_path / "photos"
    folder.mkdir()
    odd = ["café 0005 ü ñ.png", "#1, first.png", "a%20b.png", "x y z.png", "中文 名.png", "semi;colon.png",
           "quote'd.png", "plain.png"]
    for src, name in zip(sorted(scene_images(scene8).glob("*.png")), odd):
        shutil.copy(src, folder / name)
    out = tmp_path / "sub.csv"
    summary = run(folder, out, fast_config(), tmp_path / "work")
    scene = summary.scenes[0]
    assert scene.error is None and not scene.problems
    assert scene.pairs == 28 and scene.registered >= 7, scene
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["image_path"] for r in rows) == sorted(odd)
    assert len(registered_rows(out)) == scene.registered


@pytest.mark.parametrize("override, named", [
    ("verification.threshold_px=abc", "verification.threshold_px='abc'"),
    ("verification=3", "verification"),
    ("verification.threshold_px=-1", "verification.threshold_px=-1.0"),
    ("matcher.sift.max_keypoints=-5", "matcher.sift.max_keypoints=-5"),
])
@pytest.mark.slow
def test_bad_config_values_stop_before_any_work(override: str, named: str, scene8: Path, tmp_path: Path) -> None:
    proc = cli("reconstruct", "--data", str(scene8), "--out", str(tmp_path / "s.csv"), "--work", str(tmp_path / "w"),
               "--set", override)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and named in proc.stderr
    assert not (tmp_path / "w").exists() and not (tmp_path / "s.csv").exists()  # nothing ran


def _weights_run(scene8: Path, tmp_path: Path, weights: Path, *more: str) -> subprocess.CompletedProcess:
    return cli("reconstruct", "--data", str(scene8), "--out", str(tmp_path / "s.csv"), "--work", str(tmp_path / "w"),
               "--matcher", "topicfm", "--set", f"matcher.topicfm.weights={weights}", *more)


@pytest.mark.slow
def test_unreadable_weights_are_an_error_naming_the_file(scene8: Path, tmp_path: Path) -> None:
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    truncated = tmp_path / "cut.safetensors"
    truncated.write_bytes(b"\x40\x00\x00\x00\x00\x00\x00\x00{\"a\": {\"dtype\": \"F32\"")
    for path in (junk, truncated):
        proc = _weights_run(scene8, tmp_path, path)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr and str(path) in proc.stderr and "matcher.topicfm.weights" in proc.stderr
        assert not (tmp_path / "w" / "synthetic").exists()  # before any scene


def test_pickled_checkpoints_need_the_opt_in(tmp_path: Path) -> None:
    import argparse

    import torch

    from pipeline.topicfm import load_topicfm
    from pipeline.topicfm.model import TopicFM, default_conf
    from pipeline.topicfm.weights import CheckpointMismatchError

    model = TopicFM(default_conf("fast"))
    path = tmp_path / "lightning.ckpt"
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in model.state_dict().items()},
                "hyper_parameters": argparse.Namespace(lr=1e-3)}, path)
    with pytest.raises(CheckpointMismatchError, match="allow_pickle"):
        load_topicfm(path, "fast")
    loaded = load_topicfm(path, "fast", allow_pickle=True)
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))


@pytest.mark.slow
def test_a_replaced_image_rematches_exactly_its_pairs(scene8: Path, tmp_path: Path) -> None:
    root = copy_data(scene8, tmp_path)
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    first = run(root, out, fast_config(), work).scenes[0]
    assert first.registered == 8
    images = sorted(scene_images(root).glob("*.png"))
    a, b = cv2.imread(str(images[2])), cv2.imread(str(images[5]))
    cv2.imwrite(str(images[2]), b)  # same name, same size, other content: the two views swap
    cv2.imwrite(str(images[5]), a)
    second = run(root, out, fast_config(), work).scenes[0]
    assert all(second.status[s] == "computed" for s in ("pairs", "matches", "keypoints", "verification", "mapping"))
    info = __import__("json").loads((work / "synthetic" / "box-scene" / (second.files["matches"] + ".done.json")).read_text())
    assert info["counts"]["matched"] == 7 + 6 and info["counts"]["resumed"] == 28 - 13  # only pairs with a changed image
    assert second.registered == 8


@pytest.mark.slow
def test_a_resized_image_recomputes_everything_after_it(scene8: Path, tmp_path: Path) -> None:
    root = copy_data(scene8, tmp_path)
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    run(root, out, fast_config(), work)
    path = sorted(scene_images(root).glob("*.png"))[3]
    image = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(image, (480, 360), interpolation=cv2.INTER_LINEAR))
    second = run(root, out, fast_config(), work).scenes[0]
    assert second.status["matches"] == "computed" and second.status["database"] == "computed"
    assert second.registered == 8
    fresh_out = tmp_path / "fresh.csv"
    run(root, fresh_out, fast_config(), tmp_path / "fresh-work")
    assert out.read_bytes() == fresh_out.read_bytes()  # the rerun is exactly a fresh run on the new images


def _wait_for(predicate, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise TimeoutError("condition not reached")
        time.sleep(0.05)


@pytest.mark.slow
def test_ctrl_c_in_a_rerun_keeps_every_earlier_row_and_says_how_to_resume(scene8: Path, tmp_path: Path) -> None:
    root = copy_data(scene8, tmp_path)
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    args = ["reconstruct", "--data", str(root), "--out", str(out), "--work", str(work)]
    for o in FAST:
        args += ["--set", o]
    assert cli(*args).returncode == 0
    before = registered_rows(out)
    assert len(before) == 8
    # A rerun with a changed setting, interrupted while it matches.
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *args, "--set", "matcher.sift.max_keypoints=1900"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    scene_work = work / "synthetic" / "box-scene"
    _wait_for(lambda: (scene_work / "matches.h5.partial").exists() or proc.poll() is not None)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "interrupted during matches of synthetic/box-scene; rerun the same command to resume" in stderr
    assert registered_rows(out) == before  # the killed rerun kept every registered row
    # Rerunning the same command resumes from the pairs already matched and finishes.
    again = cli(*args, "--set", "matcher.sift.max_keypoints=1900")
    assert again.returncode == 0 and len(registered_rows(out)) == 8


@pytest.mark.slow
def test_a_failing_scene_keeps_its_earlier_rows(scene8: Path, tmp_path: Path) -> None:
    root = copy_data(scene8, tmp_path)
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    run(root, out, fast_config(), work)
    before = registered_rows(out)
    for path in scene_images(root).glob("*.png"):  # every image now unreadable: the scene cannot finish
        path.write_bytes(b"not an image")
    summary = run(root, out, fast_config(), work)
    assert summary.scenes[0].kept_previous == 8
    assert registered_rows(out) == before
    fresh = run(root, out, fast_config(), work, fresh=True)  # stages recomputed, rows kept until the scene is redone
    assert fresh.scenes[0].kept_previous == 8 and registered_rows(out) == before


@pytest.mark.slow
def test_work_is_a_file_and_unwritable_out_are_one_line(scene8: Path, tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    proc = cli("reconstruct", "--data", str(scene8), "--out", str(tmp_path / "s.csv"), "--work", str(tmp_path / "afile"))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and "afile" in proc.stderr and "not a folder" in proc.stderr


def _mount_tmpfs(path: Path, size: str, readonly: bool = False) -> None:
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if readonly else "")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here to make a full or read-only disk: {proc.stderr.strip()}")


@pytest.fixture()
def mounts():
    made: list[Path] = []
    yield made
    for path in made:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.mark.slow
@pytest.mark.parametrize("where, size", [("work", "300k"), ("work", "1300k"), ("out", "1k")])
def test_a_full_disk_is_one_line_exit_1_no_segfault_and_no_lost_rows(where: str, size: str, scene8: Path, tmp_path: Path,
                                                                      mounts) -> None:
    disk = tmp_path / "disk"
    _mount_tmpfs(disk, size)
    mounts.append(disk)
    out = disk / "s.csv" if where == "out" else tmp_path / "s.csv"
    work = disk / "w" if where == "work" else tmp_path / "w"
    args = ["reconstruct", "--data", str(scene8), "--out", str(out), "--work", str(work)]
    for o in FAST:
        args += ["--set", o]
    proc = cli(*args)
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "No space left on device" in proc.stderr
    assert not [p for p in disk.rglob(".*") if p.is_file() and not p.name.endswith(".lock")]  # no temporaries left (locks stay)


@pytest.mark.slow
def test_read_only_out_folder_is_one_line(scene8: Path, tmp_path: Path, mounts) -> None:
    disk = tmp_path / "ro"
    _mount_tmpfs(disk, "1m", readonly=True)
    mounts.append(disk)
    proc = cli("reconstruct", "--data", str(scene8), "--out", str(disk / "s.csv"), "--work", str(tmp_path / "w"),
               "--matcher", "sift")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and "Read-only file system" in proc.stderr
    assert str(disk) in proc.stderr


@pytest.mark.slow
def test_duplicate_sample_rows_tiny_images_and_exif_orientation_are_reported(scene8: Path, tmp_path: Path,
                                                                            caplog: pytest.LogCaptureFixture) -> None:
    from PIL import Image

    root = copy_data(scene8, tmp_path)
    folder = scene_images(root)
    Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(folder / "tiny.png")
    first = sorted(folder.glob("0*.png"))[0]
    rotated = Image.open(first)
    exif = Image.Exif()
    exif[0x0112] = 6
    rotated.save(folder / "rotated.jpg", exif=exif)
    names = sorted(p.name for p in folder.iterdir())
    with open(root / "sample_submission.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        for n in names + names[:2]:  # two rows repeated
            w.writerow([f"synthetic/box-scene/images/{n}", "synthetic", "box-scene", "", ""])
    (root / "test").mkdir()
    shutil.move(str(root / "train" / "synthetic"), str(root / "test" / "synthetic"))
    with caplog.at_level("WARNING"):
        summary = run(root, tmp_path / "s.csv", fast_config(), tmp_path / "w")
    text = caplog.text
    assert "2 duplicate row(s)" in text
    assert "tiny.png: image is 1x1, below the minimum side of 16 px; skipped" in text
    assert "rotated.jpg: EXIF orientation 6 ignored" in text
    assert summary.scenes[0].images == len(names) and summary.scenes[0].valid_images == len(names) - 1
    with open(tmp_path / "s.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == len(names) + 2  # every sample row written, as given


@pytest.mark.slow
def test_two_runs_of_the_readme_main_command_are_byte_identical(tmp_path: Path) -> None:
    outs = []
    for k in range(2):
        out = tmp_path / f"sub{k}.csv"
        proc = cli("reconstruct", "--out", str(out), "--work", str(tmp_path / f"work{k}"))
        assert proc.returncode == 0, proc.stderr[-2000:]
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]


def test_main_exit_code_for_an_unknown_command() -> None:
    assert main(["nope"]) == 2


@pytest.mark.slow
def test_a_rerun_of_some_scenes_keeps_the_other_scenes_rows(tmp_path: Path) -> None:
    root = tmp_path / "data"
    for k, name in enumerate(("first", "second")):
        make_scene(root, n_images=6, seed=k, size=(320, 240), scene=name)
    out = tmp_path / "sub.csv"
    run(root, out, fast_config(), tmp_path / "work")
    before = registered_rows(out)
    assert len(before) == 12
    run(root, out, fast_config("verification.threshold_px=1.5"), tmp_path / "work", scenes=["synthetic/first"])
    after = registered_rows(out)
    second = {k: v for k, v in before.items() if "/second/" in k}
    assert {k: v for k, v in after.items() if "/second/" in k} == second and len(after) == 12


@pytest.mark.slow
def test_pairs_that_failed_to_match_are_retried_by_the_next_run(scene8: Path, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.io.images import ImageError, read_image
    from pipeline.matchers import pair_matching

    root = copy_data(scene8, tmp_path)
    broken = sorted(scene_images(root).glob("*.png"))[3].name

    def flaky(path, grayscale=False):
        if Path(path).name == broken:
            raise ImageError(f"{path}: cannot decode image (simulated)")
        return read_image(path, grayscale)

    monkeypatch.setattr(pair_matching, "read_image", flaky)
    first = run(root, tmp_path / "s.csv", fast_config(), tmp_path / "work").scenes[0]
    assert first.status["matches"] == "incomplete" and first.pairs_matched == 28 - 7
    monkeypatch.undo()
    second = run(root, tmp_path / "s.csv", fast_config(), tmp_path / "work").scenes[0]
    assert second.status["matches"] == "computed" and second.pairs_matched == 28 and second.registered == 8
