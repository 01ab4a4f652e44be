"""Tests of the IMC 2022-2025 metrics and the two-view AUCs, on small synthetic data."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.metrics import imc2022, imc2023, imc2024, imc2025, twoview
from pipeline.metrics.rotations import (
    camera_centres,
    pose_problems,
    quaternion_from_matrix,
    rotation_error_deg,
)
from pipeline.metrics.tables import read_pairs

TH_Q = np.linspace(1, 10, 10)
TH_T = np.geomspace(0.05, 0.5, 10)
TH_C = np.array([0.025, 0.05, 0.1, 0.2, 0.5, 1.0])


def rot(rotvec) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (radians)."""
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64))[0]


def random_scene(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n world-to-camera poses with centres spread over a few metres."""
    rng = np.random.default_rng(seed)
    R = np.stack([rot(rng.normal(size=3)) for _ in range(n)])
    centres = rng.normal(size=(n, 3)) * 2.0
    t = -np.einsum("nij,nj->ni", R, centres)
    return R, t


def skew(v) -> np.ndarray:
    """Cross-product matrix [v]x."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a homography to points (N, 2)."""
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def transform_world(R: np.ndarray, t: np.ndarray, S: np.ndarray, s: float, T: np.ndarray):
    """Poses of the same cameras in the world x' = s S x + T (scene scaled by s)."""
    R2 = R @ S.T
    t2 = s * t - np.einsum("nij,j->ni", R2, T)
    return R2, t2


def test_quaternion_and_rotation_error():
    q = quaternion_from_matrix(rot([0, 0, np.radians(30)]))
    assert q[0] > 0 and np.isclose(np.linalg.norm(q), 1)
    assert np.degrees(2 * np.arccos(q[0])) == pytest.approx(30)
    err = rotation_error_deg(quaternion_from_matrix(np.eye(3)), quaternion_from_matrix(rot([0.1, 0.2, -0.3])))
    assert err == pytest.approx(np.degrees(np.linalg.norm([0.1, 0.2, -0.3])), abs=1e-6)


# ---------------------------------------------------------------- IMC 2022
K1 = np.array([[800.0, 0, 320], [0, 810, 240], [0, 0, 1]])
K2 = np.array([[700.0, 0, 300], [0, 690, 250], [0, 0, 1]])


def test_imc2022_true_fundamental_is_perfect():
    R, t = random_scene(6, seed=1)
    errs = [imc2022.evaluate_fundamental(imc2022.fundamental_from_poses(K1, R[i], t[i], K2, R[j], t[j]),
                                         K1, R[i], t[i], K2, R[j], t[j]) for i in range(6) for j in range(i)]
    err_q, err_t = np.array(errs).T
    assert err_q.max() < 1e-3 and err_t.max() < 1e-6
    assert imc2022.mean_average_accuracy(err_q, err_t) == 1.0


def test_imc2022_known_errors():
    R, t = random_scene(2, seed=2)
    dR = R[1] @ R[0].T
    dT = t[1] - dR @ t[0]
    # rotation off by exactly 3 deg, translation exact: passes the rotation thresholds 4..10 (strict <)
    F = np.linalg.inv(K2).T @ skew(dT) @ rot([0, 0, np.radians(3)]) @ dR @ np.linalg.inv(K1)
    err_q, err_t = imc2022.evaluate_fundamental(F, K1, R[0], t[0], K2, R[1], t[1])
    assert err_q == pytest.approx(3.0, abs=1e-5) and err_t < 1e-6
    assert imc2022.mean_average_accuracy([err_q], [err_t]) == pytest.approx(0.7)
    # translation direction off by 90 deg: err_t = sqrt(2) |dT| * scale
    perp = np.cross(dT, [1.0, 0, 0])
    F = np.linalg.inv(K2).T @ skew(perp) @ dR @ np.linalg.inv(K1)
    scale = 2.0 / np.linalg.norm(dT)  # GT baseline of 2 m
    err_q, err_t = imc2022.evaluate_fundamental(F, K1, R[0], t[0], K2, R[1], t[1], scale=scale)
    assert err_t == pytest.approx(2 * np.sqrt(2))
    # only the translation thresholds 3.50 and 5.0 m lie above 2.83 m
    assert imc2022.mean_average_accuracy([err_q], [err_t]) == pytest.approx(0.2)


# ---------------------------------------------------------------- IMC 2023
def test_imc2023_self_and_world_invariance():
    R, t = random_scene(8, seed=3)
    assert imc2023.score_scene(R, t, R, t, TH_Q, TH_T) == 1.0
    rng = np.random.default_rng(4)
    noisy_R = np.stack([rot(rng.normal(size=3) * 0.06) @ r for r in R])
    noisy_t = t + rng.normal(size=t.shape) * 0.1
    base = imc2023.score_scene(R, t, noisy_R, noisy_t, TH_Q, TH_T)
    assert 0.05 < base < 0.95
    R2, t2 = transform_world(noisy_R, noisy_t, rot([0.4, -1.2, 2.0]), 3.7, np.array([5.0, -2.0, 1.0]))
    assert imc2023.score_scene(R, t, R2, t2, TH_Q, TH_T) == pytest.approx(base, abs=1e-12)


def test_imc2023_random_poses_score_near_zero():
    R, t = random_scene(12, seed=5)
    Rr, tr = random_scene(12, seed=6)
    assert imc2023.score_scene(R, t, Rr, tr, TH_Q, TH_T) < 0.03


def test_imc2023_one_camera_rotated_4_5_deg_about_its_optical_axis():
    R, t = random_scene(3, seed=7)
    Rz = rot([0, 0, np.radians(4.5)])
    pred_R, pred_t = R.copy(), t.copy()
    pred_R[0], pred_t[0] = Rz @ R[0], Rz @ t[0]  # same centre, rolled by 4.5 deg
    err_q, err_t = imc2023.pairwise_errors(R, t, pred_R, pred_t)
    np.testing.assert_allclose(err_q, [4.5, 4.5, 0.0], atol=1e-5)
    assert err_t.max() < 1e-9
    # pairs (0,1), (0,2) fail the thresholds 1..4 deg and pass 5..10: (4 * 1/3 + 6 * 1) / 10
    assert imc2023.score_scene(R, t, pred_R, pred_t, TH_Q, TH_T) == pytest.approx(22 / 30)


def test_imc2023_thresholds_are_inclusive():
    assert imc2023.mean_average_accuracy([2.0], [0.1], [1.0, 2.0], [0.1, 0.1]) == 0.5


def test_imc2023_unregistered_cameras_fail_all_their_pairs():
    R, t = random_scene(5, seed=17)
    pred_R, pred_t = R.copy(), t.copy()
    pred_R[1] = np.nan  # would make the eigen-decomposition fail
    pred_t[3] = np.inf
    err_q, err_t = imc2023.pairwise_errors(R, t, pred_R, pred_t)
    i, j = np.triu_indices(5, k=1)
    touched = np.isin(i, [1, 3]) | np.isin(j, [1, 3])
    assert np.all(np.isinf(err_q[touched]) & np.isinf(err_t[touched]))
    assert err_q[~touched].max() < 1e-5 and err_t[~touched].max() < 1e-9
    assert imc2023.score_scene(R, t, pred_R, pred_t, TH_Q, TH_T) == pytest.approx(3 / 10)
    registered = np.array([True, True, False, True, True])
    assert imc2023.score_scene(R, t, R, t, TH_Q, TH_T, registered=registered) == pytest.approx(6 / 10)


def test_pose_problems():
    R = np.stack([np.eye(3), rot([0.3, -0.2, 1.0]), np.diag([-1.0, 1, 1]), 2 * np.eye(3), np.eye(3),
                  np.eye(3) + 1e-5])
    t = np.zeros((6, 3))
    t[4, 0] = np.nan
    non_finite, not_rotation = pose_problems(R, t)
    assert non_finite.tolist() == [False, False, False, False, True, False]
    assert not_rotation.tolist() == [False, False, True, True, False, False]


# ---------------------------------------------------------------- IMC 2024
def test_imc2024_self_and_similarity_invariance():
    R, t = random_scene(10, seed=8)
    assert imc2024.score_scene(R, t, R, t, TH_C) == 1.0
    rng = np.random.default_rng(9)
    centres = camera_centres(R, t) + rng.normal(size=(10, 3)) * 0.06
    noisy_t = -np.einsum("nij,nj->ni", R, centres)
    base = imc2024.score_scene(R, t, R, noisy_t, TH_C)
    assert 0.1 < base < 0.95
    R2, t2 = transform_world(R, noisy_t, rot([1.0, 0.5, -2.5]), 0.37, np.array([-4.0, 8.0, 2.0]))
    assert imc2024.score_scene(R, t, R2, t2, TH_C) == pytest.approx(base)


def test_imc2024_random_poses_score_near_zero():
    R, t = random_scene(12, seed=10)
    Rr, tr = random_scene(12, seed=11)
    assert imc2024.score_scene(R, t, Rr, tr, TH_C) < 0.05


@pytest.mark.parametrize("dropped", [1, 3, 6])
def test_imc2024_missing_cameras_lower_the_score_exactly(dropped):
    m = 12
    R, t = random_scene(m, seed=12)
    pred_t = t.copy()
    pred_t[:dropped] = np.nan  # missing from the submission
    assert imc2024.score_scene(R, t, R, pred_t, TH_C) == pytest.approx((m - dropped - 3) / (m - 3))


def test_imc2024_one_absurdly_far_camera_is_just_unregistered():
    m = 9
    R, t = random_scene(m, seed=18)
    far = t.copy()
    far[2] = [1e300, -1e300, 1e300]
    nan = t.copy()
    nan[2] = np.nan
    assert imc2024.score_scene(R, t, R, far, TH_C) == imc2024.score_scene(R, t, R, nan, TH_C) == pytest.approx(
        (m - 1 - 3) / (m - 3))


def test_imc2024_one_displaced_camera():
    m = 10
    R, t = random_scene(m, seed=13)
    centres = camera_centres(R, t)
    centres[4] += np.array([0.0, 0.6, 0.8]) * 0.5  # 0.5 m off
    pred_t = -np.einsum("nij,nj->ni", R, centres)
    thresholds = [0.01, 0.02, 1.0, 2.0]
    # 1 cm and 2 cm register the m - 1 others only, 1 m and 2 m register all m
    expected = (2 * (m - 1 - 3) + 2 * (m - 3)) / (4 * (m - 3))
    assert imc2024.score_scene(R, t, R, pred_t, thresholds) == pytest.approx(expected)


def test_imc2024_mAA_on_cameras_counts():
    err = np.array([[0.01, 0.01], [0.03, 0.03], [0.01, 0.2], [0.5, 0.01], [0.0, 0.0]])
    # threshold 0.02: 3 below -> 0; threshold 0.1: 4 below -> 1; over K (n - 3) = 2 * 2
    assert imc2024.mAA_on_cameras(err, [0.02, 0.1], 5) == pytest.approx(0.25)
    assert imc2024.mAA_on_cameras(err, [0.02, 0.1], 5, skip_top_thresholds=1) == pytest.approx(0.5)


# ---------------------------------------------------------------- IMC 2025
def two_scene_dataset():
    """GT scene A (10 images), B (8) and 3 outlier images; thresholds for A and B."""
    RA, tA = random_scene(10, seed=14)
    RB, tB = random_scene(8, seed=15)
    scenes = ["A"] * 10 + ["B"] * 8 + ["outliers"] * 3
    centres = np.r_[camera_centres(RA, tA), camera_centres(RB, tB) + 100.0, np.full((3, 3), np.nan)]
    return scenes, centres, {"A": TH_C, "B": TH_C}


def test_imc2025_perfect_clustering_scores_one():
    scenes, centres, th = two_scene_dataset()
    result = imc2025.score_dataset(scenes, centres, scenes, centres, th)
    assert (result.score, result.maa, result.clusterness) == (1.0, 1.0, 1.0)


def test_imc2025_split_scene_scores_only_the_larger_piece():
    scenes, centres, _ = two_scene_dataset()
    scenes, centres = scenes[:10], centres[:10]
    user = ["c0"] * 7 + ["c1"] * 3
    result = imc2025.score_dataset(scenes, centres, user, centres, {"A": TH_C})
    assert result.scene_cluster == {"A": "c0"}
    assert result.clusterness == 1.0
    assert result.maa == pytest.approx((7 - 3) / (10 - 3))
    assert result.score == pytest.approx(8 / 11)


def test_imc2025_merged_scenes_lower_clusterness():
    scenes, centres, th = two_scene_dataset()
    user = ["c0"] * 18 + ["outliers"] * 3
    result = imc2025.score_dataset(scenes, centres, user, centres, th)
    assert result.clusterness == pytest.approx(18 / 36)
    assert result.maa == 1.0
    assert result.score == pytest.approx(2 / 3)


def test_imc2025_outliers_do_not_enter_clusterness():
    scenes, centres, th = two_scene_dataset()
    user = list(scenes)
    user[:2] = ["outliers"] * 2  # two images of A labelled outliers: recall drops, precision does not
    result = imc2025.score_dataset(scenes, centres, user, centres, th)
    assert result.clusterness == 1.0
    assert result.maa == pytest.approx((8 - 3 + 8 - 3) / (18 - 6))
    # GT outliers put in a real cluster do count against its precision
    user = list(scenes)
    user[18:] = ["A"] * 3
    result = imc2025.score_dataset(scenes, centres, user, centres, th)
    assert result.clusterness == pytest.approx(18 / 21)


def test_imc2025_maa_kept_when_a_scene_falls_on_the_outliers_column():
    scenes, centres, th = two_scene_dataset()
    user = ["A"] * 10 + ["outliers"] * 11  # B and the GT outliers all labelled outliers
    # outliers first in the file: B's best cluster (all overlaps 0) is the outliers column, of size 0
    result = imc2025.score_dataset(scenes, centres, user, centres, th, cluster_order=["outliers", "A"])
    numerator = 4 * (10 - 3)  # 6 thresholds, 2 skipped
    assert result.scene_cluster["B"] == "outliers"
    assert result.maa == pytest.approx(numerator / (4 * (10 + 0 - 2 * 3)))  # 1.75: the official value
    assert result.maa_kept == pytest.approx(numerator / (4 * (10 + 8 - 2 * 3)))
    assert result.clusterness == 1.0
    result = imc2025.score_dataset(scenes, centres, user, centres, th, cluster_order=["A", "outliers"])
    assert result.scene_cluster["B"] == "A"
    assert result.maa == result.maa_kept == pytest.approx(numerator / 48)


# ---------------------------------------------------------------- two-view
def test_error_auc_hand_computed():
    # one error of 2: area 2/2 (ramp to recall 1) + (t - 2)
    assert twoview.error_auc([2.0], [3, 5, 10]) == pytest.approx([2 / 3, 4 / 5, 9 / 10])
    # errors 1 and 4, t=5: trapezoids (0,0)-(1,.5): 0.25, (1,.5)-(4,1): 2.25, (4,1)-(5,1): 1
    assert twoview.error_auc([4.0, 1.0], [5])[0] == pytest.approx((0.25 + 2.25 + 1.0) / 5)
    assert twoview.error_auc([np.inf, np.inf], [5]) == [0.0]


def test_relative_pose_auc_from_exact_matches():
    rng = np.random.default_rng(16)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    errors = []
    for _ in range(4):
        R = rot(rng.normal(size=3) * 0.2)
        tvec = rng.normal(size=3)
        tvec /= np.linalg.norm(tvec)
        X = rng.uniform([-2, -2, 4], [2, 2, 8], size=(200, 3))
        x0 = X @ K.T
        x1 = (X @ R.T + tvec) @ K.T
        errors.append(twoview.pose_error_from_matches(x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:], K, K, R, tvec))
    assert max(errors) < 0.1
    assert twoview.pose_auc(errors)["auc@5"] > 0.99


