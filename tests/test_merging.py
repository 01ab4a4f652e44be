"""Model merging parts on exact data: the similarity fit, its robust version, 3D-3D correspondences."""

from __future__ import annotations

import numpy as np
import pycolmap

from pipeline.sfm.geometry import fit_sim3, ransac_sim3
from pipeline.sfm.merging import _combined, correspondences


def _random_sim3(rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    return float(rng.uniform(0.2, 5.0)), R, rng.normal(size=3) * 3


def test_fit_sim3_recovers_an_exact_similarity() -> None:
    rng = np.random.default_rng(0)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(20, 3))
    s2, R2, t2 = fit_sim3(src, s * src @ R.T + t)
    assert abs(s2 - s) < 1e-9 and np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-9)
    assert np.linalg.det(R2) > 0


def test_ransac_sim3_ignores_outliers_with_a_relative_threshold() -> None:
    rng = np.random.default_rng(1)
    s, R, t = _random_sim3(rng)
    src = rng.normal(size=(60, 3)) * 10
    dst = s * src @ R.T + t
    bad = rng.choice(60, 25, replace=False)
    dst[bad] += rng.normal(size=(25, 3)) * 5 * s
    depth_src, depth_dst = np.full(60, 10.0), np.full(60, 10.0 * s)
    sim, inliers = ransac_sim3(src, dst, depth_src, depth_dst, 0.01, seed=0)
    assert sim is not None
    assert inliers.sum() == 35 and not inliers[bad].any()
    assert abs(sim[0] - s) < 1e-6 * s and np.allclose(sim[1], R, atol=1e-6)
    again = ransac_sim3(src, dst, depth_src, depth_dst, 0.01, seed=0)
    assert np.array_equal(again[1], inliers) and np.allclose(again[0][2], sim[2])  # deterministic
    assert ransac_sim3(src[:2], dst[:2], depth_src[:2], depth_dst[:2], 0.01)[0] is None  # too few points


def test_ransac_sim3_rejects_a_transform_that_collapses_the_points() -> None:
    rng = np.random.default_rng(3)
    src, dst = rng.normal(size=(80, 3)), rng.normal(size=(80, 3)) * 0.05  # unrelated; dst in a small ball
    depth = np.full(80, 5.0)
    # One way only, s -> 0 maps all of src into that ball: "inliers" everywhere. Both ways, none.
    sim, inliers = ransac_sim3(src, dst, depth, depth, 0.05, seed=0)
    assert inliers.sum() < 10


def _model(image_ids: list[int], points: dict[int, tuple[np.ndarray, list[tuple[int, int]]]],
           this_from_world: tuple[float, np.ndarray, np.ndarray]) -> pycolmap.Reconstruction:
    """A model of cameras at (image_id, 0, 0) with the world's axes, and ``points`` (world xyz and
    observations (image_id, point2D_idx)), all expressed in the frame x_this = s R x_world + t."""
    s, R, t = this_from_world
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100.0, 64, 48))
    for iid in image_ids:
        centre = np.array([float(iid), 0.0, 0.0])
        # s x_cam = s (x_world - centre) = R^T (x_this - t) - s centre (camera coordinates scaled by s)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ t - s * centre)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{iid}.png", camera_id=1, image_id=iid, keypoints=np.zeros((10, 2))), pose)
    for xyz, obs in points.values():
        track = pycolmap.Track()
        for iid, idx in obs:
            track.add_element(iid, idx)
        rec.add_point3D(s * R @ xyz + t, track)
    return rec


def test_correspondences_through_shared_images_and_matches_align_the_models() -> None:
    rng = np.random.default_rng(2)
    xyz = {k: rng.normal(size=3) + [0, 0, 6] for k in range(10)}
    # Target: images 1, 2; points 0-5 and 8, 9. Other (moved by a random similarity): images 2
    # (shared), 3, 4; points 0-5 seen by the shared image 2, points 7 and 8 by images 3 and 4 only.
    target = _model([1, 2], {k: (xyz[k], [(1, k), (2, k)]) for k in (0, 1, 2, 3, 4, 5, 8, 9)},
                    (1.0, np.eye(3), np.zeros(3)))
    other_from_world = _random_sim3(rng)
    other = _model([2, 3, 4], {k: (xyz[k], [(2, k), (3, k)]) for k in range(6)}
                   | {k: (xyz[k], [(3, k), (4, k)]) for k in (7, 8)}, other_from_world)
    # Verified matches between image 1 (target only) and image 4 (other only): keypoint 8 <-> 8 is
    # point 8 in both (right); keypoint 9 <-> 7 joins two different points (wrong); keypoint 6 of
    # image 1 has no point (ignored).
    pairs = [(1, 4, np.array([[8, 8], [9, 7], [6, 8]]))]
    src, dst, depth_src, depth_dst = correspondences(target, other, pairs)
    assert len(src) == 8 and np.all(depth_dst > 0)  # 6 through the shared image, 2 through the matches
    s, _, _ = other_from_world
    # Sorted by target point: 0-5 through shared image 2 (same camera, so the same depth in the other
    # model's units), then 8 and 9 through the matches (seen from images 1 and 4).
    np.testing.assert_allclose(depth_src[:6], s * depth_dst[:6])
    est, inliers = ransac_sim3(src, dst, depth_src, depth_dst, 0.01, seed=0)
    assert est is not None and inliers.sum() == 7
    assert abs(est[0] - 1 / s) < 1e-6 / s
    merged = _combined(target, other, est)
    assert merged.num_reg_images() == 4 and merged.num_points3D() == 0
    for iid in (1, 2, 3, 4):  # every camera back at its true centre, in the target (= world) frame
        np.testing.assert_allclose(merged.images[iid].projection_center(), [iid, 0, 0], atol=1e-6)
