"""Principal-point refinement after mapping: refined where the model determines it, the centre kept
elsewhere (narrow field of view, too few images, per-image cameras), and shown end to end on a scene
rendered with an off-centre principal point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.config import load_config
from pipeline.io.models import load_models
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.sfm import principal_point
from pipeline.synth import make_scene
from pipeline.synth.geometry import look_at

SIZE = (960, 720)
TRUE_SHIFT = (21.0, -13.0)  # pixels from the centre


def _model(focal_factor: float, n_images: int = 10, per_image: bool = False, seed: int = 0,
           extra: tuple[float, int] | None = None) -> tuple[pycolmap.Reconstruction, dict[int, np.ndarray]]:
    """Cameras on an arc around a cloud of points, observations projected with an off-centre principal
    point plus 0.3 px noise; the model starts from the true poses and points with the principal point at
    the centre. ``extra`` adds a second shared camera (focal factor, images). Returns the model and the
    true principal point of each camera."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    rec = pycolmap.Reconstruction()
    truth: dict[int, np.ndarray] = {}
    groups = [(focal_factor, n_images)] + ([extra] if extra else [])
    xyz = rng.uniform([-2.0, -2.0, -1.0], [2.0, 2.0, 3.0], size=(1500, 3))
    image_id, observations = 0, {k: [] for k in range(len(xyz))}
    for g, (factor, count) in enumerate(groups):
        f = factor * max(w, h)
        for i in range(count):
            camera_id = image_id + 1 if per_image else g + 1
            if camera_id not in truth:
                rec.add_camera_with_trivial_rig(
                    pycolmap.Camera.create_from_model_name(camera_id, "SIMPLE_RADIAL", f, w, h))
                truth[camera_id] = np.array([w / 2 + TRUE_SHIFT[0], h / 2 + TRUE_SHIFT[1]])
            angle = np.radians(-40 + 80 * i / max(count - 1, 1) + 7 * g)
            distance = 8.0 * factor
            centre = np.array([distance * np.sin(angle), -distance * np.cos(angle), 1.0 + 0.5 * np.sin(3 * i)])
            R, t = look_at(centre, np.array([0.0, 0.0, 1.0]), np.radians(rng.uniform(-10, 10)))
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
            cam = pose.matrix() @ np.c_[xyz, np.ones(len(xyz))].T
            uv = (f * cam[:2] / cam[2]).T + truth[camera_id] + rng.normal(scale=0.3, size=(len(xyz), 2))
            inside = (cam[2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h)
            keep = np.flatnonzero(inside)
            image_id += 1
            rec.add_image_with_trivial_frame(
                pycolmap.Image(name=f"{image_id}.png", camera_id=camera_id, image_id=image_id,
                               keypoints=uv[keep]), pose)
            for idx, k in enumerate(keep):
                observations[int(k)].append((image_id, idx))
    for k, obs in observations.items():
        if len(obs) >= 2:
            track = pycolmap.Track()
            for iid, idx in obs:
                track.add_element(iid, idx)
            rec.add_point3D(xyz[k], track)
    return rec, truth


def _options() -> pycolmap.BundleAdjustmentOptions:
    opts = pycolmap.BundleAdjustmentOptions()
    opts.ceres.solver_options.num_threads = 1
    return opts


def _pp(camera: pycolmap.Camera) -> np.ndarray:
    return np.array([camera.principal_point_x, camera.principal_point_y])


def test_wide_angle_shared_camera_gets_its_principal_point() -> None:
    rec, truth = _model(focal_factor=1.1)
    refined, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3)
    assert [d.refined for d in decisions] == [True] and decisions[0].sigma < 0.005, decisions
    assert np.linalg.norm(_pp(refined.cameras[1]) - truth[1]) < 2.0, _pp(refined.cameras[1])
    assert np.allclose(_pp(rec.cameras[1]), [SIZE[0] / 2, SIZE[1] / 2])  # the input model is not changed


def test_narrow_field_of_view_keeps_the_centre() -> None:
    rec, _ = _model(focal_factor=5.0)
    kept, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3)
    assert [d.refined for d in decisions] == [False] and decisions[0].sigma > 0.005, decisions
    assert kept is rec and np.allclose(_pp(kept.cameras[1]), [SIZE[0] / 2, SIZE[1] / 2])
    # The same model with a gate wide enough refines it: the gate, not the BA, kept the centre.
    loose, decisions = principal_point.refine(rec, _options(), max_sigma=0.5, min_images=3)
    assert decisions[0].refined and not np.allclose(_pp(loose.cameras[1]), [SIZE[0] / 2, SIZE[1] / 2])


def test_a_large_model_is_decided_on_a_sub_model_and_adjusted_in_place() -> None:
    whole, _ = _model(focal_factor=1.1, n_images=14)
    reference, by_copy = principal_point.refine(whole, _options(), max_sigma=0.005, min_images=3)
    rec, truth = _model(focal_factor=1.1, n_images=14)
    refined, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3, trial_images=8)
    assert refined is rec and [d.refined for d in decisions] == [True], decisions
    # fewer images determine the principal point less well: the sub-model's check is the stricter one
    assert decisions[0].sigma > by_copy[0].sigma
    # the whole model's adjustment is the one the copy got: the same principal point and poses
    assert np.allclose(_pp(refined.cameras[1]), _pp(reference.cameras[1]), atol=1e-6)
    assert np.linalg.norm(_pp(refined.cameras[1]) - truth[1]) < 2.0
    pose, ref_pose = refined.images[5].cam_from_world(), reference.images[5].cam_from_world()
    assert np.allclose(pose.matrix(), ref_pose.matrix(), atol=1e-6)


