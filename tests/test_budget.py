"""Time-budget decisions: pure logic, elapsed times passed explicitly."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.layout import Row, SceneInput
from pipeline.run.budget import LEVELS, UNMEASURED_MARGIN, TimeBudget, degrade
from pipeline.run.cost import predict_scene


def scene(name: str, n: int) -> SceneInput:
    """A scene of ``n`` images (the budget only reads its key and names)."""
    rows = [Row(f"d/{name}/images/{i:03d}.png", "d", name, f"{i:03d}.png") for i in range(n)]
    return SceneInput("d", name, Path("/nonexistent"), rows)


PINNED = [  # the values the expectations below are computed from, whatever the config files say today
    "pairs.strategies=[exhaustive]", "pairs.exhaustive_below=20", "pairs.retrieval.top_k=10", "matcher.name=topicfm",
    "matcher.topicfm.max_size=1472", "matcher.sift.max_size=1600", "matcher.sift.max_keypoints=8000",
]


@pytest.fixture
def config() -> dict:
    return load_config("configs/kaggle.yaml", PINNED)


def test_the_prediction_grows_with_images_pairs_and_pixels(config: dict) -> None:
    retrieval = load_config("configs/kaggle.yaml", [*PINNED, "pairs.strategies=[retrieval]", "matcher.name=sift"])
    small, large = predict_scene(10, 0.3, config), predict_scene(10, 3.0, config)
    assert small.pairs == 45 and large.total > small.total  # exhaustive below 20 images; bigger images cost more
    assert predict_scene(100, 0.3, retrieval).pairs < 100 * 10  # top_k 10 per image, pairs shared by both sides
    # incremental mapping grows faster than the images; in parts (above partition.above) the parts grow linearly
    whole = load_config("configs/kaggle.yaml", [*PINNED, "pairs.strategies=[retrieval]", "mapping.partition.above=0"])
    m400, m800 = predict_scene(400, 0.3, whole).mapping, predict_scene(800, 0.3, whole).mapping
    assert m800 / m400 > 2.4
    parted = load_config("configs/kaggle.yaml", [*PINNED, "pairs.strategies=[retrieval]", "mapping.partition.above=300"])
    p400, p800 = predict_scene(400, 0.3, parted).mapping, predict_scene(800, 0.3, parted).mapping
    assert 2.0 < p800 / p400 < m800 / m400 and p800 < m800
    # just above partition.above with parts larger than the scene: one part and a join, never half a part
    one = [[*PINNED, "pairs.strategies=[retrieval]", "mapping.partition.above=50", f"mapping.partition.max_images={m}"]
           for m in (150, 1000)]
    assert len({predict_scene(60, 0.3, load_config("configs/kaggle.yaml", sets)).mapping for sets in one}) == 1


def test_full_config_without_measurement_and_when_time_is_plentiful(config: dict) -> None:
    budget = TimeBudget(3600, {"d/a": 10, "d/b": 10})
    assert budget.plan(scene("a", 10), config, 0.0) == config  # nothing measured yet: full config
    # a took 55 s for 55 units: 1 s/unit; b (55 units) has the whole remaining hour
    work = budget.work("d/a", config)
    assert budget.plan(scene("b", 10), config, work) == config  # a took what was predicted
    assert budget.correction == pytest.approx(1.0)
    assert [d.level for d in budget.decisions] == ["full", "full"]


def test_scene_that_would_overrun_its_share_is_degraded_and_changes_are_logged(config: dict, caplog) -> None:
    budget = TimeBudget(1000, {"d/a": 10, "d/b": 10, "d/c": 10}, correction=1e-6)
    budget.plan(scene("a", 10), config, 0.0)
    # a took 500 s; b (the same prediction) has a share of 500 * 1 / 2 = 250 s, full estimate 500 s,
    # "reduced" (0.5625) 281 s is too much, "low" (0.25) 125 s fits.
    with caplog.at_level("WARNING", logger="pipeline.run.budget"):
        b = budget.plan(scene("b", 10), config, 500.0)
    decision = budget.decisions[-1]
    assert decision.level == "low"
    assert decision.share == pytest.approx(250.0)
    assert b["matcher"]["topicfm"]["max_size"] == 736  # 1472 * 0.5
    assert b["matcher"]["sift"]["max_size"] == 800
    assert b["matcher"]["sift"]["max_keypoints"] == 4000
    assert b["pairs"]["retrieval"]["top_k"] == 5
    assert b["matcher"]["name"] == "topicfm"
    assert "matcher.topicfm.max_size 1472 -> 736" in caplog.text
    assert config["matcher"]["topicfm"]["max_size"] == 1472  # the run's config is not modified


def test_measurement_is_normalised_by_the_level_cost(config: dict) -> None:
    budget = TimeBudget(10_000, {"d/a": 10, "d/b": 10, "d/c": 10})
    work = budget.work("d/a", config)
    budget = TimeBudget(10_000, {"d/a": 10, "d/b": 10, "d/c": 10}, correction=2 * UNMEASURED_MARGIN * 3334 / work)
    budget.plan(scene("a", 10), config, 0.0)  # prior estimate over twice the share of 3333 s -> degraded
    level = budget.decisions[0].level
    cost = next(lv.cost for lv in LEVELS if lv.name == level)
    assert level != "full"
    budget.plan(scene("b", 10), config, work * cost)  # it took exactly what was predicted at its level
    assert budget.correction == pytest.approx(1.0)
    assert budget.decisions[-1].level == "full"
    assert budget.decisions[0].took == pytest.approx(work * cost) and budget.decisions[0].predicted > work


def test_nearly_out_of_time_gives_the_cheapest_config(config: dict) -> None:
    budget = TimeBudget(600, {"d/a": 5, "d/b": 50}, reserve_seconds=120)
    budget.plan(scene("a", 5), config, 0.0)
    cheap = budget.plan(scene("b", 50), config, 500.0)
    assert budget.decisions[-1].level == "minimal"
    assert cheap["matcher"]["name"] == "sift"
    assert cheap["matcher"]["sift"]["max_size"] == 576  # 1600 * 0.35, rounded to 32
    assert cheap["matcher"]["sift"]["max_keypoints"] == 2800
    assert cheap["pairs"]["retrieval"]["top_k"] == 4  # round(10 * 0.35)
    # past the deadline too: still a config (the runner writes fallback rows for what fails)
    budget.plan(scene("c", 5), config, 900.0)
    assert budget.decisions[-1].level == "minimal"
    assert budget.decisions[-1].share == 0.0


def test_exhaustive_below_lowered_only_when_another_strategy_is_configured(config: dict) -> None:
    low = next(lv for lv in LEVELS if lv.name == "low")
    _, changes = degrade(config, low)
    assert "pairs.exhaustive_below" not in changes  # strategies: [exhaustive]
    retrieval = load_config("configs/kaggle.yaml", [*PINNED, "pairs.strategies=[retrieval]"])
    out, changes = degrade(retrieval, low)
    assert changes["pairs.exhaustive_below"] == (20, 10) and out["pairs"]["exhaustive_below"] == 10


def test_decisions_are_deterministic_and_tabulated(config: dict) -> None:
    def decide() -> tuple[list[str], str]:
        budget = TimeBudget(1000, {"d/a": 10, "d/b": 10, "d/c": 10})
        for name, t in [("a", 0.0), ("b", 500.0), ("c", 700.0)]:
            budget.plan(scene(name, 10), config, t)
        return [d.describe() for d in budget.decisions], budget.table()

    first, table = decide()
    assert decide() == (first, table)
    assert table.count("\n") == 2 + 3 - 1
    assert "| d/b | low |" in table


def test_time_recorded_before_the_run_counts_for_the_measured_rate(config: dict) -> None:
    budget = TimeBudget(1000, {"d/a": 10, "d/b": 10})
    work = budget.work("d/a", config)
    budget.record("d/a", work - 5.0)  # matched in an earlier stage-by-stage run
    assert not budget.measured and budget.correction == 1.0  # not measured in this run yet: the prior
    budget.plan(scene("a", 10), config, 0.0)
    budget.plan(scene("b", 10), config, 5.0)  # cached stages: only 5 s in this run
    assert budget.correction == pytest.approx(1.0)


def test_units_of_larger_images_get_a_larger_share(config: dict, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    from pipeline.run.cost import mean_megapixels, unit_megapixels

    for name, (w, h) in (("small", (320, 240)), ("large", (2400, 1800))):
        for i in range(3):
            (tmp_path / name).mkdir(exist_ok=True)
            cv2.imwrite(str(tmp_path / name / f"{i}.png"), np.zeros((h, w), np.uint8))
    small = SceneInput("d", "small", tmp_path / "small", [Row(f"{i}.png", "d", "small", f"{i}.png") for i in range(3)])
    large = SceneInput("d", "large", tmp_path / "large", [Row(f"{i}.png", "d", "large", f"{i}.png") for i in range(3)])
    sizes = unit_megapixels([small, large])
    assert sizes == {"d/small": pytest.approx(0.0768), "d/large": pytest.approx(4.32)}
    assert mean_megapixels([tmp_path / "missing.png"]) == 0.3  # unreadable: the default, never an error
    budget = TimeBudget(1000, {"d/small": 3, "d/large": 3}, megapixels=sizes)
    budget.plan(small, config, 0.0)
    assert budget.decisions[0].share < 500  # the other unit's images cost more: it keeps more of the time
