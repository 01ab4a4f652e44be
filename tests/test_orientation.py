"""Images stored turned by 90/180/270 degrees: found from SIFT keypoint orientations, matched upright by
matchers that are not rotation invariant, with keypoints (and so poses) in the stored image frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.io.images import upright, upright_to_stored
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.stages.orientation import detect, relative_turns, solve_turns
from pipeline.synth import make_scene

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=2000", "matcher.sift.max_size=640", "mapping.num_threads=1"]


def test_relative_turns_reads_the_dominant_quarter_turn() -> None:
    rng = np.random.default_rng(0)
    a0 = rng.uniform(0, 360, 200)
    for k in range(4):
        a1 = np.mod(a0 - 90 * k + rng.normal(0, 8, 200), 360)  # np.rot90 by k lowers OpenCV angles by 90 k
        a1[:40] = rng.uniform(0, 360, 40)  # a fifth of wrong matches
        turn, agreement = relative_turns(a0, a1)
        assert turn == k and 0.75 < agreement < 0.9
    assert relative_turns(np.zeros(0), np.zeros(0)) == (0, 0.0)


def test_turns_are_solved_along_the_strongest_relations_and_most_images_stay_upright() -> None:
    names = ["a", "b", "c", "d", "e"]
    truth = {"a": 0, "b": 0, "c": 1, "d": 0, "e": 3}
    relations = {(x, y): ((truth[y] - truth[x]) % 4, 0.95, 100) for x, y in
                 [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")]}
    relations[("a", "d")] = (2, 0.75, 30)  # a wrong, weaker relation: loses to the tree of strong ones
    relations[("b", "e")] = (1, 0.3, 200)  # many inliers but no agreement: ignored
    assert solve_turns(names, relations, 20, 0.7) == truth
    assert solve_turns(names + ["alone"], relations, 20, 0.7)["alone"] == 0


@pytest.mark.parametrize("degrees", [0, 90, 180, 270])
def test_upright_and_back_are_exact(degrees: int) -> None:
    rng = np.random.default_rng(degrees)
    up = np.zeros((30, 50), np.int32)
    points = np.column_stack([rng.integers(0, 50, 20), rng.integers(0, 30, 20)])
    up[points[:, 1], points[:, 0]] = np.arange(1, 21)
    stored = np.rot90(up, degrees // 90)  # how the image was stored
    assert np.array_equal(upright(stored, degrees), up)
    mapped = upright_to_stored(points.astype(np.float32), degrees, (stored.shape[1], stored.shape[0]))
    assert np.array_equal(stored[mapped[:, 1].astype(int), mapped[:, 0].astype(int)], np.arange(1, 21))


@pytest.mark.slow
def test_detection_finds_every_turned_view_and_no_other(tmp_path: Path) -> None:
    turned = make_scene(tmp_path / "t", n_images=12, seed=2, size=(320, 240), rotate_views=0.4)
    plain = make_scene(tmp_path / "p", n_images=8, seed=3, size=(320, 240))
    conf = load_config(None, [])["orientation"]
    pairs = [(a, b) for i, a in enumerate(turned.names) for b in turned.names[i + 1:]]
    found = detect(turned.image_dir, turned.names, pairs, conf)
    assert len(turned.rotation_deg) >= 4
    assert found == {n: turned.rotation_deg.get(n, 0) for n in turned.names}
    pairs = [(a, b) for i, a in enumerate(plain.names) for b in plain.names[i + 1:]]
    assert set(detect(plain.image_dir, plain.names, pairs, conf).values()) == {0}


@pytest.mark.slow
def test_a_matcher_that_is_not_rotation_invariant_matches_turned_views_upright(tmp_path: Path) -> None:
    scene = make_scene(tmp_path / "data", n_images=12, seed=4, size=(320, 240), rotate_views=0.3)
    assert len(scene.rotation_deg) >= 3
    upright_sift = [*FAST, "matcher.sift.upright=true"]
    scores, registered = {}, {}
    for name, extra in (("detect", []), ("no-detect", ["orientation.detect=false"])):
        out = tmp_path / f"{name}.csv"
        summary = run(tmp_path / "data", out, load_config(None, [*upright_sift, *extra]), tmp_path / name)
        registered[name] = summary.scenes[0].registered
        scores[name] = evaluate(scene.labels_csv, scene.thresholds_csv, out, metric="imc2023")["mean"]
    turned = (tmp_path / "detect/synthetic/box-scene/orientation.json").read_text()
    assert all(n in turned for n in scene.rotation_deg)
    assert registered["detect"] == 12 and scores["detect"] >= 0.95
    assert registered["no-detect"] <= 12 - len(scene.rotation_deg) and scores["no-detect"] < scores["detect"]
