"""Accuracy parts of mapping, each shown to have its effect on a synthetic scene: camera grouping and
its per-image fallback, several mapping attempts, the relaxed pass that registers leftover images,
the merging of models split by a weak link."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.config import load_config
from pipeline.io.keypoints_h5 import read_keypoints, read_merged_matches
from pipeline.io.models import poses_by_name
from pipeline.io.pairs_file import read_pairs
from pipeline.io.survey import ImageInfo, read_survey
from pipeline.io.verified_h5 import read_verified
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.sfm import colmap_db as database
from pipeline.sfm import mapper as mapping
from pipeline.sfm.cameras import camera_groups, camera_priors
from pipeline.stages.cache import done_info
from pipeline.synth import make_scene

FAST = ["matcher.name=sift", "matcher.sift.max_size=640", "matcher.sift.max_keypoints=2000"]


def info(w: int, h: int, focal: float | None = None, make: str = "", model: str = "") -> ImageInfo:
    return ImageInfo("sha", w, h, focal, make, model)


def test_camera_groups_follow_exif_then_size_then_images() -> None:
    one_capture = {"a": info(640, 480), "b": info(640, 480), "c": info(480, 640)}
    groups, reason = camera_groups(one_capture, "auto")
    assert groups == {"a": 0, "b": 0, "c": 1} and "by image size" in reason
    mixed = {**one_capture, "d": info(100, 80)}  # three sizes without EXIF: a collection, not one capture
    assert len(set(camera_groups(mixed, "auto")[0].values())) == 4
    exif = {"x": info(640, 480, 500.0, "Canon", "R5"), "y": info(640, 480, 500.0, "Canon", "R5"),
            "z": info(640, 480, 700.0, "Canon", "R5"), "w": info(640, 480)}
    groups, reason = camera_groups(exif, "auto")
    assert groups["x"] == groups["y"] != groups["z"] and groups["w"] not in (groups["x"], groups["z"])
    assert "EXIF" in reason
    assert len(set(camera_groups(exif, "per_image")[0].values())) == 4
    assert set(camera_groups(exif, "per_size")[0].values()) == {0}


@pytest.mark.slow
def test_wrongly_shared_cameras_fall_back_to_per_image(tmp_path: Path) -> None:
    # Two lenses (focal 1x and 0.7x) of one image size and no EXIF: "auto" shares one camera by size.
    make_scene(tmp_path / "data", n_images=12, seed=0, size=(320, 240), cameras=2)
    labels, thresholds = tmp_path / "data/train/train_labels.csv", tmp_path / "data/train/train_thresholds.csv"
    scores = {}
    for fallback in ("false", "true"):
        out = tmp_path / f"{fallback}.csv"
        run(tmp_path / "data", out, load_config(None, [*FAST, "cameras.mode=auto", f"cameras.fallback_per_image={fallback}"]),
            tmp_path / "work")
        scores[fallback] = evaluate(labels, thresholds, out, metric="imc2023")["mean"]
    decided = done_info(tmp_path / "work/synthetic/box-scene/sparse")["fallback"]
    assert decided["kept"] == "per_image" and decided["grouped"][2] > 1.5 * decided["per_image"][2]
    # Per-image cameras at 320x240 move by +-0.1 with any small change of the matches (contrast threshold
    # 0.019 / 0.02 / 0.021 gave 0.80 / 0.99 / 0.99 in one run), so the bound leaves room for that.
    assert scores["true"] >= 0.8 > 0.5 > scores["false"], scores


@pytest.fixture(scope="module")
def verified_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10-image synthetic scene run up to verification (its work folder)."""
    root = tmp_path_factory.mktemp("robust")
    make_scene(root / "data", n_images=10, seed=0, size=(320, 240))
    run(root / "data", root / "s.csv", load_config(None, [*FAST, "cameras.mode=per_size"]), root / "w",
        stop_after="verification")
    return root


