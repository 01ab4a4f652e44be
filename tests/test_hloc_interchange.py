"""hloc interchange: ``pairs.strategies: [file]``, ``python -m pipeline export hloc`` and ``matcher.name: hloc``.

The round trip is the contract: a scene reconstructed with SIFT, exported to hloc's files and
reconstructed again from those files alone (the hloc matcher reads no pixels, the pairs come from the
exported ``pairs.txt``) gives the same COLMAP database, row for row, and the same submission, byte for
byte. The exported files are read back with
h5py alone, in hloc's layout, so another tool can take them.
"""

from __future__ import annotations

import logging
import sqlite3
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.cli import main as cli_main
from pipeline.config import ConfigError, load_config
from pipeline.io.pairs_file import write_pairs
from pipeline.pairing import pairs_signature, select_pairs
from pipeline.run.runner import run
from pipeline.synth import make_scene

NAMES = [f"image_{i:03d}.png" for i in range(30)]


def database_rows(path: Path) -> dict[str, list[tuple]]:
    """Every row of every table of a COLMAP database, sorted per table."""
    with sqlite3.connect(path) as db:
        tables = [t for (t,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {t: sorted(db.execute(f"SELECT * FROM {t}").fetchall(), key=repr) for t in tables}


def file_conf(path: Path | str, *strategies: str) -> dict:
    """The default ``pairs`` section reading ``path`` with the given strategies (default: file alone)."""
    return load_config(None, [f"pairs.file={path}", f"pairs.strategies=[{','.join(strategies or ('file',))}]"])["pairs"]


def test_file_alone_gives_exactly_its_pairs_even_below_exhaustive_below(tmp_path: Path,
                                                                        caplog: pytest.LogCaptureFixture) -> None:
    listed = tmp_path / "pairs.txt"
    write_pairs(listed, [("image_003.png", "image_001.png"), ("image_001.png", "image_002.png"),
                         ("image_001.png", "elsewhere.png")])
    few = NAMES[:5]  # fewer than exhaustive_below (20): exhaustive would give 10 pairs
    with caplog.at_level(logging.WARNING):
        pairs, counts = select_pairs(tmp_path, few, file_conf(listed))
    assert pairs == [("image_001.png", "image_002.png"), ("image_001.png", "image_003.png")]
    assert counts == {"file": 2}
    assert "elsewhere.png" in caplog.text and "1 of 3 pairs" in caplog.text


def test_file_with_other_strategies_is_a_union(tmp_path: Path) -> None:
    listed = tmp_path / "pairs.txt"
    write_pairs(listed, [("image_000.png", "image_029.png")])
    pairs, counts = select_pairs(tmp_path, NAMES[:5] + ["image_029.png"], file_conf(listed, "exhaustive", "file"))
    assert len(pairs) == 15 and counts == {"exhaustive": 15}  # exhaustive already holds the listed pair
    assert ("image_000.png", "image_029.png") in pairs


def test_scene_placeholder_and_the_cache_key_follows_the_file_content(tmp_path: Path) -> None:
    (tmp_path / "ds").mkdir()
    per_scene = tmp_path / "ds" / "church.txt"
    write_pairs(per_scene, [("image_000.png", "image_001.png")])
    conf = file_conf(tmp_path / "{dataset}" / "{scene}.txt")
    pairs, _ = select_pairs(tmp_path, NAMES, conf, scene=("ds", "church"))
    assert pairs == [("image_000.png", "image_001.png")]
    before = pairs_signature(conf, {}, ("ds", "church"))
    write_pairs(per_scene, [("image_000.png", "image_002.png")])
    assert pairs_signature(conf, {}, ("ds", "church")) != before
    with pytest.raises(ConfigError, match="other.txt is not a file"):
        select_pairs(tmp_path, NAMES, conf, scene=("ds", "other"))


def test_missing_unset_or_foreign_pairs_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="pairs.file is not set"):
        select_pairs(tmp_path, NAMES, file_conf("null"))
    foreign = tmp_path / "foreign.txt"
    write_pairs(foreign, [("a.png", "b.png")])
    with pytest.raises(ConfigError, match="none of its 1 pairs"):
        select_pairs(tmp_path, NAMES, file_conf(foreign))
    broken = tmp_path / "broken.txt"
    broken.write_text("image_000.png image_001.png extra\n")
    with pytest.raises(ConfigError, match="broken.txt"):
        select_pairs(tmp_path, NAMES, file_conf(broken))


@pytest.mark.slow
def test_export_then_import_gives_the_same_submission(tmp_path: Path) -> None:
    data = tmp_path / "data"
    make_scene(data, n_images=8, seed=3, size=(480, 360))
    sift = load_config(None, ["matcher.name=sift"])
    first = tmp_path / "first.csv"
    summary = run(data, first, sift, tmp_path / "work1", split="train")
    assert summary.scenes[0].registered == 8
    scene_work = tmp_path / "work1" / "synthetic" / "box-scene"
    exported = tmp_path / "hloc"
    assert cli_main(["export", "hloc", "--work", str(scene_work), "--out", str(exported)]) == 0

    # hloc's layout, read with h5py alone: what hloc's own readers take.
    with h5py.File(exported / "features.h5", "r") as fh, h5py.File(exported / "matches.h5", "r") as mh:
        lines = (exported / "pairs.txt").read_text().splitlines()
        assert len(lines) == len((scene_work / "pairs.txt").read_text().splitlines()) == 28
        a, b = lines[0].split()
        kp0, kp1 = fh[a]["keypoints"][()], fh[b]["keypoints"][()]
        assert kp0.dtype == np.float32 and kp0.shape[1] == 2 and tuple(fh[a]["image_size"][()]) == (480, 360)
        m0 = mh[a][b]["matches0"][()]
        assert m0.shape == (len(kp0),) and m0.dtype == np.int32
        valid = m0 >= 0
        assert valid.sum() > 50 and m0[valid].max() < len(kp1)
        assert len(np.unique(m0[valid])) == valid.sum()  # one-to-one
        # SIFT's descriptors, (128, N) as hloc stores them: matching them again finds the exported matches
        d0, d1 = fh[a]["descriptors"][()], fh[b]["descriptors"][()]
        assert d0.shape == (128, len(kp0)) and d1.shape == (128, len(kp1)) and d0.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(d0, axis=0), 1.0, atol=1e-4)
        nearest = np.argmax(d0.T @ d1, axis=1)
        assert (nearest[valid] == m0[valid]).mean() > 0.99

    imported = load_config(None, ["matcher.name=hloc", f"matcher.hloc.features={exported / 'features.h5'}",
                                  f"matcher.hloc.matches={exported / 'matches.h5'}", "pairs.strategies=[file]",
                                  f"pairs.file={exported / 'pairs.txt'}"])
    second = tmp_path / "second.csv"
    summary = run(data, second, imported, tmp_path / "work2", split="train")
    assert summary.scenes[0].registered == 8
    scene_work2 = tmp_path / "work2" / "synthetic" / "box-scene"
    rows, rows2 = database_rows(scene_work / "database.db"), database_rows(scene_work2 / "database.db")
    assert {"keypoints", "matches", "two_view_geometries"} <= set(rows) and len(rows["two_view_geometries"]) > 20
    assert rows2 == rows
    assert second.read_bytes() == first.read_bytes()


def test_export_of_an_unfinished_scene_names_what_is_missing(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.ERROR):
        assert cli_main(["export", "hloc", "--work", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "no images.json, pairs.txt, keypoints.h5" in caplog.text and "--stop-after keypoints" in caplog.text
