"""Time-budget decisions: pure logic, elapsed times passed explicitly."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.layout import Row, SceneInput
from pipeline.run.budget import LEVELS, TimeBudget, degrade, scene_work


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


def test_scene_work_counts_exhaustive_or_retrieval_pairs_plus_images() -> None:
    assert scene_work(10, {"strategies": ["exhaustive"]}) == 45 + 10
    assert scene_work(10, {"strategies": ["retrieval"], "exhaustive_below": 20, "retrieval": {"top_k": 5}}) == 45 + 10
    assert scene_work(100, {"strategies": ["retrieval"], "exhaustive_below": 20, "retrieval": {"top_k": 5}}) == 500 + 100


def test_full_config_without_measurement_and_when_time_is_plentiful(config: dict) -> None:
    budget = TimeBudget(3600, {"d/a": 10, "d/b": 10})
    assert budget.plan(scene("a", 10), config, 0.0) == config  # nothing measured yet: full config
    # a took 55 s for 55 units: 1 s/unit; b (55 units) has the whole remaining hour
    assert budget.plan(scene("b", 10), config, 55.0) == config
    assert budget.rate == pytest.approx(1.0)
    assert [d.level for d in budget.decisions] == ["full", "full"]


def test_scene_that_would_overrun_its_share_is_degraded_and_changes_are_logged(config: dict, caplog) -> None:
    budget = TimeBudget(1000, {"d/a": 10, "d/b": 10, "d/c": 10})
    budget.plan(scene("a", 10), config, 0.0)
    # a: 55 units in 500 s -> ~9.1 s/unit; b's share is 500 * 55 / 110 = 250 s, full estimate 500 s,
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
    budget = TimeBudget(10_000, {"d/a": 10, "d/b": 10, "d/c": 10}, seconds_per_unit=100.0)
    budget.plan(scene("a", 10), config, 0.0)  # prior 5500 s > share 3333 s -> degraded
    level = budget.decisions[0].level
    cost = next(lv.cost for lv in LEVELS if lv.name == level)
    assert level != "full"
    budget.plan(scene("b", 10), config, 55.0 * cost)  # it took exactly 1 s per full-config unit
    assert budget.rate == pytest.approx(1.0)
    assert budget.decisions[-1].level == "full"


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
    budget.record("d/a", 50.0)  # matched in an earlier stage-by-stage run
    assert budget.rate is None  # not measured in this run yet
    budget.plan(scene("a", 10), config, 0.0)
    budget.plan(scene("b", 10), config, 5.0)  # cached stages: only 5 s in this run
    assert budget.rate == pytest.approx(55.0 / 55.0)
