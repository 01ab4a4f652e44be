"""More matches per pair: guided matching along epipolar lines, COLMAP's SIFT, a second working size and
covisible crops, and verification over several seeded MAGSAC draws. Each is checked against a reference
it must agree with: a brute-force search, or a pair whose true correspondence is an exact shift."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.matchers.guided import epipolar_distances, guided_matches
from pipeline.matchers.refine import RefinedFeatureMatcher, refined, shared_box
from pipeline.matchers.sift import SiftMatcher
from pipeline.sfm.geometry import estimate_fundamental
from pipeline.stages.verification import best_of_draws
from pipeline.synth import make_scene

SHIFT = (21, 13)  # image 1 is image 0's window moved by this (x, y): a point p of image 0 is at p - SHIFT


def sift_conf(**values: object) -> dict:
    conf = load_config(None, ["matcher.name=sift"])["matcher"]["sift"]
    return {**conf, "max_size": None, "device": "cpu", **values}


@pytest.fixture(scope="module")
def shifted_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, np.ndarray]:
    """Two 640x480 windows of one rendered view, the second moved by ``SHIFT``."""
    scene = make_scene(tmp_path_factory.mktemp("shift"), n_images=2, seed=3, size=(720, 540))
    big = cv2.imread(str(scene.image_dir / scene.names[0]), cv2.IMREAD_GRAYSCALE)
    dx, dy = SHIFT
    return big[:480, :640].copy(), big[dy:dy + 480, dx:dx + 640].copy()


def small_object(pair: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The pair with only a 240x180 window of the same surface left (the rest flat gray): a small object."""
    out = []
    for image, (dx, dy) in zip(pair, ((0, 0), SHIFT)):
        flat = np.full_like(image, 40)
        y0, x0 = 150 - dy, 200 - dx
        flat[y0:y0 + 180, x0:x0 + 240] = image[y0:y0 + 180, x0:x0 + 240]
        out.append(flat)
    return out[0], out[1]


def shift_errors(m: dict) -> np.ndarray:
    return np.linalg.norm(m["keypoints0"] - m["keypoints1"] - np.array(SHIFT, np.float32), axis=1)


def brute_force_guided(desc0, desc1, x0, x1, F, max_px, ratio, mutual):
    """Every distance, the epipolar band applied as a mask, then the ratio and mutual tests: the reference."""
    d1 = np.zeros((len(x0), len(x1)))
    d0 = np.zeros((len(x0), len(x1)))
    for i, p in enumerate(x0):
        for j, q in enumerate(x1):
            l1 = F @ np.r_[p, 1.0]
            l0 = F.T @ np.r_[q, 1.0]
            e = float(np.r_[q, 1.0] @ F @ np.r_[p, 1.0])
            d1[i, j] = abs(e) / np.linalg.norm(l1[:2])
            d0[i, j] = abs(e) / np.linalg.norm(l0[:2])
    dist = np.linalg.norm(desc0[:, None, :] - desc1[None, :, :], axis=2)
    dist[(d1 > max_px) | (d0 > max_px)] = np.inf
    out = []
    for i in range(len(x0)):
        order = np.argsort(dist[i], kind="stable")
        best, second = dist[i, order[0]], dist[i, order[1]]
        if not np.isfinite(best) or not best < ratio * second:
            continue
        j = order[0]
        if mutual and np.argmin(dist[:, j]) != i:
            continue
        out.append((i, j))
    return out


