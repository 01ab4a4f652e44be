"""SIFT matching: every candidate search (bf16 products, float32 products on a device) followed by
exact float32 re-scoring gives exactly the matches of the plain float32 computation (full similarity
matrix, ``topk(2)``, ``argmax``). The bf16 search runs on any CPU (emulated where bf16 products are
not native); the dense search runs here on the CPU, as it runs on a GPU."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pipeline.config import load_config
from pipeline.matchers import bf16_search
from pipeline.matchers.nn_matching import DenseSearch, _normalised, exact_matches, match_descriptors
from pipeline.matchers.sift import SiftFeatures, SiftMatcher
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.synth import make_scene


def reference(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.85, mutual: bool = True):
    """Straightforward matching: full float32 similarity matrix, ``topk(2)`` rows, ``argmax`` columns."""
    a = torch.nn.functional.normalize(torch.from_numpy(d0.astype(np.float32)), dim=1)
    b = torch.nn.functional.normalize(torch.from_numpy(d1.astype(np.float32)), dim=1)
    sim = a @ b.T
    top = sim.topk(2, dim=1)
    dist = (2.0 - 2.0 * top.values).clamp_min(0.0).sqrt()
    r = dist[:, 0] / dist[:, 1].clamp_min(1e-12)
    idx1 = top.indices[:, 0]
    keep = r < ratio
    if mutual:
        keep &= sim.argmax(dim=0)[idx1] == torch.arange(len(idx1))
    return torch.nonzero(keep).squeeze(1).numpy(), idx1[keep].numpy(), (1.0 - r[keep]).numpy()


def assert_same_matches(got, want) -> None:
    """Identical index pairs; confidences equal up to the last bits of the similarities.

    The exact re-scoring uses the BLAS kernel of the full product and nearly always reproduces its
    entries bit for bit (see ``_exact_dots``), but MKL does not promise it (no conditional numerical
    reproducibility), and ``1 - ratio`` amplifies a last-bit difference near identical descriptors
    (distance ~0), hence the loose tolerance.
    """
    i0, i1, conf = got
    r0, r1, rconf = want
    assert len(i0) == len(r0), f"{len(i0)} matches, reference {len(r0)}"
    np.testing.assert_array_equal(i0, r0)
    np.testing.assert_array_equal(i1, r1)
    assert conf.dtype == np.float32
    np.testing.assert_allclose(conf, rconf, rtol=0, atol=1e-3)


def dense_on_cpu(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.85, mutual: bool = True):
    """The GPU path's search (float32 products, margins of its error bound), run on the CPU."""
    x, y = _normalised(d0), _normalised(d1)
    with torch.inference_mode():
        return exact_matches(x, y, DenseSearch(x, y, "cpu"), ratio, mutual)


