"""Pair selection: exhaustive / retrieval / prematch / topics, the pairs file, and reconstruction on retrieval pairs.

Ground truth is the synthetic scene's exact covisibility. At 60 views (a full ring, 6 degrees apart)
the shared ground plane and perimeter walls make 47% of all pairs overlap by >= 0.2 (even views 90
degrees apart), so "keeps <= 40% of the pairs" and "recalls 95% of those" cannot both hold; the
recall test uses overlap >= 0.5 (views up to ~45 degrees apart, both sharing half their pixels),
the pairs an SfM pair graph needs; the benchmark reports recall at lower overlaps too.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import defaults, load_config
from pipeline.io.pairs_file import read_pairs, write_pairs
from pipeline.matchers import topicfm as topicfm_matcher
from pipeline.pairing import pairs_from_similarity, select_pairs
from pipeline.pairing.prematch import prematch_pairs
from pipeline.run.runner import run
from pipeline.synth import SynthScene, covisible_pairs, make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

RING = 60
STRONG_OVERLAP = 0.5


def pairs_conf(*overrides: str) -> dict:
    """The default ``pairs`` section with overrides (``strategies=[retrieval]`` etc.)."""
    return load_config(None, [f"pairs.{o}" for o in overrides])["pairs"]


def is_connected(names: list[str], pairs: list[tuple[str, str]]) -> bool:
    """True when the pair graph over ``names`` has one component."""
    adjacency: dict[str, set[str]] = {n: set() for n in names}
    for a, b in pairs:
        adjacency[a].add(b)
        adjacency[b].add(a)
    seen, stack = {names[0]}, [names[0]]
    while stack:
        for m in adjacency[stack.pop()] - seen:
            seen.add(m)
            stack.append(m)
    return len(seen) == len(names)


def degrees(names: list[str], pairs: list[tuple[str, str]]) -> dict[str, int]:
    """Number of partners of every image."""
    out = dict.fromkeys(names, 0)
    for a, b in pairs:
        out[a] += 1
        out[b] += 1
    return out


@pytest.fixture(scope="module")
def ring(tmp_path_factory: pytest.TempPathFactory) -> tuple[SynthScene, dict[tuple[str, str], float]]:
    """60 views on a full ring and the overlap of every pair."""
    scene = make_scene(tmp_path_factory.mktemp("ring"), n_images=RING, seed=0)
    return scene, {(a, b): o for a, b, o in covisible_pairs(scene, min_overlap=0.0)}


@pytest.fixture(scope="module")
def arc(tmp_path_factory: pytest.TempPathFactory) -> tuple[SynthScene, dict[tuple[str, str], float]]:
    """24 views along a 230-degree arc (10 degrees apart) and the overlap of every pair."""
    scene = make_scene(tmp_path_factory.mktemp("arc"), n_images=24, seed=0)
    return scene, {(a, b): o for a, b, o in covisible_pairs(scene, min_overlap=0.0)}


def test_retrieval_keeps_few_pairs_but_the_overlapping_ones_and_a_connected_graph(ring) -> None:
    scene, overlap = ring
    conf = pairs_conf("strategies=[retrieval]")
    pairs, counts = select_pairs(scene.image_dir, scene.names, conf)
    total = RING * (RING - 1) // 2
    assert counts == {"retrieval": len(pairs)}
    assert len(pairs) <= 0.4 * total, len(pairs)
    strong = {p for p, o in overlap.items() if o >= STRONG_OVERLAP}
    recall = len(strong & set(pairs)) / len(strong)
    assert recall >= 0.95, recall
    assert min(degrees(scene.names, pairs).values()) >= conf["retrieval"]["min_pairs_per_image"]
    assert is_connected(scene.names, pairs)


def test_reconstruction_on_retrieval_pairs_registers_every_image_and_caches_pairs(ring, tmp_path: Path) -> None:
    scene, _ = ring
    config = load_config("configs/fast_cpu.yaml", ["matcher.sift.max_keypoints=2000", "pairs.strategies=[retrieval]"])
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    summary = run(scene.root, out, config, work=work)
    (result,) = summary.scenes
    assert result.error is None, result
    assert result.status["pairs"] == "computed"
    assert result.pairs <= 0.4 * RING * (RING - 1) // 2
    assert result.registered == RING, result
    pairs_file = work / scene.dataset / scene.scene / "pairs.txt"
    before = pairs_file.read_bytes()
    again = run(scene.root, tmp_path / "again.csv", config, work=work, stop_after="pairs")
    assert again.scenes[0].status["pairs"] == "cached"
    assert pairs_file.read_bytes() == before


def test_disjoint_clusters_are_joined_by_their_most_similar_pair() -> None:
    rng = np.random.default_rng(0)
    names = [f"{i:02d}.jpg" for i in range(12)]
    # Two clusters of 6 images in orthogonal halves of the descriptor space.
    desc = np.zeros((12, 8))
    desc[:6, :4] = 1.0 + 0.1 * rng.random((6, 4))
    desc[6:, 4:] = 1.0 + 0.1 * rng.random((6, 4))
    desc[2, 4] = 0.3  # image 02 leans a little towards the second cluster, most of all towards 09
    desc[9, :4] += 0.05
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    sim = desc @ desc.T
    pairs = pairs_from_similarity(names, sim, top_k=3, min_similarity=0.5, min_pairs_per_image=2)
    cross = [(a, b) for a, b in pairs if (a < "06") != (b < "06")]
    assert cross == [("02.jpg", "09.jpg")]
    assert is_connected(names, pairs)
    # Without the guarantee the threshold would have kept the clusters apart.
    assert all(sim[i, j] < 0.5 for i in range(6) for j in range(6, 12))


def test_min_pairs_per_image_is_honoured_whatever_the_threshold() -> None:
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(10, 16))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    names = [f"{i}.png" for i in range(10)]
    pairs = pairs_from_similarity(names, desc @ desc.T, top_k=5, min_similarity=0.99, min_pairs_per_image=3)
    assert min(degrees(names, pairs).values()) >= 3
    assert is_connected(names, pairs)
    loose = pairs_from_similarity(names, desc @ desc.T, top_k=5, min_similarity=-1.0, min_pairs_per_image=3)
    assert len(loose) > len(pairs)


def test_exhaustive_below_the_threshold(arc) -> None:
    scene, _ = arc
    names = scene.names[:12]
    pairs, counts = select_pairs(scene.image_dir, names, pairs_conf("strategies=[retrieval]"))
    assert counts == {"exhaustive": 66} and len(pairs) == 66
    pairs, counts = select_pairs(scene.image_dir, scene.names, pairs_conf("strategies=[retrieval]", "exhaustive_below=30"))
    assert counts == {"exhaustive": 276}


def test_pairs_file_is_deterministic_and_written_atomically(arc, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene, _ = arc
    conf = pairs_conf("strategies=[retrieval]", "exhaustive_below=0")
    first, second = tmp_path / "a.txt", tmp_path / "b.txt"
    write_pairs(first, select_pairs(scene.image_dir, scene.names, conf)[0])
    write_pairs(second, select_pairs(scene.image_dir, list(reversed(scene.names)), conf)[0])
    assert first.read_bytes() == second.read_bytes()
    pairs = read_pairs(first)
    assert pairs == sorted(pairs) and all(a < b for a, b in pairs) and len(pairs) < 276

    def crash(*args: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        write_pairs(first, [("x.png", "y.png")])
    assert first.read_bytes() == second.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_prematch_keeps_overlapping_pairs_and_drops_the_others(arc) -> None:
    scene, overlap = arc
    kept = set(prematch_pairs(scene.image_dir, scene.names, pairs_conf()["prematch"]))
    strong = {p for p, o in overlap.items() if o >= STRONG_OVERLAP}
    assert len(strong & kept) >= 0.95 * len(strong), (len(strong & kept), len(strong))
    assert not {p for p in kept if overlap[p] < 0.1}
    assert len(kept) < 0.6 * len(overlap)


class FakeTopicFM:
    """Stand-in TopicFM: image k's topic distribution favours topic k // 4 (groups of 4 images)."""

    def __init__(self, **conf: object) -> None:
        self.calls = 0

    def image_topics(self, image: np.ndarray) -> np.ndarray:
        theta = np.full(6, 0.02)
        theta[self.calls // 4] = 0.9
        self.calls += 1
        return theta / theta.sum()


def test_topics_pairs_images_sharing_topics(arc, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(topicfm_matcher, "TopicFMMatcher", FakeTopicFM)
    weights = tmp_path / "fake.ckpt"
    weights.write_bytes(b"stand-in")
    scene, _ = arc
    pairs, counts = select_pairs(
        scene.image_dir, scene.names, pairs_conf("strategies=[topics]", "topics.top_k=3"),
        {**defaults("matcher.topicfm"), "weights": str(weights), "device": "cpu"},
    )
    within = [(a, b) for a, b in pairs if int(a[:4]) // 4 == int(b[:4]) // 4]
    assert counts == {"topics": len(pairs)}
    assert len(within) == 6 * 6  # every pair inside each group of 4 images
    assert len(pairs) - len(within) == 5  # plus the 5 links that connect the 6 groups
    assert is_connected(scene.names, pairs)


def test_topics_without_weights_is_skipped_with_a_warning(arc, caplog: pytest.LogCaptureFixture) -> None:
    scene, _ = arc
    names = scene.names[:21]
    with caplog.at_level(logging.WARNING, logger="pipeline.pairing"):
        pairs, counts = select_pairs(
            scene.image_dir, names, pairs_conf("strategies=[topics,retrieval]"),
            {**defaults("matcher.topicfm"), "weights": "missing.ckpt"}
        )
    assert counts == {"retrieval": len(pairs)}
    assert "'topics' skipped" in caplog.text and "missing.ckpt" in caplog.text


def test_topics_and_the_matcher_agree_on_where_topicfm_comes_from(tmp_path: Path) -> None:
    from pipeline.matchers.provider import MatcherProvider, topicfm_source
    from pipeline.pairing.topics import topicfm_available

    present = tmp_path / "w.ckpt"
    present.write_bytes(b"x")
    base = defaults("matcher.topicfm")
    cases = {  # (weights, random_init) -> source
        (str(present), False): "weights", (str(present), True): "weights",
        (None, True): "random", (None, False): None,
        ("missing.ckpt", True): None,  # a named file that is missing is never replaced by random weights
        ("missing.ckpt", False): None,
    }
    for (weights, random_init), expected in cases.items():
        tconf = {**base, "weights": weights, "random_init": random_init}
        assert topicfm_source(tconf) == expected and topicfm_available(tconf) == (expected is not None)
    from pipeline.config import with_values
    from pipeline.matchers.provider import WeightsError

    named = {"matcher.name": "topicfm", "matcher.topicfm.weights": "missing.ckpt", "matcher.topicfm.random_init": True}
    config = with_values(load_config(None, []), named)  # as a config file names them
    assert MatcherProvider(config).get().name == "sift"  # the matcher falls back the same way
    for asked in (["matcher.name=topicfm"], ["matcher.topicfm.weights=missing.ckpt"]):  # asked for on the command line
        with pytest.raises(WeightsError, match="missing.ckpt.*asked for with"):
            MatcherProvider(with_values(load_config(None, asked), named)).get()


def test_unknown_strategy_or_key_is_a_clear_error(arc) -> None:
    scene, _ = arc
    with pytest.raises(ValueError, match="pairs.strategies=.*netvlad.*must be a list of exhaustive"):
        pairs_conf("strategies=[netvlad]")  # refused by load_config before anything runs
    conf = pairs_conf()
    conf["strategies"] = ["netvlad"]
    with pytest.raises(ValueError, match="pairs.strategies=.*netvlad.*must be a list of"):
        select_pairs(scene.image_dir, scene.names, conf)
    conf = pairs_conf()
    conf["retrieval"]["topk"] = 3  # a typo that bypassed load_config's validation
    with pytest.raises(ValueError, match="unknown config key.*pairs.retrieval.topk"):
        select_pairs(scene.image_dir, scene.names, conf)