def _database(root: Path, weaken: str | Callable[[tuple[str, str]], bool] | None, inliers: int, out: Path,
              scramble: bool = False) -> Path:
    """``database.db`` of the scene with the verified pairs of image ``weaken`` (or the pairs it
    selects, when a predicate) cut to ``inliers`` inliers; ``scramble``: those inliers then pair
    each keypoint of the first image with another one's partner (wrong matches)."""
    w = root / "w/synthetic/box-scene"
    infos = read_survey(w / "images.json")
    weak = weaken if callable(weaken) else (lambda p: weaken in p)

    def cut(inl: np.ndarray) -> np.ndarray:
        inl = inl[:inliers].copy()
        if scramble:
            inl[:, 1] = np.roll(inl[:, 1], len(inl) // 2)
        return inl

    verified = {p: ((F, cut(inl)) if weak(p) else (F, inl)) for p, (F, inl) in read_verified(w / "verified.h5").items()}
    pairs = read_pairs(w / "pairs.txt")
    database.write_database(out, camera_priors(infos, 1.2), read_keypoints(w / "keypoints.h5"),
                            read_merged_matches(w / "keypoints.h5", pairs), verified, camera_groups(infos, "per_size")[0])
    return out


@pytest.mark.slow
def test_relaxed_pass_registers_an_image_the_strict_pass_rejects(verified_scene: Path, tmp_path: Path) -> None:
    names = sorted(read_survey(verified_scene / "w/synthetic/box-scene/images.json"))
    weak = names[5]
    db = _database(verified_scene, weak, 12, tmp_path / "weak.db")  # 12 < min_num_matches (15): pairs unused
    images = verified_scene / "data/train/synthetic/box-scene/images"
    conf = load_config(None, FAST)["mapping"]
    strict = mapping.run({**conf, "relaxed_pass": False}, 0, db, images, tmp_path / "strict")
    relaxed = mapping.run({**conf, "relaxed_pass": True}, 0, db, images, tmp_path / "relaxed")
    assert strict[0].num_reg_images() == 9 and weak not in {im.name for im in strict[0].images.values()}
    assert relaxed[0].num_reg_images() == 10 and weak in {im.name for im in relaxed[0].images.values() if im.has_pose}


@pytest.mark.slow
def test_several_attempts_keep_the_best_seed(verified_scene: Path, tmp_path: Path) -> None:
    db = _database(verified_scene, None, 0, tmp_path / "db.db")
    images = verified_scene / "data/train/synthetic/box-scene/images"
    conf = load_config(None, FAST)["mapping"]
    single = [mapping.model_score(mapping.run({**conf, "attempts": 1}, k, db, images, tmp_path / f"seed{k}")) for k in range(3)]
    best = mapping.model_score(mapping.run({**conf, "attempts": 3}, 0, db, images, tmp_path / "three"))
    assert best == max(single)
    shutil.rmtree(tmp_path / "three")


def _max_relative_rotation_error(rec, labels: Path) -> float:
    """Largest angle (degrees) between a model's and the ground truth's relative rotations, over image pairs."""
    gt = {Path(r.image_path).name: np.array([float(v) for v in r.rotation_matrix.split(";")]).reshape(3, 3)
          for r in pd.read_csv(labels).itertuples()}
    poses = poses_by_name(rec)
    names = sorted(poses)
    worst = 0.0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            rel = (poses[b][0] @ poses[a][0].T) @ (gt[b] @ gt[a].T).T
            worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))))
    return worst


