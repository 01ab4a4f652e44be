"""TopicFM-fast / TopicFM+ against the authors' tensors, checkpoint loading, and the matcher wrapper."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from pipeline.matchers import load_matcher
from pipeline.matchers.topicfm import network_size
from pipeline.topicfm import CheckpointMismatchError, WeightsNotFoundError, load_topicfm, save_topic_picture
from pipeline.topicfm.model import TopicFM, default_conf, expected_state_dict_shapes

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


@pytest.mark.parametrize("variant", VARIANTS)
def test_reproduces_authors_outputs(fixture_runs: dict, manifest: dict, variant: str) -> None:
    io, out, _, _ = fixture_runs[variant]
    torch.testing.assert_close(out["conf_matrix"], io["conf_matrix"], atol=1e-5, rtol=0)
    ours, (f0, f1, conf) = _by_cell(out["mkpts0_c"], out["mkpts1_c"], out["mkpts0_f"], out["mkpts1_f"], out["mconf"])
    ref, (rf0, rf1, rconf) = _by_cell(io["mkpts0_c"], io["mkpts1_c"], io["mkpts0_f"], io["mkpts1_f"], io["mconf"])
    assert len(ref) == manifest[f"topicfm_{variant}"]["n_coarse_matches"]
    assert ours == ref
    torch.testing.assert_close(f0, rf0, atol=1e-3, rtol=0)
    torch.testing.assert_close(f1, rf1, atol=1e-3, rtol=0)
    torch.testing.assert_close(conf, rconf, atol=1e-4, rtol=0)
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