def planted(n0: int, n1: int, seed: int, signed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Random unit descriptors; some rows of d1 are noisy copies of rows of d0 (noise from tiny to
    large, so the ratio test keeps some and rejects others), plus exact duplicate rows in d0."""
    rng = np.random.default_rng(seed)
    d0 = rng.standard_normal((n0, 128)).astype(np.float32)
    d1 = rng.standard_normal((n1, 128)).astype(np.float32)
    if not signed:  # SIFT-like: non-negative
        d0, d1 = np.abs(d0) ** 2, np.abs(d1) ** 2
    n_true = min(n0, n1) // 2
    i = rng.choice(n0, n_true, replace=False)
    j = rng.choice(n1, n_true, replace=False)
    noise = rng.uniform(0.0, 1.5, (n_true, 1)).astype(np.float32)
    d1[j] = d0[i] / np.linalg.norm(d0[i], axis=1, keepdims=True) + noise * rng.standard_normal(
        (n_true, 128)
    ).astype(np.float32) / np.sqrt(128)
    if not signed:
        d1 = np.abs(d1)
    dup = rng.choice(np.setdiff1d(np.arange(n0), i), 20, replace=False)
    d0[dup] = d0[i[20:40]]  # duplicates: a column's argmax tie goes to the lower row
    return d0, d1


@pytest.mark.parametrize(
    ("n0", "n1", "seed", "signed", "mutual", "ratio"),
    [
        (3000, 2500, 0, False, True, 0.85),
        (2500, 3000, 1, False, False, 0.85),
        (3000, 2500, 2, True, True, 0.85),
        (1030, 700, 3, True, False, 0.95),
        (3000, 2500, 4, False, True, 0.6),
    ],
)
@pytest.mark.slow
def test_random_descriptors_match_reference(n0, n1, seed, signed, mutual, ratio) -> None:
    d0, d1 = planted(n0, n1, seed, signed)
    want = reference(d0, d1, ratio, mutual)
    assert 50 < len(want[0]) < min(n0, n1)  # the ratio test keeps some, rejects others
    assert_same_matches(match_descriptors(d0, d1, ratio, mutual, small_product=0), want)
    assert_same_matches(match_descriptors(d0, d1, ratio, mutual, search="fp32"), want)
    assert_same_matches(dense_on_cpu(d0, d1, ratio, mutual), want)


def near_ties(n: int = 300, k: int = 20, seed: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Signed descriptors built so that bf16 reorders exact near-ties on both sides: each row of d0
    has a true match (similarity ~0.97) and ``k`` distractors within 0.004 of 0.8 (the second
    nearest); each true match also has ``k // 4`` competing rows within 0.004 of its own 0.97."""
    rng = np.random.default_rng(seed)

    def unit(a: np.ndarray) -> np.ndarray:
        return a / np.linalg.norm(a, axis=-1, keepdims=True)

    def around(v: np.ndarray, sim: float, m: int) -> np.ndarray:
        u = rng.standard_normal((m, v.size))
        u = unit(u - (u @ v)[:, None] * v)
        s = sim - rng.uniform(0.0, 0.004, (m, 1))
        return s * v + np.sqrt(1.0 - s * s) * u

    x = unit(rng.standard_normal((n, 128)))
    true = np.stack([around(v, 0.97, 1)[0] for v in x])
    d1 = np.concatenate([true, *(around(v, 0.8, k) for v in x)])
    d0 = np.concatenate([x, *(around(t, 0.97, k // 4) for t in true)])
    return d0.astype(np.float32), d1.astype(np.float32)


def test_near_ties_match_reference() -> None:
    d0, d1 = near_ties()
    want = reference(d0, d1)
    assert 100 < len(want[0]) < len(d0)  # competitors take some columns from the true rows
    assert_same_matches(match_descriptors(d0, d1, 0.85, True, small_product=0), want)
    assert_same_matches(match_descriptors(d0, d1, 0.85, True, search="fp32"), want)
    assert_same_matches(dense_on_cpu(d0, d1), want)


def test_nothing_kept_and_one_chunk_plus_one_column() -> None:
    d0, d1 = planted(600, 129, 7)  # N1 = CHUNK + 1: the last chunk holds one real column
    assert_same_matches(match_descriptors(d0, d1, 0.85, True, small_product=0), reference(d0, d1))
    want = reference(d0, d1, 0.01)
    assert 0 < len(want[0]) < 10  # near-copies only
    assert_same_matches(match_descriptors(d0, d1, 0.01, True, small_product=0), want)
    got = match_descriptors(d0, d1, 0.0, True, small_product=0)  # every row hopeless: no candidates
    assert len(got[0]) == 0 and got[2].dtype == np.float32


def test_bf16_product_rounds_to_nearest() -> None:
    """The candidate bounds assume the bf16 product is its float32 accumulation rounded to nearest."""
    d0, d1 = planted(500, 400, 8, signed=True)
    xb = torch.nn.functional.normalize(torch.from_numpy(d0), dim=1).bfloat16()
    yb = torch.nn.functional.normalize(torch.from_numpy(d1), dim=1).bfloat16()
    nearest = (xb.float() @ yb.float().T).bfloat16()  # differs only where accumulation order flips it
    assert float(((xb @ yb.T) == nearest).float().mean()) > 0.999


def test_small_inputs_take_the_plain_path() -> None:
    d0, d1 = planted(300, 100, 5)  # N1 <= one chunk
    assert_same_matches(match_descriptors(d0, d1, 0.85, True), reference(d0, d1))


def _shifted_crops(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping crops (shifted, one slightly scaled) of one textured random image."""
    rng = np.random.default_rng(seed)
    base = np.zeros((1000, 1300), np.float32)
    for sigma, weight in [(1.5, 0.5), (4.0, 1.0), (12.0, 2.0)]:
        base += weight * cv2.GaussianBlur(rng.standard_normal(base.shape).astype(np.float32), (0, 0), sigma)
    img = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    crop0 = img[50:850, 50:1150]
    crop1 = cv2.resize(img[130:930, 170:1270], None, fx=0.9, fy=0.9, interpolation=cv2.INTER_AREA)
    return crop0, crop1


def _synthetic_pair() -> tuple[np.ndarray, np.ndarray]:
    from pipeline.synth import make_scene

    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(Path(tmp), n_images=2, size=(800, 600))
        return tuple(cv2.imread(str(scene.image_dir / n), cv2.IMREAD_GRAYSCALE) for n in scene.names)


@pytest.fixture(scope="module", params=["crops", "synth"])
def sift_pair(request) -> tuple[SiftFeatures, SiftFeatures]:
    images = _shifted_crops() if request.param == "crops" else _synthetic_pair()
    matcher = SiftMatcher()
    f0, f1 = (matcher.extract(im) for im in images)
    assert len(f0.keypoints) > 2000 and len(f1.keypoints) > 2000
    return f0, f1


@pytest.mark.slow
def test_real_sift_features_match_reference(sift_pair) -> None:
    f0, f1 = sift_pair
    want = reference(f0.descriptors, f1.descriptors)
    assert len(want[0]) > 300
    assert_same_matches(match_descriptors(f0.descriptors, f1.descriptors, 0.85, True), want)
    assert_same_matches(dense_on_cpu(f0.descriptors, f1.descriptors), want)
    assert_same_matches(match_descriptors(f0.descriptors, f1.descriptors, 0.85, True, search="fp32"), want)
    out = SiftMatcher().match_features(f0, f1)
    np.testing.assert_array_equal(out["keypoints0"], f0.keypoints[want[0]])
    np.testing.assert_array_equal(out["keypoints1"], f1.keypoints[want[1]])


@pytest.mark.slow
def test_the_equality_check_has_teeth(sift_pair) -> None:
    """Plain bf16 matching (no exact re-scoring) does change matches, so equality is not luck."""
    f0, f1 = sift_pair
    changed = 0
    for ratio in (0.8, 0.85, 0.9):
        a = torch.nn.functional.normalize(torch.from_numpy(f0.descriptors), dim=1).bfloat16()
        b = torch.nn.functional.normalize(torch.from_numpy(f1.descriptors), dim=1).bfloat16()
        sim = (a @ b.T).float()
        top = sim.topk(2, dim=1)
        dist = (2.0 - 2.0 * top.values).clamp_min(0.0).sqrt()
        keep = dist[:, 0] / dist[:, 1].clamp_min(1e-12) < ratio
        keep &= sim.argmax(dim=0)[top.indices[:, 0]] == torch.arange(len(keep))
        want = reference(f0.descriptors, f1.descriptors, ratio)
        changed += set(torch.nonzero(keep).squeeze(1).tolist()) != set(want[0].tolist())
    assert changed


@pytest.mark.parametrize("source", ["random", "sift"])
def test_error_bound_holds(source, sift_pair) -> None:
    """|bf16 product - float32 product| stays within the bound the candidate search relies on."""
    if source == "random":
        d0, d1 = planted(2000, 1500, 6, signed=True)
    else:
        d0, d1 = sift_pair[0].descriptors[:2500], sift_pair[1].descriptors[:2500]
    x = torch.nn.functional.normalize(torch.from_numpy(d0), dim=1)
    y = torch.nn.functional.normalize(torch.from_numpy(d1), dim=1)
    xb, yb = x.bfloat16(), y.bfloat16()
    err_x, err_y = bf16_search.error_bounds(x, xb, y, yb)
    exact = (x @ y.T).double()
    rounded = (xb @ yb.T).double()
    low, high = bf16_search.rounding_interval(bf16_search.to_keys_((xb @ yb.T).view(torch.int16)))
    assert bool(((low <= rounded) & (rounded <= high)).all())
    bound = torch.minimum(err_x[:, None], err_y[None, :])
    # The float32 value before bf16 rounding lies in [low, high]: the bound covers |that - exact|.
    worst = torch.maximum(exact - high, low - exact)
    assert bool((worst <= bound).all()), float((worst - bound).max())


@pytest.mark.slow
def test_deterministic_and_thread_independent(sift_pair) -> None:
    f0, f1 = sift_pair
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = [SiftMatcher().match_features(f0, f1) for _ in range(2)]
        torch.set_num_threads(2)
        two = SiftMatcher().match_features(f0, f1)  # runs with 1 thread, restores 2
        assert torch.get_num_threads() == 2
        d0, d1 = f0.descriptors, f1.descriptors
        two_threads = match_descriptors(d0, d1, 0.85, True, threads=None)
    finally:
        torch.set_num_threads(threads)
    for other in (one[1], two):
        for key in ("keypoints0", "keypoints1", "confidence"):
            np.testing.assert_array_equal(one[0][key], other[key])
    assert_same_matches(two_threads, reference(d0, d1))


def test_a_low_contrast_threshold_only_fills_an_unfilled_budget() -> None:
    # The detector keeps the strongest max_keypoints responses: where the image has that many above the
    # old threshold (0.02) a lower one gives the same keypoints; where it has fewer, it adds weaker ones.
    rng = np.random.default_rng(0)
    textured = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    textured = cv2.normalize(textured, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    faint = (128 + (textured.astype(np.int16) - 128) // 20).astype(np.uint8)  # the same texture, 20x fainter
    default = SiftMatcher(max_keypoints=500)
    old = SiftMatcher(max_keypoints=500, contrast_threshold=0.02)
    assert default.conf["contrast_threshold"] < 0.02
    full_new, full_old = default.extract(textured), old.extract(textured)
    # the same set of keypoints (the detector may list them in another order)
    assert len(full_old.keypoints) >= 300
    assert np.array_equal(np.unique(full_new.keypoints, axis=0), np.unique(full_old.keypoints, axis=0))
    weak_new, weak_old = default.extract(faint), old.extract(faint)
    assert len(weak_old.keypoints) < 100 < len(weak_new.keypoints), (len(weak_old.keypoints), len(weak_new.keypoints))


@pytest.mark.slow
def test_low_texture_scene_registers_with_the_default_threshold(tmp_path: Path) -> None:
    make_scene(tmp_path / "data", n_images=12, seed=1, texture="low")  # nearly textureless surfaces
    labels, thresholds = tmp_path / "data/train/train_labels.csv", tmp_path / "data/train/train_thresholds.csv"
    registered, scores = {}, {}
    for name, extra in (("old", ["matcher.sift.contrast_threshold=0.02"]), ("default", [])):
        out = tmp_path / f"{name}.csv"
        summary = run(tmp_path / "data", out, load_config(None, ["matcher.name=sift", *extra]), tmp_path / name)
        registered[name] = summary.scenes[0].registered
        scores[name] = evaluate(labels, thresholds, out, metric="imc2023")["mean"]
    assert registered["old"] <= 2 and registered["default"] == 12, registered
    assert scores["default"] >= 0.95 > 0.1 > scores["old"], scores