@pytest.mark.slow
def test_models_split_by_a_weak_link_are_merged(verified_scene: Path, tmp_path: Path) -> None:
    names = sorted(read_survey(verified_scene / "w/synthetic/box-scene/images.json"))
    part = set(names[:5])
    # Every pair across the two halves of the ring keeps 12 inliers: below min_num_matches (15), so the
    # mapper cannot cross; the merge aligns the halves through those weak matches.
    db = _database(verified_scene, lambda p: (p[0] in part) != (p[1] in part), 12, tmp_path / "split.db")
    images = verified_scene / "data/train/synthetic/box-scene/images"
    conf = {**load_config(None, FAST)["mapping"], "relaxed_pass": False}  # the merge alone (the relaxed pass joins too)
    split = mapping.run({**conf, "merge_models": False}, 0, db, images, tmp_path / "split")
    merged = mapping.run({**conf, "merge_models": True}, 0, db, images, tmp_path / "merged")
    assert len(split) == 2 and sorted(m.num_reg_images() for m in split.values()) == [5, 5]
    assert len(merged) == 1 and merged[0].num_reg_images() == 10
    labels = verified_scene / "data/train/train_labels.csv"
    assert _max_relative_rotation_error(merged[0], labels) < 1.0
    # A second run gives the same merged model (seeded alignment, one-thread adjustment).
    again = mapping.run({**conf, "merge_models": True}, 0, db, images, tmp_path / "again")
    assert poses_by_name(again[0]).keys() == poses_by_name(merged[0]).keys()
    for name, (R, t) in poses_by_name(again[0]).items():
        assert np.array_equal(R, poses_by_name(merged[0])[name][0]) and np.array_equal(t, poses_by_name(merged[0])[name][1])


@pytest.mark.slow
def test_models_joined_only_by_wrong_matches_stay_apart(verified_scene: Path, tmp_path: Path) -> None:
    names = sorted(read_survey(verified_scene / "w/synthetic/box-scene/images.json"))
    part = set(names[:5])
    db = _database(verified_scene, lambda p: (p[0] in part) != (p[1] in part), 12, tmp_path / "wrong.db", scramble=True)
    images = verified_scene / "data/train/synthetic/box-scene/images"
    conf = {**load_config(None, FAST)["mapping"], "merge_models": True, "relaxed_pass": False}  # the merge's judgement
    models = mapping.run(conf, 0, db, images, tmp_path / "m")
    assert sorted(m.num_reg_images() for m in models.values()) == [5, 5]


@pytest.mark.slow
def test_the_relaxed_pass_registers_through_wrong_links(verified_scene: Path, tmp_path: Path) -> None:
    """Why the IMC2025 profile turns mapping.relaxed_pass off: where two halves are joined only by wrong matches, the
    merge keeps them apart, but the relaxed pass registers the other half through them, at wrong poses."""
    names = sorted(read_survey(verified_scene / "w/synthetic/box-scene/images.json"))
    part = set(names[:5])
    db = _database(verified_scene, lambda p: (p[0] in part) != (p[1] in part), 12, tmp_path / "wrong.db", scramble=True)
    images = verified_scene / "data/train/synthetic/box-scene/images"
    labels = verified_scene / "data/train/train_labels.csv"
    conf = {**load_config(None, FAST)["mapping"], "merge_models": True}
    apart = mapping.run({**conf, "relaxed_pass": False}, 0, db, images, tmp_path / "apart")
    joined = mapping.run({**conf, "relaxed_pass": True}, 0, db, images, tmp_path / "joined")
    assert sorted(m.num_reg_images() for m in apart.values()) == [5, 5]
    assert all(_max_relative_rotation_error(m, labels) < 1.0 for m in apart.values())
    assert joined[0].num_reg_images() == 10 and _max_relative_rotation_error(joined[0], labels) > 30.0
    # Used only through pairs the mapper itself trusts (mapping.relaxed.min_num_matches 15, as the IMC2025
    # profile sets it), the relaxed pass leaves the weak wrong links alone.
    trusted = mapping.run({**conf, "relaxed_pass": True, "relaxed": {**conf["relaxed"], "min_num_matches": 15}}, 0, db,
                          images, tmp_path / "trusted")
    assert sorted(m.num_reg_images() for m in trusted.values()) == [5, 5]
    assert all(_max_relative_rotation_error(m, labels) < 1.0 for m in trusted.values())


