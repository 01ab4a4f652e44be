"""Tests of ``pipeline.synth``: IMC2023 layout, exact geometry, determinism, reconstructability, covisibility."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline import synth
from pipeline.cli import main as pipeline_main
from pipeline.infra.paths import MARKER

# The column lists of the shared IMC2023 train files (../shared/data/imc/train), hardcoded on purpose.
IMC_LABEL_COLUMNS = ["dataset", "scene", "image_path", "rotation_matrix", "translation_vector"]
IMC_THRESHOLD_COLUMNS = [
    "dataset", "scene", "thresholds", "rotation_thresholds_deg", "translation_thresholds_m", "rig_radius_m",
]
IMC_CALIBRATION_COLUMNS = ["dataset", "scene", "image_path", "calibration_matrix", "width", "height"]


@pytest.fixture(scope="module")
def scene12(tmp_path_factory: pytest.TempPathFactory) -> synth.SynthScene:
    """The default 12-image scene, rendered once for the module through the command line."""
    out = tmp_path_factory.mktemp("synth12")
    assert pipeline_main(["synth", "--out", str(out), "--images", "12", "--seed", "0"]) == 0
    return synth.load_scene(out)


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _floats(text: str) -> np.ndarray:
    return np.array([float(x) for x in text.split(";")])


def _labels(scene: synth.SynthScene) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(K, R, t) by image file name, parsed from the CSV files on disk."""
    _, labels = _read_csv(scene.labels_csv)
    _, calib = _read_csv(scene.calibration_csv)
    K = {Path(r["image_path"]).name: _floats(r["calibration_matrix"]).reshape(3, 3) for r in calib}
    return {
        Path(r["image_path"]).name: (K[Path(r["image_path"]).name], _floats(r["rotation_matrix"]).reshape(3, 3),
                                     _floats(r["translation_vector"]))
        for r in labels
    }


def _sift(path: Path) -> tuple[np.ndarray, np.ndarray]:
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=4000).detectAndCompute(gray, None)
    return np.array([k.pt for k in keypoints], np.float64), descriptors


