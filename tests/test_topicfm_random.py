"""TopicFM's network and matcher wrapper run on a fresh clone: random published-width weights, no fixtures."""

from __future__ import annotations

import numpy as np

from pipeline.config import defaults
from pipeline.matchers import load_matcher
from pipeline.matchers.base import FeatureMatcher, Matcher
from tests.hardware_helpers import forced


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1), dtype=np.uint8)
    return np.kron(small, np.ones((8, 8), np.uint8))[:h, :w]


def test_random_init_topicfm_matches_two_images_in_original_pixels() -> None:
    conf = {**defaults("matcher.topicfm"), "weights": None, "random_init": True, "device": "cpu", "max_size": 320,
            "match_threshold": 0.0}
    matcher = load_matcher("topicfm", **conf)
    assert isinstance(matcher, Matcher) and not isinstance(matcher, FeatureMatcher)
    image0 = _texture(300, 400, 0)
    image1 = image0.copy()  # random weights rarely agree on different images; an image and its copy do
    out = matcher.match(image0, image1)
    assert set(out) >= {"keypoints0", "keypoints1", "confidence"}
    assert "topics0" not in out  # topic maps only when asked for
    n = len(out["confidence"])
    assert out["keypoints0"].shape == (n, 2) and out["keypoints1"].shape == (n, 2) and n > 0
    assert out["keypoints0"].dtype == np.float32 and out["confidence"].dtype == np.float32
    for kp in (out["keypoints0"], out["keypoints1"]):  # original 400x300 pixels, not the network's 320x240
        assert kp.min() >= -0.5 and kp[:, 0].max() <= 399.5 and kp[:, 1].max() <= 299.5
    again = matcher.match(image0, image1)
    np.testing.assert_array_equal(out["keypoints0"], again["keypoints0"])  # deterministic
    assert matcher.signature()["weights"] == "random_init(seed=0)"


def test_fused_conv_gelu_equals_conv_then_gelu(monkeypatch) -> None:
    import torch
    import torch.nn.functional as F

    import pipeline.topicfm.backbone as backbone
    from pipeline.infra import hardware

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 16, 24, 30, generator=gen).contiguous(memory_format=torch.channels_last)
    w = (torch.randn(32, 16, 3, 3, generator=gen) * 0.2).contiguous(memory_format=torch.channels_last)
    b = torch.randn(32, generator=gen)
    for stride, pad in (((1, 1), (1, 1)), ((2, 2), (1, 1)), ((1, 1), (0, 0))):
        expected = F.gelu(F.conv2d(x, w, b, stride, pad))
        got = backbone.conv_gelu(x, w, b, stride, pad)
        assert got.shape == expected.shape
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
        if hardware.bf16_convolution_runs():
            # follows the autocast like F.conv2d: fused where oneDNN runs bf16 here, the plain path elsewhere
            for fused in (True, False) if hardware.fused_conv_gelu_runs(torch.bfloat16) else (False,):
                with forced(fused_conv_gelu=fused), torch.autocast("cpu", dtype=torch.bfloat16):
                    low = backbone.conv_gelu(x, w, b, stride, pad)
                assert low.dtype == torch.bfloat16
                torch.testing.assert_close(low.float(), expected, atol=0.05, rtol=0.02)
    with forced(fused_conv_gelu=False):  # a dtype oneDNN refuses here: plain path, same values
        torch.testing.assert_close(backbone.conv_gelu(x, w, b, (1, 1), (1, 1)), F.gelu(F.conv2d(x, w, b, 1, 1)))
    monkeypatch.setattr(backbone, "_CONV_GELU", None)  # a build without the fused op: plain path, same values
    torch.testing.assert_close(backbone.conv_gelu(x, w, b, (1, 1), (1, 1)), F.gelu(F.conv2d(x, w, b, 1, 1)))


def test_fine_refinement_in_chunks_equals_one_call(monkeypatch) -> None:
    import torch

    import pipeline.topicfm.model as model_module
    from pipeline.topicfm.model import TopicFM, default_conf

    torch.manual_seed(0)
    model = TopicFM(default_conf("fast")).eval()
    gen = torch.Generator().manual_seed(1)
    win0, win1 = torch.randn(40, 25, 128, generator=gen), torch.randn(40, 25, 128, generator=gen)
    with torch.inference_mode():
        monkeypatch.setattr(model_module, "FINE_CHUNK", 10**6)
        whole = model._refine(win0, win1, 5)
        monkeypatch.setattr(model_module, "FINE_CHUNK", 7)  # 6 chunks, the last one partial
        chunked = model._refine(win0, win1, 5)
    assert [t.shape[0] for t in chunked] == [40, 40, 40]
    assert float(whole[0].abs().max()) > 0.1  # offsets really vary
    for got, expected in zip(chunked, whole):
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