def test_homography_auc_exact_and_offset():
    H = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, -10.0], [1e-4, 2e-4, 1.0]])
    grid = np.stack(np.meshgrid(np.linspace(0, 639, 12), np.linspace(0, 479, 9)), -1).reshape(-1, 2)
    exact = twoview.homography_error_from_matches(grid, warp_points(H, grid), H, 640, 480)
    assert exact < 1e-4
    assert twoview.homography_auc([exact]) == pytest.approx({"auc@3px": 1.0, "auc@5px": 1.0, "auc@10px": 1.0},
                                                            abs=1e-4)
    shift = np.array([[1.0, 0, 2.0], [0, 1, 0], [0, 0, 1]])  # every corner 2 px off
    off = twoview.homography_error_from_matches(grid, warp_points(shift @ H, grid), H, 640, 480)
    assert off == pytest.approx(2.0, abs=1e-4)
    assert list(twoview.homography_auc([off]).values()) == pytest.approx([2 / 3, 4 / 5, 9 / 10])


def test_shared_pairs_ground_truth_is_consistent(pairs_data):
    scannet = read_pairs(pairs_data / "scannet" / "pairs_gt.csv")
    assert scannet
    for pair in scannet:
        F = np.linalg.inv(pair["K1"]).T @ skew(pair["t_0to1"]) @ pair["R_0to1"] @ np.linalg.inv(pair["K0"])
        F /= np.linalg.norm(F)
        F_gt = pair["F_0to1"] / np.linalg.norm(pair["F_0to1"])
        assert min(np.abs(F - F_gt).max(), np.abs(F + F_gt).max()) < 1e-3
    homographies = read_pairs(pairs_data / "homography" / "pairs_gt.csv")
    assert all(p["H_0to1"].shape == (3, 3) for p in homographies)
    assert twoview.homography_corner_error(homographies[0]["H_0to1"], homographies[0]["H_0to1"], 800, 640) == 0.0