def test_the_sub_model_holds_the_nearest_images_and_the_points_they_share() -> None:
    rec, _ = _model(focal_factor=1.1, n_images=14)
    chosen = principal_point._nearest(rec, 1, 5)
    seed = max(rec.reg_image_ids(), key=lambda i: rec.images[i].num_points3D)
    assert seed in chosen and len(chosen) == 5
    gaps = sorted(np.linalg.norm(rec.images[i].projection_center() - rec.images[seed].projection_center())
                  for i in rec.reg_image_ids())
    assert max(np.linalg.norm(rec.images[i].projection_center() - rec.images[seed].projection_center())
               for i in chosen) == pytest.approx(gaps[4])
    sub = principal_point.sub_model(rec, set(chosen))
    assert sorted(sub.reg_image_ids()) == sorted(chosen)
    shared = [p for p in rec.points3D.values() if len({e.image_id for e in p.track.elements} & set(chosen)) >= 2]
    assert 0 < sub.num_points3D() == len(shared)
    assert sub.compute_num_observations() < rec.compute_num_observations()  # the tracks are cut
    assert np.allclose(sorted(tuple(p.xyz) for p in sub.points3D.values()), sorted(tuple(p.xyz) for p in shared))
    for point in sub.points3D.values():
        images = [e.image_id for e in point.track.elements]
        assert set(images) <= set(chosen) and len(set(images)) >= 2
    # keypoints and poses are those of the model
    assert np.allclose(sub.images[chosen[0]].points2D[3].xy, rec.images[chosen[0]].points2D[3].xy)
    assert np.allclose(sub.images[chosen[0]].cam_from_world().matrix(), rec.images[chosen[0]].cam_from_world().matrix())


def test_a_large_model_whose_principal_point_is_undetermined_is_left_alone() -> None:
    rec, _ = _model(focal_factor=5.0, n_images=14)
    poses = {i: rec.images[i].cam_from_world().matrix() for i in rec.reg_image_ids()}
    kept, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3, trial_images=8)
    assert kept is rec and [d.refined for d in decisions] == [False]
    assert np.allclose(_pp(kept.cameras[1]), [SIZE[0] / 2, SIZE[1] / 2])
    assert all(np.array_equal(kept.images[i].cam_from_world().matrix(), m) for i, m in poses.items())


def test_per_image_cameras_and_small_groups_are_not_touched() -> None:
    rec, _ = _model(focal_factor=1.1, per_image=True)
    assert principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3) == (rec, [])
    rec, _ = _model(focal_factor=1.1, n_images=2)
    assert principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3) == (rec, [])


@pytest.mark.slow
def test_only_the_determined_camera_of_two_is_refined() -> None:
    rec, truth = _model(focal_factor=1.1, extra=(5.0, 6))
    refined, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3)
    assert {d.camera_id: d.refined for d in decisions} == {1: True, 2: False}, decisions
    assert np.linalg.norm(_pp(refined.cameras[1]) - truth[1]) < 2.0
    assert np.allclose(_pp(refined.cameras[2]), [SIZE[0] / 2, SIZE[1] / 2])


def test_colmap_failures_keep_the_centre(monkeypatch: pytest.MonkeyPatch) -> None:
    rec, _ = _model(focal_factor=1.1)
    monkeypatch.setattr(pycolmap, "estimate_ba_covariance", lambda *args: None)  # no covariance: undetermined
    kept, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3)
    assert kept is rec and not decisions[0].refined and np.isnan(decisions[0].sigma)

    def failing(*args):
        raise RuntimeError("Ceres failed")

    monkeypatch.setattr(pycolmap, "create_default_ceres_bundle_adjuster", failing)
    kept, decisions = principal_point.refine(rec, _options(), max_sigma=0.005, min_images=3)
    assert kept is rec and [d.refined for d in decisions] == [False]


@pytest.mark.slow
def test_off_centre_scene_is_reconstructed_with_its_principal_point(tmp_path: Path) -> None:
    # Rendered with the principal point 3% / 2% of the image off the centre; SIFT at full size.
    scene = make_scene(tmp_path / "data", n_images=12, seed=3, size=(640, 480), principal_offset=(0.03, -0.02))
    labels, thresholds = tmp_path / "data/train/train_labels.csv", tmp_path / "data/train/train_thresholds.csv"
    true_pp = scene.K[scene.names[0]][:2, 2] + 0.5  # COLMAP's pixel centres are at +0.5
    scores, pps = {}, {}
    for refine in ("false", "true"):
        out = tmp_path / f"{refine}.csv"
        mode = "where_determined" if refine == "true" else "centre"
        config = load_config(None, ["matcher.name=sift", f"mapping.principal_point.mode={mode}"])
        run(tmp_path / "data", out, config, tmp_path / "work")
        scores[refine] = evaluate(labels, thresholds, out, metric="imc2023")["mean"]
        cameras = load_models(tmp_path / "work/synthetic/box-scene/sparse")[0].cameras
        assert len(cameras) == 1
        pps[refine] = _pp(next(iter(cameras.values())))
    assert np.allclose(pps["false"], [320.0, 240.0])
    assert np.linalg.norm(pps["true"] - true_pp) < 2.0, (pps, true_pp)
    assert scores["true"] >= 0.95 and scores["true"] > scores["false"] + 0.1, scores
