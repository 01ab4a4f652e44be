"""Unit checks of the stage functions: keypoint merging, the COLMAP pixel-origin shift, config overrides."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.config import ConfigError, apply_overrides, load_config
from pipeline.io.keypoints_h5 import read_keypoints
from pipeline.io.matches_h5 import pair_done
from pipeline.sfm.geometry import shift_fundamental
from pipeline.stages import keypoints
from pipeline.stages.keypoints import one_to_one


def _write_matches(path: Path, pairs: dict) -> None:
    with h5py.File(path, "w") as fh:
        for (a, b), (k0, k1, c) in pairs.items():
            g = fh.create_group(f"{a}/{b}")
            g["keypoints0"], g["keypoints1"], g["confidence"] = k0, k1, c
            g.attrs["complete"] = True


def test_merge_makes_tracks_across_pairs(tmp_path: Path) -> None:
    # The same point of image B is seen at slightly different positions in pairs A-B and B-C.
    pairs = {
        ("A", "B"): (np.array([[10.0, 10.0]], np.float32), np.array([[50.2, 60.3]], np.float32), np.array([0.5], np.float32)),
        ("B", "C"): (np.array([[50.6, 60.9]], np.float32), np.array([[90.0, 20.0]], np.float32), np.array([0.9], np.float32)),
    }
    _write_matches(tmp_path / "m.h5", pairs)
    keypoints.merge_keypoints(2.0, tmp_path / "m.h5", list(pairs), tmp_path / "k.h5")
    kps = read_keypoints(tmp_path / "k.h5")
    assert len(kps["B"]) == 1  # one keypoint for both observations: a track A-B-C
    np.testing.assert_allclose(kps["B"][0], [50.6, 60.9], atol=1e-5)  # the better-scored position
    with h5py.File(tmp_path / "k.h5") as fh:
        assert fh["matches/A/B"][()].tolist() == [[0, 0]]
        assert fh["matches/B/C"][()].tolist() == [[0, 0]]
    keypoints.merge_keypoints(0.25, tmp_path / "m.h5", list(pairs), tmp_path / "k2.h5")
    assert len(read_keypoints(tmp_path / "k2.h5")["B"]) == 2  # a finer grid keeps them apart


def test_one_to_one_keeps_best_per_keypoint() -> None:
    keep = one_to_one(np.array([0, 0, 1, 2]), np.array([5, 6, 7, 7]), np.array([0.9, 0.8, 0.95, 0.1]))
    assert keep.tolist() == [0, 2]


def test_fundamental_shift_to_colmap_origin() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    t = np.array([1.0, 0.2, 0.1])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    X = rng.uniform(-1, 1, (20, 3)) + [0, 0, 5]
    x0 = (K @ X.T).T
    x1 = (K @ (R @ X.T + t[:, None])).T
    x0, x1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
    h = lambda x: np.c_[x, np.ones(len(x))]  # noqa: E731
    assert np.abs(np.sum(h(x1) @ F * h(x0), axis=1)).max() < 1e-9
    Fs = shift_fundamental(F)
    res = np.abs(np.sum(h(x1 + 0.5) @ Fs * h(x0 + 0.5), axis=1))
    assert res.max() < 1e-9
    assert np.abs(np.sum(h(x1) @ Fs * h(x0), axis=1)).max() > 1e-6  # the shift matters


def test_overrides_parse_yaml_values_and_reject_unknown_keys() -> None:
    config = load_config(None, ["verification.threshold_px=0.5", "pairs.strategies=[exhaustive]"])
    assert config["verification"]["threshold_px"] == 0.5 and config["pairs"]["strategies"] == ["exhaustive"]
    with pytest.raises(ConfigError, match="no key 'nope'"):
        apply_overrides(config, ["mapping.nope=1"])
    with pytest.raises(ConfigError, match="section.key=value"):
        apply_overrides(config, ["run.seed"])


def test_pair_done_requires_complete_flag(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "m.h5", "w") as fh:
        fh.create_group("a/b")
        assert not pair_done(fh, "a", "b")
        fh["a/b"].attrs["complete"] = True
        assert pair_done(fh, "a", "b") and not pair_done(fh, "a", "c")
        fh["a/b"].attrs["images"] = "id-a|id-b"
        assert pair_done(fh, "a", "b", "id-a|id-b") and not pair_done(fh, "a", "b", "id-a|changed")


def test_exif_focal_length_becomes_the_prior(tmp_path: Path) -> None:
    from PIL import Image

    from pipeline.io.images import read_exif

    image = Image.fromarray(np.full((300, 400, 3), 100, np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 36  # FocalLengthIn35mmFilm: 36 mm -> focal = longest side
    image.save(tmp_path / "with.jpg", exif=exif)
    image.save(tmp_path / "without.jpg")
    assert read_exif(tmp_path / "with.jpg", 400, 300).focal_px == pytest.approx(400.0)
    assert read_exif(tmp_path / "without.jpg", 400, 300).focal_px is None


def test_sixteen_bit_and_rgba_images_read_as_full_range_uint8(tmp_path: Path) -> None:
    import cv2

    from pipeline.io.images import read_image

    ramp = (np.arange(64 * 64).reshape(64, 64) % 4096).astype(np.uint16)  # 12-bit data in 16-bit PNG
    cv2.imwrite(str(tmp_path / "deep.png"), ramp)
    gray = read_image(tmp_path / "deep.png", grayscale=True)
    assert gray.dtype == np.uint8 and gray.max() == 255 and gray.min() == 0
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., 2] = 200  # red in BGRA
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    rgb = read_image(tmp_path / "rgba.png")
    assert rgb.shape == (8, 8, 3) and rgb[0, 0].tolist() == [200, 0, 0]


def test_exact_merging_for_detector_keypoints(tmp_path: Path) -> None:
    pairs = {
        ("A", "B"): (np.array([[10.0, 10.0], [10.5, 10.5]], np.float32), np.array([[5.0, 5.0], [5.5, 5.5]], np.float32),
                     np.array([0.5, 0.4], np.float32)),
    }
    _write_matches(tmp_path / "m.h5", pairs)
    info = keypoints.merge_keypoints(None, tmp_path / "m.h5", list(pairs), tmp_path / "k.h5")
    assert info == {"keypoints": 4, "matches": 2}  # 0.5 px apart: kept apart without a grid
    keypoints.merge_keypoints(2.0, tmp_path / "m.h5", list(pairs), tmp_path / "k2.h5")
    assert len(read_keypoints(tmp_path / "k2.h5")["A"]) == 1


def test_outputs_are_reused_by_key_only_from_inside_the_work_folder(tmp_path: Path) -> None:
    import json

    from pipeline.stages.cache import INDEX, is_done, mark_done, remember, reuse

    work = tmp_path / "work"
    first = work / "d" / "a" / "pairs.txt"
    first.parent.mkdir(parents=True)
    first.write_text("a.png b.png\n")
    mark_done(first, "k1", pairs=1)
    remember(work, first, "k1")
    second = work / "e" / "b" / "pairs.txt"
    second.parent.mkdir(parents=True)
    assert reuse(work, second, "k2") is None and not second.exists()  # another key: nothing
    assert reuse(work, second, "k1") == {"pairs": 1}
    assert second.read_text() == first.read_text() and is_done(second, "k1")
    # an index entry that leads out of the work folder (or to a changed output) is not followed
    outside = tmp_path / "elsewhere" / "pairs.txt"
    outside.parent.mkdir()
    outside.write_text("x.png y.png\n")
    mark_done(outside, "k3")
    (work / INDEX / "pairs.txt.k3.json").write_text(json.dumps({"output": "../elsewhere/pairs.txt"}))
    third = work / "f" / "c" / "pairs.txt"
    third.parent.mkdir(parents=True)
    assert reuse(work, third, "k3") is None and not third.exists()
    first.write_text("changed\n")
    assert reuse(work, third, "k1") is None and not third.exists()
    # an index folder planted as a link is neither written through nor read
    planted = tmp_path / "planted"
    planted.mkdir()
    other = tmp_path / "work2"
    other.mkdir()
    (other / INDEX).symlink_to(planted, target_is_directory=True)
    inner = other / "d" / "pairs.txt"
    inner.parent.mkdir()
    inner.write_text("a.png b.png\n")
    mark_done(inner, "k9")
    remember(other, inner, "k9")
    assert list(planted.iterdir()) == []