def _match(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours passing the ratio test, as (M, 2) index pairs."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(desc_a, desc_b, k=2)
    backward = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(desc_b, desc_a, k=1) if m}
    pairs = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in forward
        if len(m) == 2 and m[0].distance < ratio * m[1].distance and backward.get(m[0].trainIdx) == m[0].queryIdx
    ]
    return np.array(pairs, np.int64).reshape(-1, 2)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _sampson_px(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Square root of the Sampson error (pixels) of correspondences xa <-> xb under x_b^T F x_a = 0."""
    ha = np.column_stack([xa, np.ones(len(xa))])
    hb = np.column_stack([xb, np.ones(len(xb))])
    Fa, Ftb = ha @ F.T, hb @ F
    num = np.sum(hb * Fa, axis=1) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return np.sqrt(num / den)


def _relative_rotation_deg(Ra: np.ndarray, Rb: np.ndarray, Ra_gt: np.ndarray, Rb_gt: np.ndarray) -> float:
    delta = (Rb @ Ra.T) @ (Rb_gt @ Ra_gt.T).T
    return float(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))


def _reconstruct(scene: synth.SynthScene, work: Path) -> dict[int, pycolmap.Reconstruction]:
    """Minimal SIFT -> MAGSAC F -> COLMAP database -> incremental mapping, for the reconstructability check."""
    features = {name: _sift(path) for name, path in scene.image_paths.items()}
    width, height = scene.size
    db_path = work / "database.db"
    with pycolmap.Database.open(str(db_path)) as db:
        camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height,
                                 params=[1.2 * max(width, height), width / 2, height / 2, 0.0])
        camera_id = db.write_camera(camera)
        ids = {}
        for name in scene.names:
            ids[name] = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
            db.write_keypoints(ids[name], (features[name][0] + 0.5).astype(np.float32))  # COLMAP pixel origin
        for i, a in enumerate(scene.names):
            for b in scene.names[i + 1 :]:
                matches = _match(features[a][1], features[b][1])
                if len(matches) < 30:
                    continue
                xa = features[a][0][matches[:, 0]] + 0.5
                xb = features[b][0][matches[:, 1]] + 0.5
                F, mask = cv2.findFundamentalMat(xa, xb, cv2.USAC_MAGSAC, 1.0, 0.9999, 10000)
                if F is None or F.shape != (3, 3) or mask.sum() < 30:
                    continue
                db.write_matches(ids[a], ids[b], matches.astype(np.uint32))
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                geometry.F = F
                geometry.inlier_matches = matches[mask.ravel() > 0].astype(np.uint32)
                db.write_two_view_geometry(ids[a], ids[b], geometry)
    options = pycolmap.IncrementalPipelineOptions(min_model_size=3, random_seed=0, num_threads=2, extract_colors=False)
    (work / "sparse").mkdir()
    return pycolmap.incremental_mapping(str(db_path), str(scene.image_dir), str(work / "sparse"), options)


@pytest.mark.slow
def test_layout_and_csv_columns(scene12: synth.SynthScene) -> None:
    train = scene12.root / "train"
    images = sorted((train / "synthetic" / "box-scene" / "images").glob("*.png"))
    assert [p.name for p in images] == [f"{i:04d}.png" for i in range(12)]
    assert cv2.imread(str(images[0])).shape == (480, 640, 3)

    columns, labels = _read_csv(train / "train_labels.csv")
    assert columns == IMC_LABEL_COLUMNS
    assert [r["image_path"] for r in labels] == [f"synthetic/box-scene/images/{i:04d}.png" for i in range(12)]
    assert all((train / r["image_path"]).is_file() for r in labels)
    for row in labels:
        R, t = _floats(row["rotation_matrix"]).reshape(3, 3), _floats(row["translation_vector"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
        assert t.shape == (3,)
        name = Path(row["image_path"]).name
        np.testing.assert_array_equal(R, scene12.R[name])  # full precision round trip
        np.testing.assert_array_equal(t, scene12.t[name])

    columns, thresholds = _read_csv(train / "train_thresholds.csv")
    assert columns == IMC_THRESHOLD_COLUMNS
    assert len(thresholds) == 1
    row = thresholds[0]
    radius = float(row["rig_radius_m"])
    assert radius == pytest.approx(scene12.rig_radius, rel=1e-5)
    np.testing.assert_allclose(_floats(row["thresholds"]), radius * np.array([0.0025, 0.005, 0.01, 0.02, 0.05, 0.1]),
                               rtol=1e-5)
    assert row["rotation_thresholds_deg"] == "1;2;3;4;5;6;7;8;9;10"
    np.testing.assert_allclose(_floats(row["translation_thresholds_m"]),
                               np.geomspace(0.01 * radius, 0.2 * radius, 10), rtol=1e-5)

    columns, calib = _read_csv(train / "calibration.csv")
    assert columns == IMC_CALIBRATION_COLUMNS
    K = _floats(calib[0]["calibration_matrix"]).reshape(3, 3)
    assert (calib[0]["width"], calib[0]["height"]) == ("640", "480")
    assert 1.0 * 640 <= K[0, 0] <= 1.3 * 640 and K[0, 0] == K[1, 1]
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)  # image centre with integer pixel centres


@pytest.mark.slow
def test_other_scenes_rows_are_kept(tmp_path: Path) -> None:
    synth.make_scene(tmp_path, n_images=3, size=(96, 64), scene="a")
    synth.make_scene(tmp_path, n_images=2, size=(96, 64), scene="b")
    synth.make_scene(tmp_path, n_images=4, size=(96, 64), scene="a")  # rerun of "a" with more images
    _, labels = _read_csv(tmp_path / "train" / "train_labels.csv")
    assert [(r["scene"], Path(r["image_path"]).name) for r in labels] == (
        [("a", f"{i:04d}.png") for i in range(4)] + [("b", f"{i:04d}.png") for i in range(2)]
    )
    _, thresholds = _read_csv(tmp_path / "train" / "train_thresholds.csv")
    assert [r["scene"] for r in thresholds] == ["a", "b"]
    with pytest.raises(FileNotFoundError):
        synth.load_scene(tmp_path)  # two scenes: ambiguous without a name
    assert synth.load_scene(tmp_path, scene="b").names == ["0000.png", "0001.png"]
    synth.make_scene(tmp_path, n_images=2, size=(96, 64), scene="a")  # fewer images: stale ones are removed
    assert sorted(p.name for p in (tmp_path / "train" / "synthetic" / "a" / "images").iterdir()) == [
        "0000.png", "0001.png"]
    _, labels = _read_csv(tmp_path / "train" / "train_labels.csv")
    assert [r["scene"] for r in labels] == ["a", "a", "b", "b"]


def test_matches_obey_ground_truth_epipolar_geometry(scene12: synth.SynthScene) -> None:
    gt = _labels(scene12)
    for a, b in (("0000.png", "0001.png"), ("0005.png", "0006.png")):
        (Ka, Ra, ta), (Kb, Rb, tb) = gt[a], gt[b]
        R_rel = Rb @ Ra.T
        F = np.linalg.inv(Kb).T @ _skew(tb - R_rel @ ta) @ R_rel @ np.linalg.inv(Ka)
        (xa, da), (xb, db) = _sift(scene12.image_paths[a]), _sift(scene12.image_paths[b])
        matches = _match(da, db)
        assert len(matches) > 300
        error = _sampson_px(F, xa[matches[:, 0]], xb[matches[:, 1]])
        assert np.median(error) < 0.5
        assert np.mean(error < 1.5) > 0.8
        # A pose that is slightly wrong (0.5 degree of tilt about the camera x axis) must be clearly detected.
        c, s = np.cos(np.radians(0.5)), np.sin(np.radians(0.5))
        R_bad = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ R_rel
        F_bad = np.linalg.inv(Kb).T @ _skew(tb - R_bad @ ta) @ R_bad @ np.linalg.inv(Ka)
        assert np.median(_sampson_px(F_bad, xa[matches[:, 0]], xb[matches[:, 1]])) > 1.0


def test_depth_warp_reproduces_neighbour_image(scene12: synth.SynthScene) -> None:
    """Warping view 1 into view 0 through view 0's exact depth reproduces view 0 pixel for pixel."""
    a, b = "0000.png", "0001.png"
    depth, plane_a = synth.render_depth(scene12, a)
    _, plane_b = synth.render_depth(scene12, b)
    height, width = depth.shape
    vs, us = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.linalg.inv(scene12.K[a]) @ np.stack([us.ravel(), vs.ravel(), np.ones(us.size)])
    finite = np.isfinite(depth.ravel())
    world = scene12.R[a].T @ (rays[:, finite] * depth.ravel()[finite] - scene12.t[a][:, None])
    img_a = cv2.imread(str(scene12.image_paths[a]), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    img_b = cv2.imread(str(scene12.image_paths[b]), cv2.IMREAD_GRAYSCALE).astype(np.float32)

    def correlation(shift_px: float) -> float:
        pix = scene12.K[b] @ (scene12.R[b] @ world + scene12.t[b][:, None])
        map_x = np.full(us.size, -10.0, np.float32)
        map_y = np.full(us.size, -10.0, np.float32)
        map_x[finite] = pix[0] / pix[2] + shift_px
        map_y[finite] = pix[1] / pix[2]
        map_x, map_y = map_x.reshape(height, width), map_y.reshape(height, width)
        warped = cv2.remap(img_b, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        # Compare where view 1 sees the same plane (not occluded), away from plane boundaries.
        seen = cv2.remap(plane_b.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        valid = (warped >= 0) & (seen == plane_a)
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert valid.mean() > 0.5
        return float(np.corrcoef(warped[valid], img_a[valid])[0, 1])

    exact = correlation(0.0)
    assert exact > 0.98  # only sensor noise, brightness change and resampling differ
    assert exact > correlation(0.5) + 0.01
    assert exact > correlation(1.0) + 0.05  # a one-pixel error is clearly worse


@pytest.mark.slow
def test_determinism(tmp_path: Path) -> None:
    def render(folder: str, seed: int) -> dict[str, bytes]:
        out = tmp_path / folder
        synth.make_scene(out, n_images=3, seed=seed, size=(160, 120))
        return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    first = render("one", 0)
    assert len(first) == 3 + 1 + 3  # images, scene.json, three CSVs
    assert render("two", 0) == first
    synth.make_scene(tmp_path / "one", n_images=3, seed=0, size=(160, 120))  # rerun over existing output
    assert render("one", 0) == first
    other = render("three", 1)
    assert other.keys() == first.keys()
    assert all(other[k] != first[k] for k in first if k.endswith(".png"))


@pytest.mark.slow
def test_scene_is_fully_reconstructable(scene12: synth.SynthScene, tmp_path: Path) -> None:
    models = _reconstruct(scene12, tmp_path)
    assert models, "incremental mapping returned no model"
    best = max(models.values(), key=lambda rec: rec.num_reg_images())
    assert best.num_reg_images() == len(scene12.names)
    poses = {im.name: im.cam_from_world() for im in best.images.values()}
    errors = [
        _relative_rotation_deg(poses[a].rotation.matrix(), poses[b].rotation.matrix(), scene12.R[a], scene12.R[b])
        for i, a in enumerate(scene12.names)
        for b in scene12.names[i + 1 :]
    ]
    assert max(errors) < 1.0


@pytest.mark.slow
def test_covisible_pairs(tmp_path: Path) -> None:
    scene = synth.make_scene(tmp_path, n_images=24, size=(320, 240))
    overlap = {(a, b): c for a, b, c in synth.covisible_pairs(scene, min_overlap=0.0)}
    names = scene.names
    assert len(overlap) == 24 * 23 // 2  # min_overlap=0 keeps every pair, each once with a < b
    adjacent = [overlap[(names[i], names[i + 1])] for i in range(23)]
    assert min(adjacent) > 0.5
    # 24 views 10 degrees apart span 230 degrees: views 18 apart face each other across the tower.
    opposite = [overlap[(names[i], names[i + 18])] for i in range(6)]
    assert max(opposite) < 0.05
    kept = synth.covisible_pairs(scene, min_overlap=0.3)
    assert kept and all(c >= 0.3 for _, _, c in kept) and len(kept) < len(overlap)


# ----------------------------------------------------------------------------------------------
# Harder variants (texture, in-plane rotation, intrinsics groups, wide baseline, full ring)


@pytest.fixture(scope="module")
def plain320(tmp_path_factory: pytest.TempPathFactory) -> synth.SynthScene:
    """Three upright views at 320x240, the reference of the harder variants (same seed)."""
    return synth.make_scene(tmp_path_factory.mktemp("plain320"), n_images=3, size=(320, 240))


def _gradient_energy(path: Path, plane_id: np.ndarray) -> float:
    """Mean squared Sobel gradient of the grey image over surface pixels away from plane edges."""
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    gx, gy = cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1)
    edges = cv2.dilate(cv2.Canny(plane_id.astype(np.uint8) + 1, 0, 0), np.ones((5, 5), np.uint8)) > 0
    inside = (plane_id >= 0) & ~edges
    assert inside.mean() > 0.5
    return float(np.mean((gx**2 + gy**2)[inside]))


@pytest.mark.slow
def test_low_texture_has_little_gradient_energy(plain320: synth.SynthScene, tmp_path: Path) -> None:
    low = synth.make_scene(tmp_path, n_images=3, size=(320, 240), texture="low")
    for name in ("0000.png", "0002.png"):
        np.testing.assert_array_equal(low.R[name], plain320.R[name])  # same geometry, only the texture changes
        _, plane_id = synth.render_depth(low, name)
        normal = _gradient_energy(plain320.image_paths[name], plane_id)
        faint = _gradient_energy(low.image_paths[name], plane_id)
        assert faint < 0.1 * normal
    gray = cv2.imread(str(low.image_paths["0000.png"]), cv2.IMREAD_GRAYSCALE)
    assert len(cv2.SIFT_create().detect(gray)) < 200  # the normal texture gives more than 1000
    with pytest.raises(ValueError, match="texture"):
        synth.make_scene(tmp_path, n_images=2, size=(64, 48), texture="none")


@pytest.mark.slow
def test_rotated_views_are_rot90_of_upright_views_with_rolled_poses(plain320: synth.SynthScene,
                                                                      tmp_path: Path) -> None:
    rotations = {"0000.png": 90, "0001.png": 180, "0002.png": 270}
    rotated = synth.make_scene(tmp_path, n_images=3, size=(320, 240), rotate_views={0: 90, 1: 180, 2: 270})
    assert rotated.rotation_deg == rotations
    quarter = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera axes under one np.rot90
    for name, degrees in rotations.items():
        turns = degrees // 90
        upright = cv2.imread(str(plain320.image_paths[name])).astype(np.int16)
        image = cv2.imread(str(rotated.image_paths[name])).astype(np.int16)
        assert image.shape == np.rot90(upright, turns).shape
        diff = np.abs(image - np.rot90(upright, turns))
        assert diff.max() <= 2 and diff.mean() < 0.01  # rendered from the rolled camera, not rotated afterwards
        # The pose is the upright one rolled about the optical axis: same centre, R differs by the roll.
        roll = np.linalg.matrix_power(quarter, turns)
        np.testing.assert_allclose(rotated.R[name], roll @ plain320.R[name], atol=1e-15)
        np.testing.assert_allclose(rotated.centre(name), plain320.centre(name), atol=1e-12)
        angle = np.degrees(np.arccos(np.clip((np.trace(rotated.R[name] @ plain320.R[name].T) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(degrees if degrees <= 180 else 360 - degrees)
    # Calibration follows the portrait views: swapped size and principal point, same focal length.
    gt = _labels(rotated)
    _, calib = _read_csv(rotated.calibration_csv)
    sizes = {Path(r["image_path"]).name: (int(r["width"]), int(r["height"])) for r in calib}
    assert sizes == {"0000.png": (240, 320), "0001.png": (320, 240), "0002.png": (240, 320)}
    assert (gt["0000.png"][0][0, 2], gt["0000.png"][0][1, 2]) == (119.5, 159.5)
    assert gt["0000.png"][0][0, 0] == plain320.K["0000.png"][0, 0]
    loaded = synth.load_scene(rotated.root)
    assert loaded.sizes == rotated.sizes and loaded.rotation_deg == rotations
    overlap = {(a, b): c for a, b, c in synth.covisible_pairs(loaded, min_overlap=0.0)}
    upright_overlap = {(a, b): c for a, b, c in synth.covisible_pairs(plain320, min_overlap=0.0)}
    for pair, value in upright_overlap.items():
        assert overlap[pair] == pytest.approx(value, abs=0.05)
    # A fraction picks that share of the views (seeded) and leaves the others upright.
    some = synth.geometry.choose_rotations(0.5, 8, np.random.default_rng(0))
    assert len(some) == 4 and set(some.values()) <= {90, 180, 270}
    assert synth.geometry.choose_rotations(0.5, 8, np.random.default_rng(0)) == some


@pytest.mark.slow
def test_two_intrinsics_groups_from_the_command_line(tmp_path: Path) -> None:
    assert pipeline_main(["synth", "--out", str(tmp_path), "--images", "4", "--size", "96x64", "--cameras", "2"]) == 0
    _, calib = _read_csv(tmp_path / "train" / "calibration.csv")
    K = [_floats(r["calibration_matrix"]).reshape(3, 3) for r in calib]
    focals = [k[0, 0] for k in K]
    assert focals[0] == focals[2] and focals[1] == focals[3]  # view i in group i % 2
    assert focals[1] == pytest.approx(0.7 * focals[0])
    assert len({round(f, 9) for f in focals}) == 2
    assert all(k[1, 1] == k[0, 0] and (k[0, 2], k[1, 2]) == (47.5, 31.5) for k in K)


def _azimuth_steps(scene_or_views: list[np.ndarray]) -> np.ndarray:
    azimuths = np.degrees([np.arctan2(c[1], c[0]) for c in scene_or_views])
    return (np.diff(azimuths) + 180) % 360 - 180


@pytest.mark.slow
def test_wide_baseline_arc(tmp_path: Path) -> None:
    assert pipeline_main(["synth", "--out", str(tmp_path), "--images", "5", "--size", "96x64", "--wide-baseline"]) == 0
    scene = synth.load_scene(tmp_path)
    steps = _azimuth_steps([scene.centre(n) for n in scene.names])
    assert np.all(np.abs(steps) > 25 * 0.65) and np.all(np.abs(steps) < 25 * 1.35)
    assert abs(np.mean(steps)) == pytest.approx(25, abs=3)
    for wide, step in ((False, 10.0), (30.0, 30.0)):
        _, views = synth.geometry.design_scene((0,), 6, (96, 64), wide_baseline=wide)
        steps = _azimuth_steps([-v.R.T @ v.t for v in views])
        assert abs(np.mean(steps)) == pytest.approx(step, rel=0.12)


@pytest.mark.slow
def test_gap_between_the_two_halves_of_the_arc(tmp_path: Path) -> None:
    assert pipeline_main(["synth", "--out", str(tmp_path), "--images", "6", "--size", "96x64", "--gap", "60"]) == 0
    scene = synth.load_scene(tmp_path)
    steps = np.abs(_azimuth_steps([scene.centre(n) for n in scene.names]))
    assert steps[2] == pytest.approx(70, abs=4)  # views 2 -> 3: the 10 degree step plus the gap
    assert np.all(np.abs(np.delete(steps, 2) - 10) < 4)
    _, plain = synth.geometry.design_scene((0,), 6, (96, 64))
    _, gapped = synth.geometry.design_scene((0,), 6, (96, 64), gap_deg=0.0)
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) for a, b in zip(plain, gapped))  # no gap: unchanged
    with pytest.raises(ValueError, match="gap"):
        synth.geometry.design_scene((0,), 48, (96, 64), gap_deg=20.0)  # a full ring has no halves


@pytest.mark.slow
def test_off_centre_principal_point_and_narrow_field_from_the_command_line(tmp_path: Path) -> None:
    assert pipeline_main(["synth", "--out", str(tmp_path), "--images", "4", "--size", "96x64",
                          "--principal-offset", "0.05,-0.1", "--focal-scale", "2"]) == 0
    scene = synth.load_scene(tmp_path)
    _, plain = synth.geometry.design_scene((0,), 4, (96, 64))
    for name, view in zip(scene.names, plain):
        K = scene.K[name]
        assert K[0, 2] == pytest.approx(47.5 + 4.8) and K[1, 2] == pytest.approx(31.5 - 6.4)
        assert K[0, 0] == pytest.approx(2 * view.K[0, 0]) and K[1, 1] == pytest.approx(2 * view.K[1, 1])
        assert np.array_equal(scene.R[name], view.R)  # same poses: only the intrinsics change
    with pytest.raises(ValueError, match="principal_offset"):
        synth.geometry.design_scene((0,), 4, (96, 64), principal_offset=(0.5, 0.0))
    with pytest.raises(ValueError, match="focal_scale"):
        synth.geometry.design_scene((0,), 4, (96, 64), focal_scale=0.0)
    with pytest.raises(SystemExit):
        pipeline_main(["synth", "--out", str(tmp_path / "x"), "--imc2025", "--principal-offset", "0.1,0"])


def test_many_views_cover_a_full_ring() -> None:
    _, views = synth.geometry.design_scene((0,), 48, (640, 480))
    steps = _azimuth_steps([-v.R.T @ v.t for v in views])
    assert np.all(np.abs(steps - np.mean(steps)) < 0.35 * 7.5)
    assert abs(np.sum(steps)) == pytest.approx(360 - 7.5, abs=5)  # 48 steps of 7.5 degrees close the ring


# ----------------------------------------------------------------------------------------------
# IMC2025 dataset


@pytest.mark.slow
def test_imc2025_dataset(tmp_path: Path) -> None:
    options = {"n_scenes": 2, "n_distractors": 3, "images_per_scene": 4, "size": (160, 120), "seed": 3}
    data = synth.make_imc2025(tmp_path / "one", sample_submission=True, **options)
    folder = tmp_path / "one" / "train" / "synthetic"
    assert data.image_dir == folder
    entries = sorted(folder.iterdir())
    assert all(p.is_file() for p in entries)  # flat: no scene folders
    names = [p.name for p in entries]
    assert len(names) == 2 * 4 + 3
    assert all(re.fullmatch(r"[0-9a-f]{16}\.png", n) for n in names)  # nothing about the scene in the name
    assert cv2.imread(str(entries[0])).shape == (120, 160, 3)

    columns, labels = _read_csv(tmp_path / "one" / "train" / "train_labels.csv")
    assert columns == ["dataset", "scene", "image", "rotation_matrix", "translation_vector"]
    assert sorted(r["image"] for r in labels) == names  # every image exactly once
    by_scene: dict[str, list[str]] = {}
    for row in labels:
        by_scene.setdefault(row["scene"], []).append(row["image"])
    assert {k: len(v) for k, v in by_scene.items()} == {"outliers": 3, "scene0": 4, "scene1": 4}
    assert sorted(by_scene["outliers"]) == sorted(data.outliers)
    assert data.labels == {r["image"]: r["scene"] for r in labels}
    for row in labels:
        if row["scene"] != "outliers":
            R, t = _floats(row["rotation_matrix"]).reshape(3, 3), _floats(row["translation_vector"])
            np.testing.assert_array_equal(R, data.scenes[row["scene"]].R[row["image"]])
            np.testing.assert_array_equal(t, data.scenes[row["scene"]].t[row["image"]])
    columns, thresholds = _read_csv(tmp_path / "one" / "train" / "train_thresholds.csv")
    assert columns == ["dataset", "scene", "thresholds"]
    assert [r["scene"] for r in thresholds] == ["scene0", "scene1"]
    for row in thresholds:
        radius = data.scenes[row["scene"]].rig_radius
        np.testing.assert_allclose(_floats(row["thresholds"]), radius * np.array([0.0025, 0.005, 0.01, 0.02, 0.05, 0.1]),
                                   rtol=1e-5)
    columns, sample = _read_csv(tmp_path / "one" / "sample_submission.csv")
    assert columns == ["image_id", "dataset", "scene", "image", "rotation_matrix", "translation_vector"]
    assert sorted(r["image"] for r in sample) == names and {r["scene"] for r in sample} == {"cluster0"}
    # Different scenes do not share textures: their images differ everywhere on the surfaces.
    first = [cv2.imread(str(folder / data.scenes[s].names[0])).astype(np.int16) for s in ("scene0", "scene1")]
    assert np.mean(np.abs(first[0] - first[1])) > 20

    # The project's evaluator reads the files; the labels themselves score 1.
    scores = tmp_path / "scores.json"
    train = tmp_path / "one" / "train"
    assert pipeline_main(["evaluate", "--labels", str(train / "train_labels.csv"), "--thresholds",
                          str(train / "train_thresholds.csv"), "--submission", str(train / "train_labels.csv"),
                          "--metric", "imc2025", "--json", str(scores)]) == 0
    assert json.loads(scores.read_text())["mean"] == pytest.approx(1.0)

    # Deterministic: the command line with the same options writes byte-identical files.
    assert pipeline_main(["synth", "--imc2025", "--out", str(tmp_path / "two"), "--scenes", "2", "--distractors", "3",
                          "--images", "4", "--size", "160x120", "--seed", "3", "--sample-submission"]) == 0

    def files(root: Path) -> dict[str, bytes]:  # the command line also marks the folder as written by synth
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != MARKER}

    assert files(tmp_path / "two") == files(tmp_path / "one")
    other = synth.make_imc2025(tmp_path / "three", **{**options, "seed": 4})
    assert not set(other.labels) & set(names)


def test_turntable_scene_is_dark_lit_from_the_camera_and_reloads(tmp_path: Path) -> None:
    from pipeline.synth import load_scene, make_scene

    scene = make_scene(tmp_path / "a", n_images=4, seed=0, size=(160, 120), layout="turntable", scene="tt")
    again = make_scene(tmp_path / "b", n_images=4, seed=0, size=(160, 120), layout="turntable", scene="tt")
    images = [cv2.imread(str(scene.image_dir / n), cv2.IMREAD_GRAYSCALE) for n in scene.names]
    for name, image in zip(scene.names, images):
        assert (scene.image_dir / name).read_bytes() == (again.image_dir / name).read_bytes()  # deterministic
        assert 0.2 < float((image < 30).mean()) < 0.9  # a dark background around the object
    styles = {p.style for p in scene.planes}
    assert styles == {"plaster", "repetitive"} and any(p.specular > 0 for p in scene.planes)
    loaded = load_scene(tmp_path / "a")
    assert [(p.name, p.style, p.specular) for p in loaded.planes] == [(p.name, p.style, p.specular) for p in scene.planes]
    # the views are spread around the ring
    centres = [scene.centre(n) for n in scene.names]
    assert min(np.linalg.norm(c - centres[0]) for c in centres[1:]) > 1.0
    with pytest.raises(ValueError, match="turntable layout takes"):
        make_scene(tmp_path / "c", n_images=3, layout="turntable", cameras=2)


def test_hard_turntable_look_is_darker_shadowed_and_deterministic(tmp_path: Path) -> None:
    """The hard look (what real plaster captures add): a darker object than the plain turntable's, from the
    same geometry; byte-identical on a rerun; only for the turntable layout."""
    from pipeline.synth import make_scene

    plain = make_scene(tmp_path / "plain", n_images=3, seed=1, size=(160, 120), layout="turntable", scene="tt")
    hard = make_scene(tmp_path / "hard", n_images=3, seed=1, size=(160, 120), layout="turntable", scene="tt",
                      look="hard")
    again = make_scene(tmp_path / "again", n_images=3, seed=1, size=(160, 120), layout="turntable", scene="tt",
                       look="hard")
    for name in hard.names:
        assert (hard.image_dir / name).read_bytes() == (again.image_dir / name).read_bytes()
        p = cv2.imread(str(plain.image_dir / name), cv2.IMREAD_GRAYSCALE).astype(float)
        h = cv2.imread(str(hard.image_dir / name), cv2.IMREAD_GRAYSCALE).astype(float)
        on_object = p > 40  # the plain render's object pixels (the background is ~12 in both)
        assert on_object.mean() > 0.05
        assert h[on_object].mean() < 0.85 * p[on_object].mean()
        np.testing.assert_allclose(hard.R[name], plain.R[name])  # the same cameras
    with pytest.raises(ValueError, match="daylight look only"):
        make_scene(tmp_path / "arc", n_images=3, look="hard")


def test_a_plane_between_a_point_and_the_lamp_casts_a_shadow() -> None:
    from pipeline.synth.geometry import Plane
    from pipeline.synth.render import _shadowed

    ground = Plane("ground", np.array([-1.0, -1.0, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (2.0, 2.0), 0.01)
    roof = Plane("roof", np.array([-0.2, -0.2, 1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (0.4, 0.4), 0.01)
    points = np.array([[0.0, 0.0, 0.0], [0.9, 0.9, 0.0]])  # under the roof, and beside it
    up = np.array([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(_shadowed([ground, roof], 0, points, up), [True, False])
    np.testing.assert_array_equal(_shadowed([ground, roof], 0, points, -up), [False, False])  # lamp below: nothing between
