"""A hostile or careless user: CSV rows that point outside the folders, two runs at once, absurd EXIF,
--out over the labels, crashes and hangs in COLMAP, corrupt caches, giant images, killed --fresh
reruns, huge integers, config loops, odd names, a full Ray temp folder, a BOM, SIGTERM, and the exit
codes. Every case: no file outside --data / --work / --out touched, no traceback, no row lost."""

from __future__ import annotations

import csv
import errno
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from pipeline.config import ConfigError, load_config
from pipeline.infra import isolation, locks
from pipeline.infra.failures import fatal_io_error
from pipeline.infra.paths import UnsafePathError, check_name, inside, remove_tree
from pipeline.io.atomic import write_csv_atomic
from pipeline.io.images import MAX_IMAGE_PIXELS, ImageError, read_exif, read_image
from pipeline.run.runner import run
from pipeline.sfm.cameras import camera_priors
from pipeline.stages.images import survey_images
from pipeline.synth import make_scene
from tests.cli_helpers import REPO, cli, copy_data, registered_rows, scene_images

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=1500", "matcher.sift.max_size=640", "mapping.num_threads=1"]


def fast_args(data: Path, out: Path, work: Path, *more: str) -> list[str]:
    args = ["reconstruct", "--data", str(data), "--out", str(out), "--work", str(work)]
    for o in FAST:
        args += ["--set", o]
    return args + list(more)


