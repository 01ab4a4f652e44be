"""A run that runs out of time keeps what it computed: the time budget runs out at each stage in turn
(pairs, matching, verification, mapping), on a clock the test moves, and every row is written: the pairs
matched are verified, the pairs verified are mapped, and a unit with nothing gets fallback rows, never
an exception."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.infra import deadline as deadline_module
from pipeline.infra.deadline import MAPPING_FLOOR_S, MIN_MAPPING_S, Deadline
from pipeline.run.budget import BudgetError, TimeBudget, budget_seconds
from pipeline.run.runner import run
from pipeline.stages import database, matches, verification
from pipeline.synth import make_scene
from tests.cli_helpers import IDENTITY, cli, registered_rows, scene_images

FAST = ["matcher.name=sift", "matcher.sift.max_keypoints=1500", "matcher.sift.max_size=640", "mapping.num_threads=1",
        "pairs.strategies=[exhaustive]"]
N_IMAGES = 8


class Clock:
    """A clock the test moves by hand (seconds)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


# --- the arithmetic -------------------------------------------------------------------------------------------

def test_matching_stops_first_and_leaves_time_to_verify_and_map() -> None:
    clock = Clock()
    d = Deadline.after(100.0, clock)
    assert d.matching_end == pytest.approx(clock.now + 70.0)  # 30% kept for verification and mapping
    short = Deadline.after(10.0, clock)
    assert short.matching_end == pytest.approx(clock.now + 5.0)  # a short share keeps half
    long = Deadline.after(1000.0, clock)
    assert long.matching_end == pytest.approx(clock.now + 700.0)
    clock.now += 71.0
    assert d.matching_past() and not d.past()


def test_a_mapping_near_or_past_the_end_is_still_given_time_but_bounded() -> None:
    clock = Clock()
    d = Deadline.after(100.0, clock)
    assert d.mapping_seconds() == pytest.approx(100.0)
    clock.now += 90.0  # 10 s left: a mapping gets MIN_MAPPING_S
    assert d.mapping_seconds() == pytest.approx(MIN_MAPPING_S)
    clock.now += 15.0  # 5 s past the end: what is left of MIN_MAPPING_S after the end
    assert d.mapping_seconds() == pytest.approx(MIN_MAPPING_S - 5.0)
    clock.now += 1000.0  # long past: the floor, so COLMAP still returns the models it has
    assert d.mapping_seconds() == pytest.approx(MAPPING_FLOOR_S)


@pytest.mark.parametrize("hours", ["nan", "inf", "-inf", "0", "-1", "abc", "", None])
def test_a_budget_must_be_a_positive_finite_number(hours: object) -> None:
    with pytest.raises(BudgetError, match="number of hours"):
        budget_seconds(hours, "PIPELINE_BUDGET_HOURS")
    assert budget_seconds("0.5") == 1800.0 and budget_seconds(2) == 7200.0


# --- a real run, the budget running out at each stage -----------------------------------------------------------

@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pressure")
    make_scene(root, n_images=N_IMAGES, seed=0, size=(320, 240))
    return root


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


WHERE = {"matches": (matches, "match_pair"), "verification": (verification, "estimate_fundamental"),
         "database": (database, "build_database")}  # the call each stage makes per unit of its work


def tick(monkeypatch: pytest.MonkeyPatch, module: object, name: str, clock: Clock, seconds: float) -> None:
    """Make every call of ``module.name`` move ``clock`` on by ``seconds`` first."""
    original = getattr(module, name)

    def slower(*args, **kwargs):
        clock.now += seconds
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, slower)


def _run_out(scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str, seconds: float):
    """One run with a 100 s budget on the test's clock, which jumps by ``seconds`` at each call of the
    stage ``where`` (pairs: no budget left at all when the scene starts)."""
    clock = Clock()
    if where in WHERE:
        module, name = WHERE[where]
        tick(monkeypatch, module, name, clock, seconds)
    total = 0.0 if where == "pairs" else 100.0
    budget = TimeBudget(total, {"synthetic/box-scene": N_IMAGES}, reserve_seconds=0.0, clock=clock)
    out = tmp_path / "submission.csv"
    summary = run(scene, out, load_config(None, FAST), tmp_path / "work", budget=budget)
    return summary, out


