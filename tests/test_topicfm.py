"""TopicFM-fast / TopicFM+ against the authors' tensors, checkpoint loading, and the matcher wrapper."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from pipeline.infra import hardware
from pipeline.matchers import load_matcher
from pipeline.matchers.topicfm import network_size
from pipeline.topicfm import CheckpointMismatchError, WeightsNotFoundError, load_topicfm, save_topic_picture
from pipeline.topicfm.coarse_matching import chunked_mutual_matches, dual_softmax_matrix, matches_from_matrix
from pipeline.topicfm.fine_matching import crop_windows, windows_from_padded
from pipeline.topicfm.model import TopicFM, default_conf, expected_state_dict_shapes
from tests.hardware_helpers import forced

VARIANTS = ("fast", "plus")


@pytest.fixture(scope="module")
def manifest(topicfm_fixtures: Path) -> dict:
    """The fixture manifest (published key -> shape maps, small configs, thresholds, match counts)."""
    return json.loads((topicfm_fixtures / "manifest.json").read_text())["variants"]


def _small_weights(fixtures: Path, variant: str) -> Path:
    """Path of the reduced-width weights of ``variant`` (authors' key layout)."""
    return fixtures / f"topicfm_{variant}_small_state_dict.safetensors"


def _run(model: TopicFM, io: dict, chunk_size: int | None) -> dict:
    """Run the network on the fixture's image pair."""
    with torch.inference_mode():
        return model({"image0": io["image0"], "image1": io["image1"]}, chunk_size=chunk_size, return_conf_matrix=True)


@pytest.fixture(scope="module")
def fixture_runs(topicfm_fixtures: Path, manifest: dict) -> dict:
    """Per variant: (authors' io tensors, our chunked output, our full-matrix output, the model)."""
    runs = {}
    for variant in VARIANTS:
        model = load_topicfm(_small_weights(topicfm_fixtures, variant), variant)
        model.conf["match"]["thr"] = manifest[f"topicfm_{variant}"]["coarse_threshold"]
        io = load_file(str(topicfm_fixtures / f"topicfm_{variant}_small_io.safetensors"))
        # 1200 coarse rows in chunks of 100: pass 1 and pass 2 both run over several chunks.
        runs[variant] = (io, _run(model, io, 100), _run(model, io, None), model)
    return runs


def _by_cell(mk0: torch.Tensor, mk1: torch.Tensor, *values: torch.Tensor) -> tuple[list, list]:
    """Coarse matches as sorted (x0, y0, x1, y1) keys, and ``values`` reordered the same way."""
    keys = torch.cat([mk0, mk1], dim=1).tolist()
    order = sorted(range(len(keys)), key=lambda i: keys[i])
    return [tuple(keys[i]) for i in order], [v[order] for v in values]


@pytest.mark.parametrize("variant", VARIANTS)
def test_published_config_has_released_state_dict_shapes(manifest: dict, variant: str) -> None:
    expected = {k: tuple(v) for k, v in manifest[f"topicfm_{variant}"]["full_state_dict_shapes"].items()}
    assert expected_state_dict_shapes(default_conf(variant)) == expected


# Tolerances against the authors' outputs. Both run the same fp32 arithmetic, but the convolution and
# matrix-product kernels differ by CPU (AMX / AVX-512 vs AVX2 block sizes), so sums are reassociated:
# each layer's result moves by a few float32 ulps, and ~20 layers compound that to a relative error of
# ~1e-5 in the features. The scores are a dual softmax of similarities / temperature (0.1), so a
# relative feature error e moves a score s by about s * 2e * |logit| (logits up to ~20 here): relative
# 4e-4 for e = 1e-5. Measured: AMX Xeon max abs 1e-5; AMD EPYC (AVX2) max abs 7.2e-5, max rel 4.1e-4
# (TopicFM+), 1.6e-4 (fast). So scores get rtol 2e-3 (5x the worst seen) plus atol 1e-6 for values
# near 0. Refined keypoints are an expectation over a 5x5 window at 1/2 resolution (4 px wide in
# image pixels): a 2e-3 relative change of its weights moves it by at most ~4 px * 2e-3 = 8e-3 px
# (measured: 4.1e-4 px). Coarse matches must be identical, and topics too.
SCORE_TOL = {"atol": 1e-6, "rtol": 2e-3}
KEYPOINT_TOL_PX = 8e-3


@pytest.mark.parametrize("variant", VARIANTS)
def test_reproduces_authors_outputs(fixture_runs: dict, manifest: dict, variant: str) -> None:
    io, out, _, _ = fixture_runs[variant]
    torch.testing.assert_close(out["conf_matrix"], io["conf_matrix"], **SCORE_TOL)
    ours, (f0, f1, conf) = _by_cell(out["mkpts0_c"], out["mkpts1_c"], out["mkpts0_f"], out["mkpts1_f"], out["mconf"])
    ref, (rf0, rf1, rconf) = _by_cell(io["mkpts0_c"], io["mkpts1_c"], io["mkpts0_f"], io["mkpts1_f"], io["mconf"])
    assert len(ref) == manifest[f"topicfm_{variant}"]["n_coarse_matches"]
    assert ours == ref
    torch.testing.assert_close(f0, rf0, atol=KEYPOINT_TOL_PX, rtol=0)
    torch.testing.assert_close(f1, rf1, atol=KEYPOINT_TOL_PX, rtol=0)
    torch.testing.assert_close(conf, rconf, **SCORE_TOL)
    assert torch.equal(out["topic_probs0"].argmax(-1), io["topics0"].argmax(-1))
    assert torch.equal(out["topic_probs1"].argmax(-1), io["topics1"].argmax(-1))


@pytest.mark.parametrize("variant", VARIANTS)
def test_chunked_matching_equals_full_matrix(fixture_runs: dict, variant: str) -> None:
    _, chunked, full, _ = fixture_runs[variant]
    assert chunked["i_ids"].numel() > 0
    pairs = lambda o: sorted(zip(o["i_ids"].tolist(), o["j_ids"].tolist()))  # noqa: E731
    assert pairs(chunked) == pairs(full)
    torch.testing.assert_close(chunked["mconf"].sort().values, full["mconf"].sort().values, atol=1e-4, rtol=0)


def test_lightning_checkpoint_loads_and_matches(topicfm_fixtures: Path, fixture_runs: dict, tmp_path: Path) -> None:
    io, expected, _, _ = fixture_runs["fast"]
    state = load_file(str(_small_weights(topicfm_fixtures, "fast")))
    ckpt = tmp_path / "topicfm_fast.ckpt"
    torch.save(
        {
            "state_dict": {"matcher." + k: v for k, v in state.items()},
            "epoch": 3,
            "global_step": 1200,
            "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-3}]}],
            "lr_schedulers": [],
            "hyper_parameters": SimpleNamespace(lr=1e-3),  # refused by weights_only=True: fallback path
        },
        ckpt,
    )
    with pytest.raises(CheckpointMismatchError, match="allow_pickle"):
        load_topicfm(ckpt, "fast")  # pickled objects besides tensors: refused unless asked
    model = load_topicfm(ckpt, "fast", allow_pickle=True)
    model.conf["match"]["thr"] = fixture_runs["fast"][3].conf["match"]["thr"]
    out = _run(model, io, 100)
    assert torch.equal(out["mkpts0_f"], expected["mkpts0_f"])
    assert torch.equal(out["mkpts1_f"], expected["mkpts1_f"])
    assert torch.equal(out["mconf"], expected["mconf"])


def test_checkpoint_of_other_variant_is_rejected(topicfm_fixtures: Path) -> None:
    with pytest.raises(CheckpointMismatchError, match=r"variant='plus' was asked but the checkpoint is TopicFM-fast"):
        load_topicfm(_small_weights(topicfm_fixtures, "fast"), "plus")
    with pytest.raises(CheckpointMismatchError, match=r"checkpoint is TopicFM-plus"):
        load_topicfm(_small_weights(topicfm_fixtures, "plus"), "fast")


def test_missing_and_unexpected_keys_are_listed(topicfm_fixtures: Path, tmp_path: Path) -> None:
    state = load_file(str(_small_weights(topicfm_fixtures, "plus")))
    del state["fine_net.detector.1.bias"]
    state["coarse_net.extra.weight"] = torch.zeros(3)
    bare = tmp_path / "bare.pt"
    torch.save(state, bare)
    with pytest.raises(CheckpointMismatchError) as err:
        load_topicfm(bare, "plus")
    message = str(err.value)
    assert "missing keys: fine_net.detector.1.bias" in message
    assert "unexpected keys: coarse_net.extra.weight" in message
    assert "expected variant 'plus'" in message


def test_missing_weights_path_explains_where_checkpoints_come_from(tmp_path: Path) -> None:
    with pytest.raises(WeightsNotFoundError) as err:
        load_matcher("topicfm", weights=str(tmp_path / "nope.ckpt"))
    assert isinstance(err.value, FileNotFoundError)
    for text in ("topicfm_fast.ckpt", "topicfm_plus.ckpt", "TruongKhang/TopicFM", "matcher.topicfm.weights"):
        assert text in str(err.value)
    with pytest.raises(ValueError, match="random_init=True"):
        load_matcher("topicfm", weights=None)


def _texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A deterministic textured uint8 gray image."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (height // 6 + 2, width // 6 + 2)).astype(np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


@pytest.mark.slow
def test_identical_copy_at_odd_size_matches_in_place(topicfm_fixtures: Path) -> None:
    matcher = load_matcher(
        "topicfm", weights=str(_small_weights(topicfm_fixtures, "fast")), variant="fast", max_size=1472,
        match_threshold=0.05, device="cpu",
    )
    image = _texture(1001, 733)
    out = matcher.match(image, image.copy(), with_topics=True)
    kp0, kp1 = out["keypoints0"], out["keypoints1"]
    assert len(kp0) > 0 and kp0.dtype == np.float32 and out["confidence"].dtype == np.float32
    # The same coarse cell in both images, mapped back identically.
    np.testing.assert_array_equal(out["coarse_keypoints0"], out["coarse_keypoints1"])
    # TopicFM refines image 0 with its self-detector and image 1 by similarity expectation, so the
    # refined points may differ, but only within the 5x5 fine window (+-4 network px).
    sx, sy = 1001 / 1472, 733 / 1072
    assert np.all(np.abs(kp0 - out["coarse_keypoints0"]) <= np.array([4 * sx, 4 * sy]) + 1e-3)
    assert np.all(np.abs(kp1 - kp0) <= np.array([8 * sx, 8 * sy]) + 1e-3)
    for kp in (kp0, kp1):
        assert np.all(kp >= 0) and np.all(kp[:, 0] <= 1000) and np.all(kp[:, 1] <= 732)
    assert out["topics0"].shape == (1072 // 8, 1472 // 8)


def test_keypoints_map_to_original_pixels_with_separate_scales(topicfm_fixtures: Path, monkeypatch) -> None:
    matcher = load_matcher("topicfm", weights=str(_small_weights(topicfm_fixtures, "fast")), max_size=160)
    assert network_size(1001, 733, 160) == (160, 112)
    corners = torch.tensor([[-0.5, -0.5], [159.5, 111.5], [79.5, 55.5]])

    def fake_forward(data: dict, chunk_size: int | None = None, with_topics: bool = False) -> dict:
        assert data["image0"].shape == (1, 1, 112, 160)
        probs, hw = torch.ones(1, 14 * 20, 16), torch.tensor([14, 20])
        return {
            "mkpts0_f": corners, "mkpts1_f": corners, "mkpts0_c": corners, "mkpts1_c": corners,
            "mconf": torch.ones(3), "topic_probs0": probs, "topic_probs1": probs, "hw0_c": hw, "hw1_c": hw,
        }

    monkeypatch.setattr(matcher, "model", fake_forward)
    out = matcher.match(_texture(1001, 733), _texture(1001, 733))
    # Network pixel edges map to original pixel edges, the centre to the centre.
    np.testing.assert_allclose(out["keypoints0"], [[-0.5, -0.5], [1000.5, 732.5], [500.0, 366.0]], atol=1e-3)


def test_unresized_input_must_be_divisible_by_16() -> None:
    assert network_size(320, 240, None) == (320, 240)
    with pytest.raises(ValueError, match="divisible by 16"):
        network_size(321, 240, None)


def test_image_topics_and_topic_picture(topicfm_fixtures: Path, fixture_runs: dict, tmp_path: Path) -> None:
    io = fixture_runs["fast"][0]
    image0 = (io["image0"][0, 0] * 255).round().byte().numpy()
    image1 = (io["image1"][0, 0] * 255).round().byte().numpy()
    matcher = load_matcher("topicfm", weights=str(_small_weights(topicfm_fixtures, "fast")), max_size=None)
    theta = matcher.image_topics(image0)
    assert theta.shape == (16,) and theta.dtype == np.float32
    assert abs(float(theta.sum()) - 1) < 1e-5 and np.all(theta > 0)
    np.testing.assert_array_equal(theta, matcher.image_topics(image0))
    with pytest.raises(ValueError, match="with_topics=True"):
        save_topic_picture(image0, image1, matcher.match(image0, image1), tmp_path / "no.png")
    out = matcher.match(image0, image1, with_topics=True)
    shown = save_topic_picture(image0, image1, out, tmp_path / "topics.png", max_topics=4)
    assert 0 < len(shown) <= 4
    assert all(k in out["topics0"] and k in out["topics1"] for k in shown)
    picture = cv2.imread(str(tmp_path / "topics.png"))
    assert picture.shape == (240, 640, 3)
    assert not np.array_equal(picture[..., 0], picture[..., 1])  # tinted, not gray


# --- Inference optimisations: fused BatchNorm + channels_last, fine map on demand, bf16, topics on demand.


def _fixture_model(fixtures: Path, manifest: dict, variant: str) -> tuple[TopicFM, dict]:
    model = load_topicfm(_small_weights(fixtures, variant), variant)
    model.conf["match"]["thr"] = manifest[f"topicfm_{variant}"]["coarse_threshold"]
    return model, load_file(str(fixtures / f"topicfm_{variant}_small_io.safetensors"))


def _randomise_batch_norms(model: TopicFM, seed: int = 0) -> None:
    """Non-trivial running statistics and affine parameters, so that folding has something to fold."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=gen) * 0.2)
                m.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.25)
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(n, generator=gen) * 0.1)


@pytest.mark.parametrize("variant", VARIANTS)
def test_fused_channels_last_model_equals_raw_model(topicfm_fixtures: Path, manifest: dict, variant: str) -> None:
    model, io = _fixture_model(topicfm_fixtures, manifest, variant)
    _randomise_batch_norms(model)
    keys = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    prepared = copy.deepcopy(model).prepare_for_inference()
    # The checkpoint layout is untouched: the folded weights are not part of the state dict.
    assert {k: tuple(v.shape) for k, v in prepared.state_dict().items()} == keys
    with torch.inference_mode():
        (c_raw, f_raw), (c_fused, f_fused) = model.backbone(io["image0"]), prepared.backbone(io["image0"])
        assert f_fused.is_contiguous(memory_format=torch.channels_last)
        for raw, fused in ((c_raw, c_fused), (f_raw, f_fused)):
            assert float((fused - raw).norm() / raw.norm()) < 1e-5
            torch.testing.assert_close(fused, raw, atol=5e-5, rtol=0)
        data = {"image0": io["image0"], "image1": io["image1"]}
        ref, out = model(data, chunk_size=100), prepared(data, chunk_size=100)
    assert torch.equal(out["i_ids"], ref["i_ids"]) and torch.equal(out["j_ids"], ref["j_ids"])
    # Measured 2.2e-4 / 5.9e-4 px and 6e-5 / 1.7e-4 (fast / plus): float rounding through the fine softmaxes.
    torch.testing.assert_close(out["mkpts0_f"], ref["mkpts0_f"], atol=2e-3, rtol=0)
    torch.testing.assert_close(out["mkpts1_f"], ref["mkpts1_f"], atol=2e-3, rtol=0)
    torch.testing.assert_close(out["mconf"], ref["mconf"], atol=5e-4, rtol=0)


def test_loading_weights_drops_folded_batch_norm(topicfm_fixtures: Path, manifest: dict) -> None:
    model, io = _fixture_model(topicfm_fixtures, manifest, "fast")
    other = copy.deepcopy(model)
    _randomise_batch_norms(other, seed=1)
    prepared = copy.deepcopy(model).prepare_for_inference()
    prepared.load_state_dict(other.state_dict(), strict=True)  # strict, same keys as the checkpoint
    with torch.inference_mode():
        expected, got = other.backbone(io["image0"]), prepared.backbone(io["image0"])
    torch.testing.assert_close(got[1], expected[1], atol=5e-5, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_fine_map_on_demand_equals_whole_map(topicfm_fixtures: Path, manifest: dict, variant: str) -> None:
    model, io = _fixture_model(topicfm_fixtures, manifest, variant)
    _randomise_batch_norms(model)
    with torch.inference_mode():
        _, pyramid = model.backbone.encode(io["image0"])
        whole = model.backbone.decode_fine(pyramid)[0]
        hf, wf = whole.shape[1:]
        ids = torch.arange(0, (hf // 4) * (wf // 4), 3)  # every third cell, borders included
        need = model.backbone.window_tiles(ids, wf // 4, (hf, wf), 4, 5)
        tiled = windows_from_padded(model.backbone.fine_map_tiles(pyramid, need, 2), ids, wf // 4, 4, 5, 2)
        torch.testing.assert_close(tiled, crop_windows(whole, ids, wf // 4, 4, 5), atol=2e-5, rtol=0)
        data = {"image0": io["image0"], "image1": io["image1"]}
        model.sparse_fine_max_share = 0.0
        ref = model(data, chunk_size=100)
        model.sparse_fine_max_share = 1.0
        out = model(data, chunk_size=100)
    assert torch.equal(out["i_ids"], ref["i_ids"])
    torch.testing.assert_close(out["mkpts0_f"], ref["mkpts0_f"], atol=2e-3, rtol=0)
    torch.testing.assert_close(out["mkpts1_f"], ref["mkpts1_f"], atol=2e-3, rtol=0)


def test_crop_windows_equals_authors_unfold() -> None:
    gen = torch.Generator().manual_seed(0)
    feat = torch.randn(8, 24, 32, generator=gen)
    ids = torch.arange(6 * 8)
    unfolded = F.unfold(feat[None], 5, stride=4, padding=2)  # the authors' way: (1, C*25, L)
    expected = unfolded[0].view(8, 25, -1)[..., ids].permute(2, 1, 0)
    assert torch.equal(crop_windows(feat, ids, 8, 4, 5), expected)
    assert torch.equal(crop_windows(feat[None].contiguous(memory_format=torch.channels_last)[0], ids, 8, 4, 5), expected)


def test_one_exp_logsumexp_falls_back_on_wide_similarities() -> None:
    gen = torch.Generator().manual_seed(0)
    f0, f1 = torch.randn(300, 64, generator=gen), torch.randn(280, 64, generator=gen)
    f1[:140] = f0[:140] + 0.1 * torch.randn(140, 64, generator=gen)
    for scale in (1.0, 12.0):  # x12: similarities spread over hundreds, exp underflows without the fallback
        a, b = f0 * scale, f1 * scale
        full = matches_from_matrix(dual_softmax_matrix(a, b), 0.01, 1, (15, 20), (14, 20))
        chunked = chunked_mutual_matches(a, b, 0.01, 1, (15, 20), (14, 20), chunk=64)
        assert full[0].numel() > 0
        assert sorted(zip(full[0].tolist(), full[1].tolist())) == sorted(zip(chunked[0].tolist(), chunked[1].tolist()))
        torch.testing.assert_close(chunked[2].sort().values, full[2].sort().values, atol=1e-4, rtol=0)


# bf16 against fp32 on the fixture pair (prepared model both; bench/bench_topicfm.py --agreement):
# fast kept 93.6% of the coarse matches, refined keypoints moved by median 0.023 px, 96.6% within 1 px;
# plus (its coarse transformer stays fp32) 93.3%, median 0.030 px, 96.4% within 1 px. Bounds a little
# beyond. Before the fused conv + GELU (one rounding to bf16 per block instead of two) these were
# 95.7% / 95.0%, max move 3.0 / 4.0 px: two of 94 matches, while on the 10k-match 1472 pair the fused
# path agrees better (99.1% vs 98.9%, p99 2.1 vs 2.3 px). So the maximum is not bounded any more: a
# refined keypoint stays in its 5x5 window at 1/2 resolution (8 px at most), and the largest move of
# one keypoint of 94 (7.8 px) says nothing about the rest; the share within 1 px does.
# On an AMD EPYC (AVX2) torch emulates bf16 and oneDNN refuses the fused op, so each block rounds to
# bf16 twice again: fast kept 92.6%, plus 93.3% with 93.75% of its keypoints within 1 px (7 of 112).
# On an AMD EPYC with AVX-512 BF16 (Zen 4; native bf16 products, fused op probed) fast kept 93.6% (88 of 94),
# plus 88.3% (53 of 60): the 7 it lost all had a confidence below the median (0.04-0.28 against 0.51). With
# 60 matches one match is 1.7 points, so the share is bounded loosely and what must hold everywhere is
# checked instead: every fp32 match at least as confident as the median is kept.
BF16_BOUNDS = {"fast": (0.85, 0.04, 0.92), "plus": (0.85, 0.1, 0.92)}  # min share, max median px, min share <= 1 px


@pytest.mark.parametrize("variant", VARIANTS)
def test_bf16_agrees_with_fp32_on_fixture(topicfm_fixtures: Path, manifest: dict, variant: str) -> None:
    if not hardware.bf16_convolution_runs():
        pytest.skip(f"torch runs no bf16 convolution on this CPU ({hardware.cpu().describe()})")
    model, io = _fixture_model(topicfm_fixtures, manifest, variant)
    model.prepare_for_inference()
    data = {"image0": io["image0"], "image1": io["image1"]}
    with torch.inference_mode():
        ref = model(data, with_topics=False)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(data, with_topics=False)
    index = {(i, j): n for n, (i, j) in enumerate(zip(ref["i_ids"].tolist(), ref["j_ids"].tolist()))}
    pairs = [(index[(i, j)], n) for n, (i, j) in enumerate(zip(out["i_ids"].tolist(), out["j_ids"].tolist())) if (i, j) in index]
    min_share, max_median, min_within_1px = BF16_BOUNDS[variant]
    assert len(pairs) >= min_share * len(index)
    kept = {k for k, _ in pairs}
    confident = {k for k in range(len(index)) if float(ref["mconf"][k]) >= float(ref["mconf"].median())}
    assert confident <= kept, f"{len(confident - kept)} of the {len(confident)} most confident fp32 matches lost in bf16"
    a, b = torch.tensor(pairs).T
    dist = torch.cat([(ref[k][a] - out[k][b]).norm(dim=1) for k in ("mkpts0_f", "mkpts1_f")])
    assert float(dist.median()) <= max_median and float((dist <= 1.0).float().mean()) >= min_within_1px
    assert out["mkpts0_f"].dtype == torch.float32 and out["mconf"].dtype == torch.float32


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS)
def test_topic_maps_only_when_asked(topicfm_fixtures: Path, manifest: dict, variant: str) -> None:
    model, io = _fixture_model(topicfm_fixtures, manifest, variant)
    data = {"image0": io["image0"], "image1": io["image1"]}
    with torch.inference_mode():
        with_topics, without = model(data), model(data, with_topics=False)
    assert "topic_probs0" in with_topics and "topic_probs0" not in without and "topic_probs1" not in without
    assert torch.equal(with_topics["mkpts0_f"], without["mkpts0_f"])
    matcher = load_matcher("topicfm", weights=str(_small_weights(topicfm_fixtures, variant)), variant=variant, max_size=None)
    image0 = (io["image0"][0, 0] * 255).round().byte().numpy()
    assert not {"topics0", "topics1", "topic_theta0", "topic_theta1"} & set(matcher.match(image0, image0))
    assert {"topics0", "topics1", "topic_theta0", "topic_theta1"} <= set(matcher.match(image0, image0, with_topics=True))


def test_precision_setting(topicfm_fixtures: Path) -> None:
    amx = hardware.CpuInfo("test Xeon", frozenset({"avx2", "avx512f", "avx512_bf16", "amx_bf16"}))
    avx2 = hardware.CpuInfo("test EPYC", frozenset({"avx2"}))
    t4 = hardware.CudaInfo("Tesla T4", (7, 5), 15.0)
    with forced(cpu=amx, bf16_convolution=True):
        assert hardware.topicfm_precision("auto", "cpu")[0] == "bf16"
    with forced(cpu=avx2, bf16_convolution=True):
        assert hardware.topicfm_precision("auto", "cpu") == ("fp32", "no native bf16 products on this CPU (AVX2)")
    with forced(cuda=t4):
        assert hardware.topicfm_precision("auto", "cuda")[0] == "fp16"
        assert hardware.topicfm_precision("fp32", "cuda")[0] == "fp32"
    with forced(cpu=avx2, bf16_convolution=True):
        assert hardware.topicfm_precision("bf16", "cpu")[0] == "bf16"  # asked for: runs, emulated
    weights = str(_small_weights(topicfm_fixtures, "fast"))
    with forced(fused_conv_gelu=False, bf16_convolution=True):
        fp32 = load_matcher("topicfm", weights=weights, device="cpu", precision="fp32")
        bf16 = load_matcher("topicfm", weights=weights, device="cpu", precision="bf16")
    assert fp32.signature()["precision"] == "fp32" and bf16.signature()["precision"] == "bf16"
    assert fp32.signature() != bf16.signature()  # different cache keys
    assert all(m.model.backbone.layer0.fused for m in (fp32, bf16))  # prepared for inference by the matcher