@pytest.fixture(scope="module")
def scene6(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-image synthetic IMC2023 dataset at 320x240 (its root folder)."""
    root = tmp_path_factory.mktemp("scene6")
    make_scene(root, n_images=6, seed=0, size=(320, 240))
    return root


def victim(tmp_path: Path) -> Path:
    """A folder outside every root of the run, with a file in it that must survive."""
    folder = tmp_path / "victim"
    folder.mkdir()
    (folder / "precious.txt").write_text("keep me")
    return folder


# --- 1. containment -----------------------------------------------------------------------------------------

def test_path_helpers_refuse_what_would_leave_the_root(tmp_path: Path) -> None:
    for bad in ("..", ".", "", "a/b", "a\\b", "/etc", "x\0y", "n" * 256):
        with pytest.raises(UnsafePathError):
            check_name(bad, "test")
    assert check_name("café 1.png", "test") == "café 1.png"
    root = tmp_path / "root"
    (root / "inner").mkdir(parents=True)
    (root / "link").symlink_to(tmp_path)  # a link inside the root that points out of it
    with pytest.raises(UnsafePathError, match="resolves outside"):
        inside(root, "link", "x")
    keep = victim(tmp_path)
    with pytest.raises(UnsafePathError):
        remove_tree(keep, root)
    with pytest.raises(UnsafePathError):
        remove_tree(root, root)  # the root itself is never deleted
    with pytest.raises(UnsafePathError, match="overlaps the input folder"):
        remove_tree(root / "inner", root, protect=[root / "inner" / "data"])
    remove_tree(root / "link", root)  # a link is unlinked, its target left alone
    assert not (root / "link").exists() and (keep / "precious.txt").exists()


@pytest.mark.slow
@pytest.mark.parametrize("dataset", ["../victim", "/abs/victim", "..", "a/../../victim"])
@pytest.mark.parametrize("extra", [["--fresh"], ["--fresh", "--stop-after", "images"], []])
def test_sample_rows_that_escape_are_refused_before_any_work(scene6: Path, tmp_path: Path, dataset: str,
                                                             extra: list[str]) -> None:
    root = copy_data(scene6, tmp_path)
    keep = victim(tmp_path)
    work = tmp_path / "work"
    (work / "victim").mkdir(parents=True)  # what WORK/../victim-style joins would reach
    (work / "victim" / "keep.txt").write_text("x")
    if dataset.startswith("/abs"):
        dataset = str(keep)
    with open(root / "sample_submission.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        w.writerow(["synthetic/box-scene/images/0000.png", "synthetic", "box-scene", "", ""])
        w.writerow([f"{dataset}/x/images/0000.png", dataset, "box-scene", "", ""])
    (root / "train").rename(root / "test")
    proc = cli(*fast_args(root, tmp_path / "s.csv", work, *extra))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "sample_submission.csv: line 3: dataset" in proc.stderr and "Traceback" not in proc.stderr
    assert (keep / "precious.txt").read_text() == "keep me" and (work / "victim" / "keep.txt").exists()
    assert not (work / "synthetic").exists()  # refused before any work
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.parametrize("column, value", [("image", "../../victim/precious.txt"), ("image", ".."),
                                           ("dataset", "../victim")])
@pytest.mark.slow
def test_imc2025_rows_that_escape_are_refused(tmp_path: Path, column: str, value: str) -> None:
    from pipeline.synth.imc2025 import make_imc2025

    root = tmp_path / "data"
    make_imc2025(root, n_scenes=1, n_distractors=0, images_per_scene=3, size=(160, 120), sample_submission=True)
    victim(tmp_path)
    sample = root / "sample_submission.csv"
    rows = list(csv.DictReader(open(sample, newline="")))
    rows[1][column] = value
    with open(sample, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    proc = cli("reconstruct", "--data", str(root), "--out", str(tmp_path / "s.csv"), "--work", str(tmp_path / "w"),
               "--fresh", "--matcher", "sift")
    assert (tmp_path / "victim" / "precious.txt").read_text() == "keep me"
    if "/" in value and column == "image":  # only the file name counts: it names a (missing) image of the dataset
        assert proc.returncode in (0, 3) and "precious.txt" in proc.stderr and "not there" in proc.stderr
        return
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"sample_submission.csv: line 3: {column}" in proc.stderr and "Traceback" not in proc.stderr


def test_a_symlink_in_the_work_folder_is_not_followed_out(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    keep = victim(tmp_path)
    work = tmp_path / "work"
    (work / "synthetic").mkdir(parents=True)
    (work / "synthetic" / "box-scene").symlink_to(keep)  # WORK/<dataset>/<scene> planted as a link outside
    proc = cli(*fast_args(root, tmp_path / "s.csv", work, "--fresh"))
    assert proc.returncode == 2 and "resolves outside" in proc.stderr, proc.stderr[-2000:]
    assert (keep / "precious.txt").exists() and sorted(p.name for p in keep.iterdir()) == ["precious.txt"]


# --- 2. one run at a time ---------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_second_run_on_the_same_work_or_out_stops_at_once_naming_the_holder(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    with locks.run_lock(work):
        t = time.perf_counter()
        proc = cli(*fast_args(root, out, work))
        assert time.perf_counter() - t < 60
    assert proc.returncode == 75, proc.stderr[-2000:]
    assert f"work folder {work} is in use by another run (pid {os.getpid()}" in proc.stderr
    assert not out.exists()
    with locks.run_lock(tmp_path / "other-work", out):  # another work folder, the same submission
        proc = cli(*fast_args(root, out, work))
    assert proc.returncode == 75 and f"submission {out} is in use by another run" in proc.stderr
    with locks.run_lock(work, out), locks.run_lock(work, out):  # reentrant in one process
        pass


@pytest.mark.slow
def test_two_concurrent_runs_never_lose_rows(tmp_path: Path) -> None:
    root = tmp_path / "data"
    for k, name in enumerate(("first", "second")):
        make_scene(root, n_images=6, seed=k, size=(320, 240), scene=name)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    procs = [subprocess.Popen([sys.executable, "-m", "pipeline", *fast_args(root, out, work, "--scenes", scene)],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
             for scene in ("synthetic/first", "synthetic/second")]
    codes = [p.wait(timeout=600) for p in procs]
    assert sorted(codes) == [0, 75], [p.stderr.read()[-1500:] for p in procs]
    done = {0: "first", 1: "second"}[codes.index(0)]
    rows = registered_rows(out)
    assert len(rows) == 6 and all(f"/{done}/" in k for k in rows)  # the finished run's rows, nobody's overwritten


# --- 3, 4. EXIF focal lengths -------------------------------------------------------------------------------------

def _jpeg_with_focal(path: Path, rgb: np.ndarray, **tags: object) -> None:
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "TestMake", "TestModel"
    sub = exif.get_ifd(0x8769)
    for tag, value in tags.items():
        if isinstance(value, tuple):  # a rational as a file stores it (0/0 included)
            value = IFDRational(*value)
        sub[{"focal_mm": 0x920A, "res_x": 0xA20E, "unit": 0xA210, "f35": 0xA405}[tag]] = value
    Image.fromarray(rgb).save(path, quality=95, exif=exif)


@pytest.mark.parametrize("tags", [
    {"focal_mm": 5.0, "res_x": (0, 0), "unit": 2},          # FocalPlaneXResolution 0/0: nan
    {"focal_mm": -5.0, "res_x": 4000.0, "unit": 2},         # a negative focal length
    {"focal_mm": 5.0, "res_x": 2e10, "unit": 2},            # 3.9e9 px
    {"f35": 100000},                                        # 2.8 million mm equivalent
])
def test_implausible_exif_focal_lengths_are_ignored_with_a_warning(tmp_path: Path, tags: dict, caplog) -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    path = tmp_path / "bad.jpg"
    _jpeg_with_focal(path, rgb, **tags)
    assert read_exif(path, 320, 240).focal_px is None
    assert "bad.jpg: EXIF focal length of" in caplog.text and "not plausible" in caplog.text
    infos, problems = survey_images(tmp_path, ["bad.jpg"], {})
    prior = camera_priors(infos, 1.2)["bad.jpg"]
    assert not problems and np.isfinite(prior.focal) and prior.focal == pytest.approx(1.2 * 320) and not prior.from_exif
    good = tmp_path / "good.jpg"
    _jpeg_with_focal(good, rgb, f35=28)
    assert read_exif(good, 320, 240).focal_px == pytest.approx(28 / 36 * 320)


def test_a_cached_survey_with_a_nan_focal_is_sanitised(tmp_path: Path) -> None:
    from pipeline.io.survey import ImageInfo

    rgb = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), rgb)
    infos, _ = survey_images(tmp_path, ["a.png"], {})
    stale = {"a.png": ImageInfo(infos["a.png"].sha1, 320, 240, float("nan"), "M", "N")}  # an older images.json
    again, _ = survey_images(tmp_path, ["a.png"], stale)
    assert again["a.png"].exif_focal is None


@pytest.mark.slow
def test_a_scene_with_absurd_exif_still_maps_quickly_and_well(tmp_path: Path) -> None:
    from pipeline.metrics.evaluate import evaluate

    scene = make_scene(tmp_path / "data", n_images=8, seed=0, size=(320, 240))
    absurd = [{"focal_mm": 5.0, "res_x": (0, 0), "unit": 2}, {"focal_mm": -5.0, "res_x": 4000.0, "unit": 2},
              {"focal_mm": 5.0, "res_x": 2e10, "unit": 2}]
    for k, name in enumerate(sorted(scene.names)):  # every image a JPEG, three of them with absurd EXIF
        rgb = cv2.cvtColor(cv2.imread(str(scene.image_dir / name)), cv2.COLOR_BGR2RGB)
        (scene.image_dir / name).unlink()
        _jpeg_with_focal(scene.image_dir / name.replace(".png", ".jpg"), rgb, **(absurd[k] if k < 3 else {}))
    scene.labels_csv.write_text(scene.labels_csv.read_text().replace(".png", ".jpg"))
    out = tmp_path / "s.csv"
    t = time.perf_counter()
    proc = cli(*fast_args(tmp_path / "data", out, tmp_path / "work"), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert time.perf_counter() - t < 300
    assert proc.stderr.count("not plausible") >= 3
    assert evaluate(scene.labels_csv, scene.thresholds_csv, out, metric="imc2023")["mean"] >= 0.9


# --- 5. --out is not an input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("target", ["train/train_labels.csv", "train/train_thresholds.csv", "sample_submission.csv",
                                    "train/synthetic/box-scene/images/0000.png", "train/synthetic/new.jpg"])
@pytest.mark.slow
def test_out_that_would_replace_an_input_is_refused(scene6: Path, tmp_path: Path, target: str) -> None:
    root = copy_data(scene6, tmp_path)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    proc = cli(*fast_args(root, root / target, tmp_path / "work"))
    assert proc.returncode == 2 and "would replace an input of the run" in proc.stderr, proc.stderr[-2000:]
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
    assert not (tmp_path / "work" / "synthetic").exists()


@pytest.mark.slow
def test_work_inside_a_split_folder_is_refused(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    proc = cli(*fast_args(root, tmp_path / "s.csv", root / "train" / "work"))
    assert proc.returncode == 2 and "--work" in proc.stderr and "would be read as scenes" in proc.stderr


@pytest.mark.slow
def test_fresh_never_deletes_an_input_folder_even_from_inside_the_work_folder(tmp_path: Path) -> None:
    work = tmp_path / "work"
    data = work / "synthetic-data"  # the data inside the work folder, as with the embedded default
    make_scene(data, n_images=3, seed=0, size=(160, 120), dataset="synthetic-data", scene="images")
    with pytest.raises(UnsafePathError, match="overlaps the input folder"):
        # the dataset's work folder WORK/synthetic-data/<scene> lies inside the data: never deleted
        run(data, tmp_path / "s.csv", load_config(None, FAST), work, fresh=True)
    assert len(list((data / "train" / "synthetic-data" / "images" / "images").glob("*.png"))) == 3
    assert not (tmp_path / "s.csv").exists()  # refused before any work


# --- 6. crashes, hangs and a full disk in COLMAP's process ------------------------------------------------------

def _abort() -> None:
    os.abort()


def _sleep(seconds: float) -> str:
    time.sleep(seconds)
    return "woke"


def _fail() -> None:
    raise OSError(errno.EACCES, "permission denied (simulated)", "/some/file")


@pytest.mark.slow
def test_isolated_calls_report_crashes_hangs_and_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert isolation.run_isolated(_sleep, (0.0,), "a nap") == "woke"
    with pytest.raises(isolation.IsolatedCrash, match=r"a crash crashed in COLMAP \(signal SIGABRT\)"):
        isolation.run_isolated(_abort, (), "a crash", disk=tmp_path)
    t = time.perf_counter()
    with pytest.raises(isolation.IsolatedTimeout, match="a hang ran past its time limit of 1 s"):
        isolation.run_isolated(_sleep, (60.0,), "a hang", timeout=1.0)
    assert time.perf_counter() - t < 30
    with pytest.raises(OSError) as err:  # the child's exception, rebuilt here with its errno
        isolation.run_isolated(_fail, (), "an error")
    assert err.value.errno == errno.EACCES and fatal_io_error(err.value).startswith("/some/file")
    monkeypatch.setattr(isolation, "LOW_DISK_BYTES", 1 << 62)  # every disk is "full": a crash means ENOSPC
    with pytest.raises(OSError) as err:
        isolation.run_isolated(_abort, (), "writing x.db", disk=tmp_path)
    assert err.value.errno == errno.ENOSPC and "writing x.db crashed" in str(err.value)


def _steps(n: int) -> int:
    for k in range(1, n + 1):
        isolation.report_progress("mapping", k, n)
    return n


def test_a_childs_progress_moves_the_parents_bar_and_prints_nothing_else(capfd, monkeypatch) -> None:
    """Mapping's progress (pycolmap's next-image callback in the child) reaches the parent as steps of one bar,
    drawn on a terminal only; the step lines themselves never reach the output."""
    stderr = isolation._ChildStderr(2)
    stderr.feed(b"PIPELINE_PROGRESS mapping 3 10\nI20261220 02:09:57.570 1 f.cc:9] info\nPIPELINE_PROGRESS mapping 4 10\n")
    assert stderr.bar is not None and (stderr.bar.n, stderr.bar.total) == (4, 10)
    assert stderr.kept == ["I20261220 02:09:57.570 1 f.cc:9] info"]  # only the (hidden) COLMAP line is kept
    stderr.close()
    assert stderr.bar is None
    assert isolation.run_isolated(_steps, (5,), "five steps") == 5
    assert "PIPELINE_PROGRESS" not in capfd.readouterr().err
    monkeypatch.delenv(isolation.CHILD_FLAG, raising=False)
    isolation.report_progress("mapping", 1, 2)  # not in a child: nothing
    assert capfd.readouterr().err == ""


@pytest.mark.slow
def test_leftovers_of_a_crashed_database_write_are_removed(scene6: Path, tmp_path: Path) -> None:
    out, work = tmp_path / "s.csv", tmp_path / "work"
    run(scene6, out, load_config(None, FAST), work, stop_after="verification")
    scene_work = work / "synthetic" / "box-scene"
    for stale in (".database.db.abc123.db", ".database.db.abc123.db-wal", ".database.db.abc123.db-shm"):
        (scene_work / stale).write_bytes(b"x" * 1000)  # what a crashed SQLite write leaves
    run(scene6, out, load_config(None, FAST), work, stop_after="database")
    assert not list(scene_work.glob(".database.db.*")) and (scene_work / "database.db").is_file()


@pytest.mark.slow
def test_a_full_disk_in_the_camera_fallback_keeps_the_grouped_model_and_leaves_nothing(scene6: Path, tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1600k", "tmpfs", str(disk)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {proc.stderr.strip()}")
    try:
        root = tmp_path / "data"
        make_scene(root, n_images=8, seed=0, size=(320, 240))
        proc = cli(*fast_args(root, tmp_path / "s.csv", disk / "w", "--set", "cameras.fallback_when=always"), timeout=600)
        # The grouped model was built before the disk filled up: it stands, named ENOSPC in one line (a write after
        # it that finds the disk full still stops the run with exit 1, its rows already written).
        assert proc.returncode in (0, 1), proc.stderr[-3000:]
        assert "No space left on device" in proc.stderr and "Traceback" not in proc.stderr
        assert "Aborted" not in proc.stderr and "*** Check failure" not in proc.stderr
        assert len(registered_rows(tmp_path / "s.csv")) == 8
        assert not [p for p in disk.rglob(".*") if p.is_file() and not p.name.endswith(".lock")]
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


# --- 7. corrupt cached files --------------------------------------------------------------------------------------

@pytest.mark.slow
def test_corrupt_cached_files_are_recomputed_with_a_warning_naming_them(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    scene_work = work / "synthetic" / "box-scene"
    assert cli(*fast_args(root, out, work)).returncode == 0
    first = registered_rows(out)
    assert len(first) == 6
    cases = [
        (lambda: (scene_work / "sparse" / "0" / "points3D.bin").unlink(), [], "sparse"),
        (lambda: (scene_work / "keypoints.h5").write_bytes(b"garbage" * 100), ["verification.max_iters=9000"],
         "keypoints.h5"),
        (lambda: (scene_work / "verified.h5").write_bytes(b"garbage"), ["mapping.init_min_num_inliers=40"], "verified.h5"),
        (lambda: (scene_work / "database.db").write_bytes(b"garbage" * 10), ["mapping.abs_pose_min_num_inliers=18"],
         "database.db"),
    ]
    settings: list[str] = []
    for damage, overrides, name in cases:
        damage()
        settings += overrides  # each rerun changes one more setting after the damaged stage
        args = fast_args(root, out, work)
        for o in settings:
            args += ["--set", o]
        proc = cli(*args)
        assert proc.returncode == 0, (name, proc.stderr[-2000:])
        assert "changed since its stage wrote it" in proc.stderr and name in proc.stderr, (name, proc.stderr[-2000:])
        assert len(registered_rows(out)) == 6


def test_an_unreadable_stage_input_is_named(tmp_path: Path) -> None:
    from pipeline.io.h5 import UnreadableFileError
    from pipeline.io.keypoints_h5 import read_keypoints

    path = tmp_path / "keypoints.h5"
    path.write_bytes(b"not hdf5")
    with pytest.raises(UnreadableFileError, match=f"{path}: cannot be read as HDF5"):
        read_keypoints(path)


# --- 8. one oversized image --------------------------------------------------------------------------------------

def _png_claiming(path: Path, width: int, height: int) -> None:
    """A small PNG whose header claims ``width`` x ``height`` (decoders refuse it before allocating)."""
    ok, data = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    raw = bytearray(data.tobytes())
    ihdr = 8  # after the signature: length (4), "IHDR" (4), data (13), crc (4)
    raw[ihdr + 8: ihdr + 16] = struct.pack(">II", width, height)
    raw[ihdr + 21: ihdr + 25] = struct.pack(">I", zlib.crc32(bytes(raw[ihdr + 4: ihdr + 21])) & 0xFFFFFFFF)
    path.write_bytes(bytes(raw))


@pytest.mark.slow
def test_an_oversized_image_costs_only_its_own_row(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    giant = scene_images(root) / "giant.png"
    _png_claiming(giant, 40000, 40000)
    with pytest.raises(ImageError, match=r"giant.png: image is 40000x40000 \(1600 MP\), above the limit"):
        read_image(giant)
    assert 40000 * 40000 > MAX_IMAGE_PIXELS
    out = tmp_path / "s.csv"
    summary = run(root, out, load_config(None, FAST), tmp_path / "work")
    scene = summary.scenes[0]
    assert scene.error is None and scene.registered == 6 and scene.images == 7
    assert any("giant.png" in p and "above the limit" in p for p in scene.problems)
    rows = list(csv.DictReader(open(out, newline="")))
    assert len(rows) == 7 and len(registered_rows(out)) == 6


# --- 9. a killed --fresh rerun ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_a_killed_fresh_rerun_keeps_the_previous_submission(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    assert cli(*fast_args(root, out, work)).returncode == 0
    before = registered_rows(out)
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *fast_args(root, out, work, "--fresh")], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)})
    scene_work = work / "synthetic" / "box-scene"
    t = time.time()
    while not (scene_work / "matches.h5.partial").exists() and proc.poll() is None and time.time() - t < 120:
        time.sleep(0.02)
    proc.kill()  # SIGKILL: no handler runs
    proc.wait(30)
    assert registered_rows(out) == before
    assert cli(*fast_args(root, out, work)).returncode == 0 and len(registered_rows(out)) == 6


@pytest.mark.slow
def test_fresh_keeps_rows_until_the_scene_is_redone(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    run(root, out, load_config(None, FAST), work)
    before = registered_rows(out)
    summary = run(root, out, load_config(None, FAST), work, stop_after="pairs", fresh=True)
    assert summary.scenes[0].kept_previous == 6 and registered_rows(out) == before
    assert not (work / "synthetic" / "box-scene" / "database.db").exists()  # the stages were cleared


# --- 10-13. config values, names -------------------------------------------------------------------------------

def test_every_integer_key_has_a_range() -> None:
    from pipeline.config import SCHEMA

    unbounded = [k for k, spec in SCHEMA.items() if spec.kind is int and (spec.low is None or spec.high is None)]
    assert not unbounded


@pytest.mark.slow
@pytest.mark.parametrize("loop", [{"a.yaml": "a.yaml"}, {"a.yaml": "b.yaml", "b.yaml": "a.yaml"}])
def test_a_base_loop_is_one_clear_error(tmp_path: Path, loop: dict) -> None:
    for name, base in loop.items():
        (tmp_path / name).write_text(f"base: {base}\n")
    with pytest.raises(ConfigError, match="its base: chain comes back to itself"):
        load_config(tmp_path / "a.yaml")
    proc = cli("reconstruct", "--config", str(tmp_path / "a.yaml"), "--out", str(tmp_path / "s.csv"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_a_scene_name_over_255_bytes_is_refused_naming_the_line(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    long_name = "é" * 130  # 260 bytes in UTF-8
    with open(root / "sample_submission.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        w.writerow([f"synthetic/{long_name}/images/0000.png", "synthetic", long_name, "", ""])
    (root / "train").rename(root / "test")
    proc = cli(*fast_args(root, tmp_path / "s.csv", tmp_path / "w"))
    assert proc.returncode == 2 and "line 2: scene: a name of 260 bytes" in proc.stderr, proc.stderr[-1500:]


def test_a_carriage_return_in_a_name_is_quoted(tmp_path: Path) -> None:
    out = tmp_path / "s.csv"
    write_csv_atomic(out, ["image_path", "dataset", "scene"], [["a\rb.png", "d", "s"], ["plain.png", "d", "s"]])
    table = pd.read_csv(out)
    assert list(table["image_path"]) == ["a\rb.png", "plain.png"] and table.shape == (2, 3)
    assert out.read_bytes().splitlines()[-1] == b"plain.png,d,s"  # other rows unchanged


@pytest.mark.slow
def test_a_file_name_with_a_carriage_return_runs_end_to_end(scene6: Path, tmp_path: Path) -> None:
    folder = tmp_path / "photos"
    folder.mkdir()
    for k, src in enumerate(sorted(scene_images(scene6).glob("*.png"))):
        shutil.copy(src, folder / (f"odd\r{k}.png" if k == 2 else src.name))
    out = tmp_path / "s.csv"
    summary = run(folder, out, load_config(None, FAST), tmp_path / "work")
    assert summary.scenes[0].registered == 6
    table = pd.read_csv(out)
    assert table.shape == (6, 5) and "odd\r2.png" in set(table["image_path"])


# --- 14-16. Ray's temp folder, a BOM, SIGTERM --------------------------------------------------------------------

def test_a_full_ray_temp_folder_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cluster = pytest.importorskip("pipeline.ray.cluster")
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    monkeypatch.setattr(cluster, "RAY_MIN_FREE_BYTES", 1 << 62)
    with pytest.raises(OSError) as err:
        cluster.connect({**load_config(None, [])["run"]["ray"], "address": None})
    message = fatal_io_error(err.value)
    assert message and str(tmp_path) in message and "Ray's temp folder has" in message


def test_a_sample_submission_with_a_byte_order_mark_is_read(scene6: Path, tmp_path: Path) -> None:
    from pipeline.layout import detect_layout

    root = copy_data(scene6, tmp_path)
    names = sorted(p.name for p in scene_images(root).iterdir())
    text = "image_path,dataset,scene,rotation_matrix,translation_vector\n" + "".join(
        f"synthetic/box-scene/images/{n},synthetic,box-scene,,\n" for n in names)
    (root / "sample_submission.csv").write_bytes("\ufeff".encode() + text.encode())
    (root / "train").rename(root / "test")
    layout = detect_layout(root)
    assert len(layout.rows) == 6 and layout.rows[0].dataset == "synthetic"


@pytest.mark.slow
@pytest.mark.parametrize("stage, marker", [("mapping", "mapped.partial"), ("matching", "matches.h5.partial")])
def test_sigterm_is_one_line_and_exit_143(scene6: Path, tmp_path: Path, stage: str, marker: str) -> None:
    root = copy_data(scene6, tmp_path)
    out, work = tmp_path / "s.csv", tmp_path / "work"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *fast_args(root, out, work)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    scene_work = work / "synthetic" / "box-scene"
    t = time.time()
    while not any(scene_work.glob(marker)) and proc.poll() is None and time.time() - t < 300:
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before the signal"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr[-2000:]
    assert "terminated (SIGTERM) during" in stderr and "rerun the same command to resume" in stderr
    assert "Traceback" not in stderr and "*** SIGTERM" not in stderr and "@ 0x" not in stderr
    assert cli(*fast_args(root, out, work)).returncode == 0 and len(registered_rows(out)) == 6


# --- minor cases and the exit codes ------------------------------------------------------------------------------

@pytest.mark.slow
def test_weights_that_are_a_folder_or_random_bytes_are_named(scene6: Path, tmp_path: Path) -> None:
    folder = tmp_path / "weights"
    folder.mkdir()
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    for weights, said in ((folder, "is a folder, not a checkpoint file"), (junk, "not a checkpoint")):
        proc = cli("reconstruct", "--data", str(scene6), "--out", str(tmp_path / "s.csv"), "--work",
                   str(tmp_path / "w"), "--set", f"matcher.topicfm.weights={weights}")
        assert proc.returncode == 2 and said in proc.stderr and "allow_pickle" not in proc.stderr, proc.stderr[-1500:]


def test_evaluate_ignores_unlabelled_rows_alike_for_every_metric(tmp_path: Path, caplog) -> None:
    from pipeline.metrics.evaluate import evaluate
    from pipeline.synth.imc2025 import make_imc2025

    root = tmp_path / "d"
    make_imc2025(root, n_scenes=1, n_distractors=1, images_per_scene=5, size=(160, 120))  # mAA counts past 3 cameras
    labels, thresholds = root / "train" / "train_labels.csv", root / "train" / "train_thresholds.csv"
    table = pd.read_csv(labels, dtype=str, keep_default_na=False)
    extra = table.iloc[1:3].copy()
    extra.loc[:, "dataset"] = ["unlabelled", "synthetic"]
    extra.loc[:, "image"] = ["x.png", "not-in-the-labels.png"]  # another dataset, and an unknown image of one
    sub = pd.concat([table, extra])
    sub.insert(0, "image_id", [f"{d}_{i}" for d, i in zip(sub["dataset"], sub["image"])])
    sub.to_csv(tmp_path / "sub.csv", index=False)
    result = evaluate(labels, thresholds, tmp_path / "sub.csv", metric="imc2025")
    assert set(result["datasets"]) == {"synthetic"} and result["mean"] > 0.99
    assert "1 dataset(s) not in the labels" in caplog.text and "not in the labels and are ignored" in caplog.text


@pytest.mark.slow
def test_exit_3_names_the_scenes_that_are_not_reconstructed(tmp_path: Path) -> None:
    root = tmp_path / "data"
    make_scene(root, n_images=6, seed=0, size=(320, 240), scene="good")
    make_scene(root, n_images=2, seed=1, size=(320, 240), scene="broken")
    for path in (root / "train" / "synthetic" / "broken" / "images").iterdir():
        path.write_bytes(b"not an image")
    proc = cli(*fast_args(root, tmp_path / "s.csv", tmp_path / "w"))
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "degraded: synthetic/broken: not reconstructed" in proc.stderr
    assert "synthetic/good" not in "".join(ln for ln in proc.stderr.splitlines() if "degraded:" in ln)
    summary = json.loads((tmp_path / "w" / "summary.json").read_text())
    assert [s["registered"] for s in summary["scenes"]] == [0, 6]
