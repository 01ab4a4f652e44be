"""Hostile and faulty files, round 3: links planted for writing, outputs over inputs, devices and
oversized text, model folders that are the user's, a full disk in the camera check, very long names,
a parent killed under its COLMAP child, broken hloc files, Unicode normal forms, and the one-line errors
of every command. Each case: one line, the documented exit code, nothing outside the run's folders
changed."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
import time
import unicodedata
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from pipeline.config import ConfigError, load_config
from pipeline.infra.paths import MARKER, work_name
from pipeline.io.pairs_file import read_pairs
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.synth import make_scene
from tests.cli_helpers import IDENTITY, REPO, cli, copy_data, registered_rows, scene_images

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=1500", "matcher.sift.max_size=640", "mapping.num_threads=1"]


def fast(*args: str) -> list[str]:
    out = list(args)
    for o in FAST:
        out += ["--set", o]
    return out


@pytest.fixture(scope="module")
def scene6(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 6-image synthetic IMC2023 dataset at 320x240 (its root folder)."""
    root = tmp_path_factory.mktemp("hostile")
    make_scene(root, n_images=6, seed=0, size=(320, 240))
    return root


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (links as their target text), to compare before and after."""
    return {str(p.relative_to(folder)): (os.readlink(p).encode() if p.is_symlink() else p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file() or p.is_symlink()}


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    """The ERROR lines of a run's stderr; fails on a traceback."""
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return "\n".join(line for line in proc.stderr.splitlines() if " ERROR " in line or line.startswith("error:"))


# --- 1. a lock planted as a link --------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("which", ["work", "out"])
def test_a_lock_planted_as_a_symlink_is_never_written_through(scene6: Path, tmp_path: Path, which: str) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "notes.txt").write_text("mine")
    work, out = tmp_path / "work", tmp_path / "sub" / "s.csv"
    lock = work / ".lock" if which == "work" else out.parent / f".{out.name}.lock"
    lock.parent.mkdir(parents=True)
    lock.symlink_to(outside / "notes.txt")
    proc = cli(*fast("reconstruct", "--data", str(scene6), "--work", str(work), "--out", str(out)))
    assert proc.returncode == 2 and "symbolic link" in one_line_error(proc)
    assert (outside / "notes.txt").read_text() == "mine" and not out.exists()


# --- 2. every command keeps its outputs off its inputs ------------------------------------------------------------

def test_pairs_never_replaces_an_input_image(scene6: Path, tmp_path: Path) -> None:
    images = copy_data(scene6, tmp_path) / "train" / "synthetic" / "box-scene" / "images"
    before = snapshot(images)
    proc = cli("pairs", "--images", str(images), "--out", str(images / "0000.png"))
    assert proc.returncode == 2 and "only reads" in one_line_error(proc)
    folder_out = cli("pairs", "--images", str(images), "--out", str(tmp_path))
    assert folder_out.returncode == 2 and "is a folder" in one_line_error(folder_out)
    assert snapshot(images) == before


@pytest.mark.slow
def test_synth_never_writes_over_a_folder_it_did_not_write(tmp_path: Path) -> None:
    mine = tmp_path / "mine"
    (mine / "train").mkdir(parents=True)
    (mine / "train" / "train_labels.csv").write_text("my labels")
    proc = cli("synth", "--out", str(mine), "--images", "3", "--size", "64x48")
    assert proc.returncode == 2 and "did not write" in one_line_error(proc)
    assert (mine / "train" / "train_labels.csv").read_text() == "my labels"
    fresh = tmp_path / "fresh"
    assert cli("synth", "--out", str(fresh), "--images", "3", "--size", "64x48").returncode == 0
    assert (fresh / MARKER).is_file()
    again = cli("synth", "--out", str(fresh), "--images", "3", "--size", "64x48")  # its own folder: rewritten
    assert again.returncode == 0


