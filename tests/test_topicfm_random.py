"""TopicFM's network and matcher wrapper run on a fresh clone: random published-width weights, no fixtures."""

from __future__ import annotations

import numpy as np

from pipeline.config import defaults
from pipeline.matchers import load_matcher
from pipeline.matchers.base import FeatureMatcher, Matcher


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