def test_guided_matches_equal_a_brute_force_search() -> None:
    rng = np.random.default_rng(0)
    n0, n1 = 70, 90
    x0 = rng.uniform(0, 200, (n0, 2))
    x1 = rng.uniform(0, 200, (n1, 2))
    F = rng.normal(size=(3, 3))
    u, s, vt = np.linalg.svd(F)
    F = u @ np.diag([s[0], s[1], 0.0]) @ vt  # rank 2
    desc0 = rng.normal(size=(n0, 16)).astype(np.float32)
    desc1 = rng.normal(size=(n1, 16)).astype(np.float32)
    desc0 /= np.linalg.norm(desc0, axis=1, keepdims=True)
    desc1 /= np.linalg.norm(desc1, axis=1, keepdims=True)
    d1, d0 = epipolar_distances(F, x0, x1)
    max_px = float(np.quantile(np.minimum(d1, d0), 0.3))  # a band holding a fair share of the candidates
    for mutual in (False, True):
        i0, i1, conf = guided_matches(desc0, desc1, x0, x1, F, max_px, 0.95, mutual)
        want = brute_force_guided(desc0, desc1, x0, x1, F, max_px, 0.95, mutual)
        assert len(want) > 5
        assert list(zip(i0.tolist(), i1.tolist())) == want
        assert ((conf >= 0) & (conf <= 1)).all()


def test_guided_matching_keeps_a_match_that_a_lookalike_off_the_line_hid() -> None:
    """A correct match whose ratio test fails on a near-copy descriptor elsewhere in the image is found
    again when only the keypoints near its epipolar line compete (COLMAP's guided matching)."""
    rng = np.random.default_rng(1)
    n = 40
    x0 = rng.uniform(0, 100, (n, 2))
    x1 = x0 + np.array([5.0, 0.0])  # a pure horizontal shift: F's epipolar lines are the rows
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    desc0 = rng.normal(size=(n, 32)).astype(np.float32)
    desc1 = desc0 + 0.05 * rng.normal(size=desc0.shape).astype(np.float32)
    lookalikes = desc0 + 0.05 * rng.normal(size=desc0.shape).astype(np.float32)  # as close as the true ones
    desc1 = np.r_[desc1, lookalikes]
    x1 = np.r_[x1, x0 + np.array([0.0, 50.0])]  # but 50 px off the line
    desc0 /= np.linalg.norm(desc0, axis=1, keepdims=True)
    desc1 /= np.linalg.norm(desc1, axis=1, keepdims=True)
    from pipeline.matchers.nn_matching import match_descriptors

    plain, _, _ = match_descriptors(desc0, desc1, 0.8, True)
    i0, i1, _ = guided_matches(desc0, desc1, x0, x1, F, 2.0, 0.8, True)
    assert len(plain) < n // 2  # the lookalikes fail most ratio tests
    assert len(i0) >= n - 2 and (i1[: len(i0)] == i0).all()  # all found again, each to its true partner


@pytest.mark.parametrize("backend", ["opencv", "colmap"])
def test_sift_keypoints_follow_an_exact_shift(backend: str, shifted_pair) -> None:
    """Both SIFTs put keypoints at pixel centres on integers (COLMAP's corner origin undone): on a shifted
    window the matches differ by exactly the shift."""
    matcher = SiftMatcher(**sift_conf(backend=backend))
    m = matcher.match(*shifted_pair)
    errors = shift_errors(m)
    assert len(errors) > 200
    assert np.median(errors) < 0.05 and (errors < 1.0).mean() > 0.95
    f = matcher.extract(shifted_pair[0])
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)


def test_colmap_only_sift_options(shifted_pair) -> None:
    with pytest.raises(ValueError, match="backend: colmap"):
        SiftMatcher(**sift_conf(affine_shape=True))
    plain = SiftMatcher(**sift_conf(backend="colmap")).extract(shifted_pair[0])
    dsp = SiftMatcher(**sift_conf(backend="colmap", affine_shape=True, domain_size_pooling=True)).extract(shifted_pair[0])
    assert len(dsp.keypoints) > 100
    assert len(dsp.keypoints) != len(plain.keypoints) or not np.allclose(dsp.descriptors, plain.descriptors)


def test_guided_sift_on_a_shifted_pair_adds_only_true_matches(shifted_pair) -> None:
    plain = SiftMatcher(**sift_conf()).match(*shifted_pair)
    guided = SiftMatcher(**sift_conf(guided=True)).match(*shifted_pair)
    assert len(guided["keypoints0"]) >= len(plain["keypoints0"])
    assert (shift_errors(guided) < 2.0).mean() > 0.97