@pytest.mark.slow
def test_out_of_time_before_the_scene_gives_fallback_rows_not_an_exception(scene: Path, tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    summary, out = _run_out(scene, tmp_path, monkeypatch, "pairs", 0.0)
    (unit,) = summary.units
    assert unit.error is None and unit.pairs == N_IMAGES * (N_IMAGES - 1) // 2 and unit.pairs_matched == 0
    assert unit.partial and summary.degraded()
    rows = _rows(out)
    assert len(rows) == N_IMAGES and all(r["rotation_matrix"] == IDENTITY for r in rows)


@pytest.mark.slow
def test_out_of_time_while_matching_maps_the_pairs_matched(scene: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    summary, out = _run_out(scene, tmp_path, monkeypatch, "matches", 25.0)
    (unit,) = summary.units
    # three pairs fit before 70 s (the matching end of a 100 s share); all three verified and mapped
    assert unit.error is None and unit.pairs_matched == 3 and unit.pairs_verified == 3
    assert unit.status["matches"] == "incomplete" and unit.status["mapping"] in ("computed", "incomplete")
    assert unit.registered >= 3
    matched_images = {"0000.png", "0001.png", "0002.png", "0003.png"}  # the first three exhaustive pairs
    registered = {Path(k).name for k in registered_rows(out)}
    assert len(registered) == unit.registered and registered <= matched_images
    assert len(_rows(out)) == N_IMAGES
    assert any("did not finish" in line for line in summary.degraded())


@pytest.mark.slow
def test_out_of_time_while_verifying_maps_the_pairs_verified(scene: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    summary, out = _run_out(scene, tmp_path, monkeypatch, "verification", 40.0)
    (unit,) = summary.units
    # every pair matched (no time passes there); verification stops past 100 s: three pairs verified
    assert unit.pairs_matched == unit.pairs and unit.pairs_verified == 3
    assert unit.status["verification"] == "incomplete" and unit.registered >= 3
    assert len(registered_rows(out)) == unit.registered and len(_rows(out)) == N_IMAGES


@pytest.mark.slow
def test_out_of_time_before_mapping_still_maps_for_the_floor_and_writes_the_rows(scene: Path, tmp_path: Path,
                                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    given = []
    original = deadline_module.Deadline.mapping_seconds

    def recorded(self: Deadline) -> float:
        given.append(original(self))
        return given[-1]

    monkeypatch.setattr(deadline_module.Deadline, "mapping_seconds", recorded)
    summary, out = _run_out(scene, tmp_path, monkeypatch, "database", 1000.0)
    (unit,) = summary.units
    assert given and math.isclose(given[0], MAPPING_FLOOR_S)  # long past the end: the floor
    sidecar = json.loads((tmp_path / "work" / "synthetic" / "box-scene" / "sparse.done.json").read_text())
    assert "fallback" not in sidecar  # no second (per-image camera) mapping past the end
    assert unit.registered == N_IMAGES and len(registered_rows(out)) == N_IMAGES


@pytest.mark.slow
def test_an_imc2025_dataset_out_of_time_while_matching_writes_every_row(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.synth.imc2025 import make_imc2025

    make_imc2025(tmp_path / "data", n_scenes=2, n_distractors=2, images_per_scene=6, seed=0, size=(320, 240),
                 sample_submission=True)
    clock = Clock()
    tick(monkeypatch, matches, "match_pair", clock, 5.0)
    budget = TimeBudget(100.0, {}, reserve_seconds=0.0, clock=clock)
    out = tmp_path / "submission.csv"
    summary = run(tmp_path / "data", out, load_config(None, FAST), tmp_path / "work", budget=budget)
    (unit,) = summary.units
    assert unit.error is None and unit.clustering is not None and unit.partial
    with open(tmp_path / "data" / "sample_submission.csv", newline="") as fh:
        expected = [r["image_id"] for r in csv.DictReader(fh)]
    assert [r["image_id"] for r in _rows(out)] == expected


@pytest.mark.slow
def test_a_tiny_budget_on_the_command_line_is_fallback_rows_and_exit_3(scene: Path, tmp_path: Path) -> None:
    args = ["reconstruct", str(scene_images(scene)), "--work", str(tmp_path / "w"), "--budget-hours", "1e-9"]
    for o in FAST:
        args += ["--set", o]
    proc = cli(*args)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "failed:" not in proc.stderr
    assert "left unmatched" in proc.stderr and "did not finish" in proc.stderr
    assert len(_rows(tmp_path / "w" / "submission.csv")) == N_IMAGES
    bad = cli("reconstruct", str(scene_images(scene)), "--work", str(tmp_path / "w2"), "--budget-hours", "nan")
    assert bad.returncode == 2 and "positive, finite number of hours" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_a_rerun_cut_short_keeps_the_earlier_rows_when_they_register_more(scene: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "submission.csv"
    run(scene, out, load_config(None, FAST), tmp_path / "work")
    before = registered_rows(out)
    assert len(before) == N_IMAGES
    clock = Clock()
    tick(monkeypatch, matches, "match_pair", clock, 25.0)
    budget = TimeBudget(100.0, {"synthetic/box-scene": N_IMAGES}, reserve_seconds=0.0, clock=clock)
    summary = run(scene, out, load_config(None, FAST), tmp_path / "work", budget=budget, fresh=True)
    (unit,) = summary.units
    assert unit.partial and unit.registered < N_IMAGES and unit.kept_previous == N_IMAGES
    assert registered_rows(out) == before