def test_evaluate_json_never_replaces_its_inputs(scene6: Path, tmp_path: Path) -> None:
    train = copy_data(scene6, tmp_path) / "train"
    before = snapshot(train)
    proc = cli("evaluate", "--labels", str(train / "train_labels.csv"), "--thresholds", str(train / "train_thresholds.csv"),
               "--submission", str(train / "train_labels.csv"), "--json", str(train / "train_thresholds.csv"))
    assert proc.returncode == 2 and "would replace the input" in proc.stderr
    assert snapshot(train) == before


def test_fmatrix_never_replaces_test_csv(tmp_path: Path) -> None:
    data = tmp_path / "imc2022"
    (data / "test_images" / "b").mkdir(parents=True)
    (data / "test.csv").write_text("sample_id,batch_id,image_1_id,image_2_id\ns1,b,x,y\n")
    proc = cli("fmatrix", "--data", str(data), "--out", str(data / "test.csv"), "--matcher", "sift",
               "--work", str(tmp_path / "w"))
    assert proc.returncode == 2 and "would replace the input" in one_line_error(proc)
    assert (data / "test.csv").read_text().startswith("sample_id")


# --- 3-4. devices, depth and size limits on text inputs; long names cut in messages ---------------------------------

@pytest.mark.slow
def test_a_config_whose_base_is_a_device_or_too_deep_is_one_line(tmp_path: Path) -> None:
    zero = tmp_path / "zero.yaml"
    zero.write_text("base: /dev/zero\n")
    t = time.perf_counter()
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(zero)
    assert time.perf_counter() - t < 5
    deep = tmp_path / "deep.yaml"
    deep.write_text("a: " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_config(deep)
    big = tmp_path / "big.yaml"
    big.write_text("run:\n  seed: 0\n" + "#" * (2 << 20) + "\n")
    with pytest.raises(ConfigError, match="above its limit"):
        load_config(big)
    bomb = tmp_path / "bomb.yaml"  # a billion laughs: nine lines standing for 10^9 values
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"] + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    bomb.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match="more than"):
        load_config(bomb)
    proc = cli("reconstruct", "--config", str(zero), "--work", str(tmp_path / "w"))
    assert proc.returncode == 2 and "not a regular file" in one_line_error(proc)


@pytest.mark.slow
def test_a_sample_submission_that_is_a_fifo_does_not_hang(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    os.mkfifo(root / "sample_submission.csv")
    proc = cli(*fast("reconstruct", "--data", str(root), "--work", str(tmp_path / "w")), timeout=60)
    assert proc.returncode == 2 and "not a regular file" in one_line_error(proc)


@pytest.mark.slow
def test_a_huge_line_in_a_pairs_file_is_refused_in_one_short_line(scene6: Path, tmp_path: Path) -> None:
    listed = tmp_path / "pairs.txt"
    listed.write_text("0000.png " + "x" * 5_000_000 + "\n0000.png 0001.png\n")
    with pytest.raises(ValueError, match="at most 4096") as err:
        read_pairs(listed)
    assert len(str(err.value)) < 500
    proc = cli(*fast("reconstruct", str(scene_images(scene6)), "--work", str(tmp_path / "w"),
                     "--set", "pairs.strategies=[file]", "--set", f"pairs.file={listed}"))
    assert proc.returncode == 3 and len(proc.stderr) < 20_000 and "Traceback" not in proc.stderr
    summary = tmp_path / "w" / "summary.json"
    assert summary.stat().st_size < 20_000


# --- 5. --model-out: the user's folders, checked before any work --------------------------------------------------

@pytest.mark.slow
def test_model_out_refuses_a_folder_it_did_not_write_before_any_work(scene6: Path, tmp_path: Path) -> None:
    model = tmp_path / "MODEL"
    (model / "sparse" / "7").mkdir(parents=True)
    (model / "sparse" / "7" / "cameras.txt").write_text("the user's model")
    (model / "summary.txt").write_text("the user's notes")
    before = snapshot(model)
    proc = cli(*fast("reconstruct", str(scene_images(scene6)), "--work", str(tmp_path / "w"), "--model-out", str(model)))
    assert proc.returncode == 2 and "did not write" in one_line_error(proc)
    assert snapshot(model) == before and not (tmp_path / "w" / "images").exists()  # refused before any stage ran
    proc = cli(*fast("reconstruct", str(scene_images(scene6)), "--work", str(tmp_path / "w"), "--model-out", str(model),
                     "--model-overwrite"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (model / MARKER).is_file() and (model / "sparse" / "0" / "images.bin").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("case", ["a file", "the --out csv", "a scene work folder"])
def test_model_out_that_cannot_hold_models_is_refused_at_once(scene6: Path, tmp_path: Path, case: str) -> None:
    work, out = tmp_path / "w", tmp_path / "s.csv"
    if case == "a file":
        target = tmp_path / "model.txt"
        target.write_text("not a folder")
    elif case == "the --out csv":
        target = out
    else:
        target = work / "synthetic" / "box-scene"
    t = time.perf_counter()
    proc = cli(*fast("reconstruct", "--data", str(scene6), "--work", str(work), "--out", str(out), "--model-out",
                     str(target)))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert one_line_error(proc) and time.perf_counter() - t < 60
    assert not (work / "synthetic" / "box-scene" / "pairs.txt").exists()


@pytest.mark.slow
def test_a_dataset_named_like_a_model_file_is_refused_at_once(tmp_path: Path) -> None:
    make_scene(tmp_path / "data", n_images=4, seed=0, size=(160, 120), dataset="summary.txt", scene="a")
    make_scene(tmp_path / "data", n_images=4, seed=1, size=(160, 120), dataset="summary.txt", scene="b")
    proc = cli(*fast("reconstruct", "--data", str(tmp_path / "data"), "--work", str(tmp_path / "w"), "--model-out",
                     str(tmp_path / "MODEL")))
    assert proc.returncode == 2 and "where a model file goes" in one_line_error(proc)


@pytest.mark.slow
def test_model_out_cleans_a_killed_runs_staging_and_keeps_line_breaks_out_of_the_text_model(scene6: Path,
                                                                                            tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    for k, src in enumerate(sorted(scene_images(scene6).glob("*.png"))):
        shutil.copy(src, photos / (f"line\nbreak{k}.png" if k == 1 else src.name))
    model = tmp_path / "MODEL"
    model.mkdir()
    (model / MARKER).write_text("model\n")
    stale = model / ".model-partial-999999"
    (stale / "sparse").mkdir(parents=True)
    proc = cli(*fast("reconstruct", str(photos), "--work", str(tmp_path / "w"), "--model-out", str(model)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not stale.exists() and not list(model.glob(".model-partial-*"))
    text = pycolmap.Reconstruction()
    text.read_text(str(model / "sparse" / "0"))
    binary = pycolmap.Reconstruction(str(model / "sparse" / "0"))
    assert text.num_reg_images() == binary.num_reg_images() == 6
    assert "line\nbreak1.png" in {im.name for im in binary.images.values()}
    assert "line%0Abreak1.png" in {im.name for im in text.images.values()}


# --- 6. a full disk in the per-image camera check -----------------------------------------------------------------

@pytest.mark.slow
def test_a_full_disk_in_the_camera_check_keeps_the_grouped_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.infra import isolation

    root = tmp_path / "data"
    make_scene(root, n_images=8, seed=0, size=(320, 240))
    calls = []
    original = isolation.run_isolated

    def full_on_the_second_database(fn, args, what, timeout=None, disk=None):
        calls.append(what)
        if "database-per-image" in what:  # the camera check's database: the disk is full now
            monkeypatch.setattr(isolation, "LOW_DISK_BYTES", 1 << 62)
            try:
                return original(_no_database_factory, (), what, timeout, disk)
            finally:
                monkeypatch.setattr(isolation, "LOW_DISK_BYTES", 64 << 20)
        return original(fn, args, what, timeout, disk)

    monkeypatch.setattr(isolation, "run_isolated", full_on_the_second_database)
    import pipeline.sfm.colmap_db

    monkeypatch.setattr(pipeline.sfm.colmap_db, "run_isolated", full_on_the_second_database)
    summary = run(root, tmp_path / "s.csv", load_config(None, [*FAST, "cameras.fallback_when=always"]), tmp_path / "w")
    (unit,) = summary.units
    assert any("database-per-image" in c for c in calls)
    assert unit.error is None and unit.registered == 8 and len(registered_rows(tmp_path / "s.csv")) == 8
    sidecar = json.loads((tmp_path / "w" / "synthetic" / "box-scene" / "sparse.done.json").read_text())
    assert sidecar["fallback"]["kept"] == "grouped" and "ENOSPC" in sidecar["fallback"]["error"]


def _no_database_factory() -> None:
    raise RuntimeError("No registered database factory succeeded.")  # what pycolmap says on a full disk


# --- 7. a 255-byte folder name ----------------------------------------------------------------------------------

def test_long_names_give_short_work_folders() -> None:
    long = "é" * 127  # 254 bytes
    short = work_name(long)
    assert len(short.encode()) <= 64 and short != work_name(long[:-1] + "e") and work_name("plain") == "plain"


@pytest.mark.slow
def test_a_photos_folder_with_a_255_byte_name_reconstructs(scene6: Path, tmp_path: Path) -> None:
    photos = tmp_path / ("p" * 255)
    shutil.copytree(scene_images(scene6), photos)
    proc = cli(*fast("reconstruct", str(photos), "--work", str(tmp_path / "w")))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(registered_rows(tmp_path / "w" / "submission.csv")) == 6


# --- 8. a SIGKILL of the parent takes the COLMAP child with it -------------------------------------------------------

@pytest.mark.slow
def test_the_colmap_child_dies_with_its_parent(tmp_path: Path) -> None:
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""
        import sys, time
        sys.path.insert(0, sys.argv[1])
        from pipeline.infra.isolation import run_isolated
        run_isolated(time.sleep, (60,), "a long sleep")
    """), str(REPO)])
    child = None
    for _ in range(200):  # the child appears within a few seconds
        found = subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True, text=True).stdout.split()
        if found:
            child = int(found[0])
            break
        time.sleep(0.05)
    assert child is not None
    time.sleep(1.0)  # let it start (and arm its death signal)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(100):
        if not Path(f"/proc/{child}").exists() or "zombie" in Path(f"/proc/{child}/status").read_text().lower():
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the child outlived its parent")


# --- 9. hloc files with bad indices or values ---------------------------------------------------------------------

def _hloc_files(tmp_path: Path, names: list[str], bad: str) -> tuple[Path, Path]:
    features, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    rng = np.random.default_rng(0)
    with h5py.File(features, "w") as fh:
        for n in names:
            kp = rng.uniform(0, 300, (40, 2)).astype(np.float32)
            if bad == "nan" and n == names[1]:
                kp[3] = np.nan
            fh.create_group(n).create_dataset("keypoints", data=kp)
    with h5py.File(matches, "w") as fh:
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                m0 = np.arange(40, dtype=np.int32)
                if bad == "index" and (a, b) == (names[0], names[2]):
                    m0[5] = 1_000_000
                fh.create_group(f"{a}/{b}").create_dataset("matches0", data=m0)
    return features, matches


@pytest.mark.slow
@pytest.mark.parametrize("bad", ["index", "nan"])
def test_a_broken_hloc_file_names_the_file_and_the_pair(scene6: Path, tmp_path: Path, bad: str) -> None:
    names = sorted(p.name for p in scene_images(scene6).glob("*.png"))
    features, matches = _hloc_files(tmp_path, names, bad)
    proc = cli("reconstruct", str(scene_images(scene6)), "--work", str(tmp_path / "w"), "--set", "matcher.name=hloc",
               "--set", f"matcher.hloc.features={features}", "--set", f"matcher.hloc.matches={matches}")
    error = one_line_error(proc)
    assert proc.returncode == 3, proc.stderr[-2000:]
    if bad == "index":
        assert str(matches) in error and f"{names[0]!r} {names[2]!r}" in error and "out of range" in error
    else:
        assert str(features) in error and names[1] in error and "nan or inf" in error
    assert not list((tmp_path / "w").rglob("database.db"))  # nothing reached COLMAP


# --- 10. Unicode normal forms ---------------------------------------------------------------------------------------

@pytest.mark.slow
def test_nfc_rows_find_nfd_files_and_are_written_as_the_sample_spells_them(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    images = root / "train" / "synthetic" / "box-scene" / "images"
    nfc = {p.name: unicodedata.normalize("NFC", f"café-{p.stem}.png") for p in images.glob("*.png")}
    for old, new in nfc.items():
        (images / old).rename(images / unicodedata.normalize("NFD", new))
    rows = [(f"synthetic/box-scene/images/{n}", "synthetic", "box-scene") for n in sorted(nfc.values())]
    with open(root / "sample_submission.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        writer.writerows([*r, IDENTITY, "0;0;0"] for r in rows)
    (root / "test").symlink_to(root / "train")  # the sample submission reads test/
    out = tmp_path / "s.csv"
    run(root, out, load_config(None, FAST), tmp_path / "w")
    with open(out, newline="", encoding="utf-8") as fh:
        written = [r["image_path"] for r in csv.DictReader(fh)]
    assert written == [r[0] for r in rows]  # the sample's spelling (NFC)
    assert len(registered_rows(out)) == 6


@pytest.mark.slow
def test_nfc_labels_score_nfd_files(scene6: Path, tmp_path: Path) -> None:
    root = copy_data(scene6, tmp_path)
    images = root / "train" / "synthetic" / "box-scene" / "images"
    labels = root / "train" / "train_labels.csv"
    table = labels.read_text(encoding="utf-8")
    for p in sorted(images.glob("*.png")):
        new = f"café-{p.stem}.png"
        p.rename(images / unicodedata.normalize("NFD", new))
        table = table.replace(p.name, unicodedata.normalize("NFC", new))
    labels.write_text(table, encoding="utf-8")
    summary = run(root, tmp_path / "s.csv", load_config(None, FAST), tmp_path / "w")
    assert summary.scores and summary.scores["imc2024"]["mean"] > 0.5
    result = evaluate(labels, root / "train" / "train_thresholds.csv", tmp_path / "s.csv", metric="imc2023")
    assert result["mean"] > 0.5


# --- 11. one line where the docs promise one line -------------------------------------------------------------------

@pytest.fixture(scope="module")
def matched(scene6: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scene's work folder run up to verification."""
    work = tmp_path_factory.mktemp("matched") / "w"
    run(scene6, work / "s.csv", load_config(None, FAST), work, stop_after="verification")
    return work / "synthetic" / "box-scene"


@pytest.mark.slow
def test_export_errors_are_one_line_with_their_exit_codes(matched: Path, tmp_path: Path) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    proc = cli("export", "hloc", "--work", str(matched), "--out", str(a_file))
    assert proc.returncode == 2 and "is a file, not a folder" in one_line_error(proc)
    folder_inside = tmp_path / "out1"
    (folder_inside / "features.h5").mkdir(parents=True)
    proc = cli("export", "hloc", "--work", str(matched), "--out", str(folder_inside))
    assert proc.returncode == 1 and "features.h5" in one_line_error(proc)
    inside = cli("export", "hloc", "--work", str(matched), "--out", str(matched / "export"))
    assert inside.returncode == 2 and "only reads" in one_line_error(inside)
    if os.geteuid() != 0:  # root writes into read-only folders
        read_only = tmp_path / "ro"
        read_only.mkdir()
        read_only.chmod(stat.S_IRUSR | stat.S_IXUSR)
        proc = cli("export", "hloc", "--work", str(matched), "--out", str(read_only))
        assert proc.returncode == 1 and one_line_error(proc)
    broken = tmp_path / "broken"
    shutil.copytree(matched, broken)
    (broken / "images.json").write_text("{not json")
    proc = cli("export", "hloc", "--work", str(broken), "--out", str(tmp_path / "out2"))
    assert proc.returncode == 2 and "images.json" in one_line_error(proc)
    shutil.copy(matched / "images.json", broken / "images.json")
    (broken / "pairs.txt").write_text("only-one-name\n")
    proc = cli("export", "hloc", "--work", str(broken), "--out", str(tmp_path / "out3"))
    assert proc.returncode == 2 and "pairs.txt" in one_line_error(proc)


def test_pairs_with_file_but_no_pairs_file_is_one_line(scene6: Path, tmp_path: Path) -> None:
    proc = cli("pairs", "--images", str(scene_images(scene6)), "--out", str(tmp_path / "p.txt"), "--set",
               "pairs.strategies=[file]")
    assert proc.returncode == 2 and "pairs.file is not set" in one_line_error(proc)


def test_an_unexpected_error_is_one_line_and_exit_70(tmp_path: Path) -> None:
    code = textwrap.dedent("""
        import sys
        sys.path.insert(0, sys.argv[1])
        from pipeline import cli
        def broken(argv):
            raise KeyError("something no rule knows")
        sys.exit(cli.run_command(broken, []))
    """)
    proc = subprocess.run([sys.executable, "-c", code, str(REPO)], capture_output=True, text=True)
    assert proc.returncode == 70 and "internal error: KeyError" in proc.stderr and "Traceback" not in proc.stderr
    debug = subprocess.run([sys.executable, "-c", code, str(REPO)], capture_output=True, text=True,
                           env={**os.environ, "PIPELINE_DEBUG": "1"})
    assert "Traceback" in debug.stderr


# --- more of the same kind: links, FIFOs and devices planted where the run reads or writes ---------------------------

@pytest.mark.slow
def test_links_and_fifos_planted_in_the_work_folder_are_neither_followed_nor_waited_on(scene6: Path, tmp_path: Path) -> None:
    work = tmp_path / "w"
    run(scene6, tmp_path / "s.csv", load_config(None, FAST), work, stop_after="verification")
    scene_work = work / "synthetic" / "box-scene"
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "x.h5").write_bytes(b"mine")
    matches = scene_work / "matches.h5"
    matches.unlink()
    matches.with_name(matches.name + ".partial").symlink_to(outside / "x.h5")  # HDF5 would append through it
    (scene_work / "images.json").unlink()
    os.mkfifo(scene_work / "images.json")  # reading it would wait for ever
    (scene_work / "stages.json").unlink()
    os.mkfifo(scene_work / "stages.json")
    (scene_work / "keypoints.h5").unlink()
    (scene_work / "keypoints.h5").symlink_to("/dev/zero")  # hashing it would never end
    summary = run(scene6, tmp_path / "s.csv", load_config(None, FAST), work)
    assert summary.units[0].registered == 6
    assert (outside / "x.h5").read_bytes() == b"mine"


def test_an_image_that_is_a_fifo_or_a_device_is_skipped(scene6: Path, tmp_path: Path) -> None:
    from pipeline.io.images import ImageError, read_image

    os.mkfifo(tmp_path / "fifo.png")
    (tmp_path / "zero.png").symlink_to("/dev/zero")
    for name in ("fifo.png", "zero.png"):
        with pytest.raises(ImageError, match="not a regular file"):
            read_image(tmp_path / name)


@pytest.mark.slow
def test_out_inside_a_scene_work_folder_is_refused(scene6: Path, tmp_path: Path) -> None:
    work = tmp_path / "w"
    proc = cli(*fast("reconstruct", "--data", str(scene6), "--work", str(work), "--out",
                     str(work / "synthetic" / "box-scene" / "pairs.txt")))
    assert proc.returncode == 2 and "lies in the work folder" in one_line_error(proc)