@pytest.mark.parametrize("second_size,crops", [(960, False), (None, True), (960, True)])
def test_second_size_and_crops_map_back_to_full_image_pixels(second_size, crops, shifted_pair) -> None:
    base = SiftMatcher(**sift_conf(max_size=640))
    wrapped = refined(base, second_size, crops)
    assert isinstance(wrapped, RefinedFeatureMatcher) and not wrapped.shares_keypoints
    pair = small_object(shifted_pair)
    m = wrapped.match(*pair)
    first = base.match(*pair)
    assert len(m["keypoints0"]) > len(first["keypoints0"])  # the second size / the crops add matches
    extra = {k: v[len(first["keypoints0"]):] for k, v in m.items()}
    errors = shift_errors(extra)
    assert np.median(errors) < 0.3 and (errors < 1.5).mean() > 0.9  # in full-image pixels, not the crop's
    assert wrapped.signature() == {**base.signature(), "second_size": second_size, "crops": crops}
    assert refined(base, None, False) is base


def test_shared_box_covers_the_points_with_a_margin() -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform([100, 50], [300, 250], (500, 2))
    x0, y0, x1, y1 = shared_box(points, 640, 480)
    assert 60 < x0 < 110 and 20 < y0 < 60 and 290 < x1 < 345 and 240 < y1 < 290
    assert shared_box(rng.uniform(0, 640, (500, 2)) * [1, 0.75], 640, 480) is None  # the whole image: no crop
    assert shared_box(rng.uniform(100, 110, (50, 2)), 640, 480) is None  # too small


def test_best_of_draws_keeps_the_most_inliers_and_one_draw_is_the_plain_estimate() -> None:
    rng = np.random.default_rng(4)
    X = rng.uniform([-1, -1, 4], [1, 1, 6], (150, 3))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.0, 0.2, 0.05]))
    p0 = (K @ X.T).T
    p1 = (K @ (R @ X.T + np.array([[0.5], [0.0], [0.1]]))).T
    pts0 = p0[:, :2] / p0[:, 2:] + rng.normal(0, 0.5, (150, 2))
    pts1 = p1[:, :2] / p1[:, 2:] + rng.normal(0, 0.5, (150, 2))
    pts1[:60] = rng.uniform(0, 640, (60, 2))  # 40% outliers
    conf = {"confidence": 0.9999, "max_iters": 10000}
    F1, m1 = best_of_draws(pts0, pts1, 1.0, {**conf, "draws": 1}, 7)
    F, m = estimate_fundamental(pts0, pts1, 1.0, 0.9999, 10000, 7)
    np.testing.assert_array_equal(m1, m)
    counts = [estimate_fundamental(pts0, pts1, 1.0, 0.9999, 10000, 7 + k)[1].sum() for k in range(4)]
    F4, m4 = best_of_draws(pts0, pts1, 1.0, {**conf, "draws": 4}, 7)
    assert m4.sum() == max(counts)
    F4b, m4b = best_of_draws(pts0, pts1, 1.0, {**conf, "draws": 4}, 7)
    np.testing.assert_array_equal(m4, m4b)  # deterministic
    assert best_of_draws(pts0[:5], pts1[:5], 1.0, {**conf, "draws": 3}, 0)[0] is None


def test_the_dense_path_maps_crops_and_sizes_back_too(shifted_pair) -> None:
    """The wrapper dense matchers get (each size a copy of the matcher at that ``max_size``, crops matched
    whole), driven here by SIFT through its ``match``: full-image pixels as well."""
    from pipeline.matchers.refine import RefinedMatcher

    base = SiftMatcher(**sift_conf(max_size=640))
    pair = small_object(shifted_pair)
    first = base.match(*pair)
    m = RefinedMatcher(base, 960, True).match(*pair)
    extra = {k: v[len(first["keypoints0"]):] for k, v in m.items()}
    assert len(extra["keypoints0"]) > 50
    errors = shift_errors(extra)
    assert np.median(errors) < 0.3 and (errors < 1.5).mean() > 0.9
    assert base.conf["max_size"] == 640  # the copies at other sizes leave the matcher itself alone