@pytest.mark.slow
def test_a_failed_merge_keeps_the_models(verified_scene: Path, tmp_path: Path, monkeypatch) -> None:
    import pycolmap

    from pipeline.sfm import merging

    names = sorted(read_survey(verified_scene / "w/synthetic/box-scene/images.json"))
    part = set(names[:5])
    db = _database(verified_scene, lambda p: (p[0] in part) != (p[1] in part), 12, tmp_path / "split.db")
    images = verified_scene / "data/train/synthetic/box-scene/images"

    def failing(*args, **kwargs):
        raise RuntimeError("Check failed: triangulation")

    monkeypatch.setattr(merging.pycolmap, "triangulate_points", failing)  # in this process: not isolated
    conf = {**load_config(None, FAST)["mapping"], "merge_models": True, "relaxed_pass": False}
    models = mapping.run(conf, 0, db, images, tmp_path / "m", isolated=False)
    assert sorted(m.num_reg_images() for m in models.values()) == [5, 5]
    assert all(isinstance(m, pycolmap.Reconstruction) for m in models.values())


def test_per_image_cameras_must_register_clearly_more_where_their_focals_agree() -> None:
    """The camera check's judgement: agreeing per-image focal lengths say the capture is the one camera the
    grouping shared, so one more image is not worth a camera per image; disagreeing ones (two lenses) keep
    the old rule (more images, or as many at a clearly lower reprojection error)."""
    from pipeline.stages.camera_check import keep_per_image

    cameras = load_config(None, [])["cameras"]
    agree, disagree = 1.05, 1.4
    assert not keep_per_image((7, 7, -0.5), (8, 8, -0.5), agree, cameras)  # the hidden ring: 7 grouped, 8 per image
    assert keep_per_image((7, 7, -0.5), (8, 8, -0.5), disagree, cameras)
    assert keep_per_image((8, 8, -0.5), (10, 10, -0.5), agree, cameras)  # 25% of 8 = 2 more: clearly more
    assert not keep_per_image((12, 12, -0.5), (14, 14, -0.5), agree, cameras)  # 2 < 25% of 12
    assert keep_per_image((12, 12, -1.2), (12, 12, -0.5), disagree, cameras)  # wrongly shared: error 2.4x
    assert not keep_per_image((12, 12, -1.2), (12, 12, -0.5), agree, cameras)
    assert not keep_per_image((12, 12, -0.5), (11, 12, -0.3), disagree, cameras)


@pytest.mark.slow
def test_known_cameras_are_used_and_held_fixed(tmp_path: Path) -> None:
    """cameras.file: IMC's calibration.csv layout gives each image its camera (PINHOLE, COLMAP's corner origin);
    cameras.known fixed keeps it through every adjustment, init refines it from there."""
    import pycolmap

    make_scene(tmp_path / "data", n_images=8, seed=6, size=(480, 360))
    calib = tmp_path / "data" / "train" / "calibration.csv"
    k = [float(v) for v in pd.read_csv(calib)["calibration_matrix"][0].split(";")]
    wanted = [k[0], k[4], k[2] + 0.5, k[5] + 0.5]
    sparse = {}
    for mode in ("fixed", "init"):
        config = load_config(None, [*FAST, f"cameras.file={calib}", f"cameras.known={mode}"])
        run(tmp_path / "data", tmp_path / f"{mode}.csv", config, tmp_path / "work")
        sparse[mode] = pycolmap.Reconstruction(str(tmp_path / "work" / "synthetic" / "box-scene" / "sparse" / "0"))
        assert sparse[mode].num_reg_images() == 8
        assert {c.model for c in sparse[mode].cameras.values()} == {pycolmap.CameraModelId.PINHOLE}
    (fixed,) = sparse["fixed"].cameras.values()
    np.testing.assert_array_equal(fixed.params, wanted)
    (refined,) = sparse["init"].cameras.values()
    assert not np.array_equal(refined.params, wanted) and np.allclose(refined.params, wanted, rtol=0.01)
