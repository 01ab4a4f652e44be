"""The one run loop of every layout: data in, a submission (and COLMAP models) out, resumable.

A run's units are scenes (IMC2023, IMC2024, a folder of photos: one COLMAP model each,
:func:`pipeline.run.scene.reconstruct_scene`) or, for IMC2025's flat folders, datasets (clustered
into scenes and outliers, :func:`pipeline.run.datasets.reconstruct_dataset`). For every layout alike
:func:`run`:

1. holds the work folder's lock, reads the layout, checks every path the run will build from it
   (:mod:`pipeline.infra.paths`) and only then takes the submission's lock (:mod:`pipeline.infra.locks`);
2. saves the config, logs the hardware, builds the matcher (:func:`pipeline.run.scene.start_run`);
3. reads the earlier submission at ``out`` and writes it back with every expected row;
4. runs each unit (with the time budget's config and deadline, when a budget is given), by the local
   or the Ray executor, and after each one replaces the unit's rows by the one rule of
   :func:`replace_rows`: a unit run to the end gets its new rows, any other keeps the earlier ones;
5. scores the submission where the competition put labels (:mod:`pipeline.labels`) and writes
   ``WORK/summary.json``.

A complete, valid submission exists at every moment; a killed run never leaves fewer finished rows
than it started from.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.config import given_keys, with_values
from pipeline.imc2025.layout import detect_imc2025
from pipeline.imc2025.submission import read_previous_imc2025, write_imc2025_submission
from pipeline.infra.failures import fatal_io_error
from pipeline.infra.locks import run_lock
from pipeline.infra.paths import (
    UnsafePathError,
    check_path_length,
    check_removable,
    check_roots,
    claim,
    inside,
    is_within,
    protected,
    remove_tree,
    work_name,
)
from pipeline.io.atomic import write_text_atomic
from pipeline.io.images import IMAGE_EXTENSIONS
from pipeline.labels import find_labels, score
from pipeline.layout import detect_layout, imc2025_split
from pipeline.matchers.provider import MatcherProvider
from pipeline.metrics.imc2025 import OUTLIERS
from pipeline.outputs.dense_out import KIND as DENSE_KIND
from pipeline.outputs.dense_out import write_dense_all
from pipeline.outputs.model_out import KIND as MODEL_KIND
from pipeline.outputs.model_out import check_model_out, clean_staging, growable_model, model_units, write_models
from pipeline.outputs.submission import read_previous_submission, write_submission
from pipeline.run.budget import TimeBudget
from pipeline.run.datasets import DatasetResult, reconstruct_dataset
from pipeline.run.results import RunSummary, SceneResult
from pipeline.run.scene import reconstruct_scene, scene_work_dir, start_run
from pipeline.stages import Context

logger = logging.getLogger(__name__)

Result = SceneResult | DatasetResult


@dataclass
class Unit:
    """One unit of a run: a scene or an IMC2025 dataset, where it works, and how it is run."""

    key: str  # ``dataset/scene``, or the IMC2025 dataset
    names: list[str]  # its images (the time budget's measure of its work)
    folder: Path  # its work folder
    image_dir: Path
    problems: list[str]
    reconstruct: Callable[..., Result]  # (folder, config, Context, stop_after) -> result
    entry_keys: list[Any]  # the submission entries that are this unit's
    new_entries: Callable[[Any], dict]  # the unit's entries from its result (only when it was finished)
    scene: Any = None  # the SceneInput of a scene unit (Ray's scene tasks run it)

    def failed(self, exc: BaseException) -> Result:
        """The result of a unit whose run raised ``exc``."""
        if self.scene is None:
            return DatasetResult(self.key, len(self.names), error=f"{type(exc).__name__}: {exc}")
        return SceneResult.failed(self.key, len(self.names), self.problems, exc)


@dataclass
class Plan:
    """What a run does: the layout found, its units, and how its submission is read and written."""

    kind: str  # imc2023 | imc2024 | folder | imc2025
    describe: str
    split: str | None
    units: list[Unit]
    read_previous: Callable[[Path], dict]
    write: Callable[[Path, dict], None]
    guarded: list[Path]  # the input folders no deletion may touch


def _registered(values: Any) -> int:
    """How many of a unit's entries hold a pose (IMC2025 entries are (label, pose or None))."""
    return sum(1 for v in values if not (isinstance(v, tuple) and len(v) == 2 and isinstance(v[0], str) and v[1] is None))


def replace_rows(entries: dict, unit: Unit, result: Result) -> int:
    """The one rule for a unit's rows: when it ran to the end (``result.finished``) its earlier entries are
    dropped and this run's put in; otherwise the earlier ones stay. A unit that ran to the end with part of
    its work left (``result.partial``: time ran out) replaces them only when it registers at least as many.
    Returns how many earlier ones stayed."""
    earlier = [entries[k] for k in unit.entry_keys if k in entries]
    if not result.finished:
        if earlier:
            logger.warning("%s was not finished: keeping its %d row(s) from the earlier submission", unit.key, len(earlier))
        return len(earlier)
    new = unit.new_entries(result)
    if result.partial and _registered(earlier) > _registered(new.values()):
        logger.warning("%s was cut short (%d registered) and the earlier submission has more: keeping its %d row(s)",
                       unit.key, _registered(new.values()), _registered(earlier))
        return len(earlier)
    for k in unit.entry_keys:
        entries.pop(k, None)
    entries.update(new)
    return 0


def _scene_plan(data: Path, work: Path, split: str | None, only: list[str] | None, out: Path) -> Plan:
    """The plan of an IMC2023 / IMC2024 / folder layout: one unit per scene."""
    layout = detect_layout(data, split=split, scenes=only)
    if only and out.is_file() and layout.sample_submission is None:
        layout.rows = layout.all_rows  # the other scenes' rows of --out stay as they are
    units = []
    for scene in layout.scenes:
        def new(result: SceneResult, scene: Any = scene) -> dict:
            return {(scene.dataset, scene.scene, name): pose for name, pose in result.poses.items()}

        def rebuild(folder: Path, config: dict, context: Context, stop_after: str | None,
                    scene: Any = scene) -> SceneResult:
            return reconstruct_scene(scene, folder, config, context, stop_after)

        units.append(Unit(scene.key, scene.names, scene_work_dir(work, scene), scene.image_dir, scene.problems, rebuild,
                          [(scene.dataset, scene.scene, n) for n in scene.names], new, scene))
    rows = layout.rows
    return Plan(layout.kind, layout.describe(), layout.split, units, lambda path: read_previous_submission(path, rows),
                lambda path, entries: write_submission(path, rows, entries),
                protected(data, work, [s.image_dir for s in layout.scenes]))


def _dataset_plan(data: Path, work: Path, split: str | None, only: list[str] | None) -> Plan:
    """The plan of an IMC2025 layout: one unit per dataset folder."""
    layout = detect_imc2025(data, split, only)
    units = []
    for d in layout.datasets:
        def new(result: DatasetResult, d: Any = d) -> dict:
            assert result.clustering is not None
            return {(d.dataset, name): (label, result.clustering.poses.get(name))
                    for name, label in result.clustering.labels().items() if label != OUTLIERS}

        def rebuild(folder: Path, config: dict, context: Context, stop_after: str | None,
                    d: Any = d) -> DatasetResult:
            return reconstruct_dataset(d, folder, config, context, stop_after)

        units.append(Unit(d.dataset, d.names, inside(work, work_name(d.dataset), what=f"the work folder of dataset {d.dataset}"),
                          d.image_dir, d.problems, rebuild, [(d.dataset, r.name) for r in d.rows], new))
    rows = layout.rows
    return Plan("imc2025", layout.describe(), layout.split, units, lambda path: read_previous_imc2025(path, rows),
                lambda path, entries: write_imc2025_submission(path, rows, entries),
                protected(data, work, [d.image_dir for d in layout.datasets]))


def plan_run(data: str | Path, work: str | Path, split: str | None = None, only: list[str] | None = None,
             out: str | Path | None = None) -> Plan:
    """Read the layout of ``data`` (IMC2025 flat folders, or scenes) into a plan; LayoutError when none fits."""
    data, work = Path(data), Path(work)
    if imc2025_split(data, split):
        return _dataset_plan(data, work, split, only)
    return _scene_plan(data, work, split, only, Path(out) if out is not None else work / "-")


def run(data: str | Path, out: str | Path, config: dict, work: str | Path = "work", scenes: list[str] | None = None,
        split: str | None = None, stop_after: str | None = None, fresh: bool = False,
        budget: TimeBudget | None = None, model_out: str | Path | None = None, model_overwrite: bool = False,
        dense_out: str | Path | None = None) -> RunSummary:
    """Reconstruct every unit of ``data`` (see the module docstring) and write the submission ``out``.

    ``scenes``: only these scenes (``dataset/scene`` or ``scene``; IMC2025: datasets); ``split``: train or
    test; ``stop_after``: a stage every unit stops after (rerun to resume); ``fresh``: each unit's cached
    stages are cleared before it is redone (its rows are replaced only once it is); ``budget``: the time
    budget that gives each unit its config and deadline (:class:`pipeline.run.budget.TimeBudget`); ``model_out``:
    where each scene's models are written at the end (:mod:`pipeline.outputs.model_out`; not with ``stop_after``), checked
    before any work (``model_overwrite``: it may hold files this project did not write); ``dense_out``: where each
    scene's largest model is handed to dense reconstruction (:mod:`pipeline.outputs.dense_out`), checked the same way.
    """
    t0 = time.perf_counter()
    work, out, data = Path(work), Path(out), Path(data)
    with contextlib.ExitStack() as held:
        held.enter_context(run_lock(work))
        plan = plan_run(data, work, split, scenes, out)
        logger.info("found %s", plan.describe)
        check_roots(data, work, out, IMAGE_EXTENSIONS)
        for unit in plan.units:  # every folder a unit writes or deletes, checked before any work
            check_path_length(unit.folder)
            if is_within(out, unit.folder):
                raise UnsafePathError(f"--out {out}: lies in the work folder {unit.folder} of {unit.key}, whose files "
                                      "the stages write; write the submission elsewhere")
            if fresh:
                check_removable(unit.folder, work, plan.guarded)
        if model_out is not None:
            check_model_out(Path(model_out), data, work, out, [u.key for u in plan.units], [u.folder for u in plan.units],
                            model_overwrite)
        if dense_out is not None:
            check_model_out(Path(dense_out), data, work, out, [u.key for u in plan.units], [u.folder for u in plan.units],
                            model_overwrite, what="--dense-out", kind=DENSE_KIND)
            if model_out is not None and (is_within(dense_out, model_out) or is_within(model_out, dense_out)):
                raise UnsafePathError(f"--dense-out {dense_out} and --model-out {model_out} overlap; give each its own folder")
        held.enter_context(run_lock(work, out))  # the submission's lock, once --out is known to be safe
        if model_out is not None and stop_after is None:  # marked as this project's, locked, a killed run's staging gone
            held.enter_context(run_lock(claim(Path(model_out), MODEL_KIND), what="model folder"))
            clean_staging(Path(model_out))
        if model_out is not None and stop_after is None and len(plan.units) == 1 and plan.kind != "imc2025":
            grow = growable_model(Path(model_out), plan.units[0].image_dir)
            if grow is not None and "mapping.grow_from" not in given_keys(config):
                logger.info("--model-out %s holds the model of this photo folder: new photos are added to it", model_out)
                config = with_values(config, {"mapping.grow_from": str(grow.resolve())})
        matchers = start_run(config, work)
        # Kept until each unit is redone (with fresh too): a killed rerun never leaves fewer rows than before.
        entries = plan.read_previous(out)
        if entries:
            logger.info("%s: keeping its %d row(s) until their scenes are redone", out, len(entries))
        plan.write(out, entries)
        if _on_ray(config, plan, budget, stop_after):
            results = _units_on_ray(plan, work, config, matchers, entries, out, fresh)
        else:
            results = _units_in_order(plan, work, config, matchers, entries, out, fresh, stop_after, budget)
        summary = RunSummary(plan.kind, plan.describe, matchers.name, matchers.fallback, str(out), results,
                             time.perf_counter() - t0, plan.split, budget.decisions if budget else [])
        labels = find_labels(data, plan.kind)
        if labels is not None and stop_after is None:
            summary.scores = score(labels, out, [u.key for u in plan.units], by_dataset=plan.kind == "imc2025")
        if model_out is not None and stop_after is not None:
            logger.warning("--model-out %s: nothing written, the run stopped after %s", model_out, stop_after)
        elif model_out is not None:
            units = model_units(results, {u.key: u.image_dir for u in plan.units})
            summary.models = write_models(units, Path(model_out), plan.guarded, config["gps"])
        if dense_out is not None and stop_after is None:
            with run_lock(claim(Path(dense_out), DENSE_KIND), what="dense folder"):
                units = model_units(results, {u.key: u.image_dir for u in plan.units})
                write_dense_all(units, Path(dense_out), plan.guarded, config["run"]["colmap_timeout_s"])
        write_text_atomic(work / "summary.json", json.dumps(summary.to_json(), indent=1, sort_keys=True))
    return summary


def _prepare(unit: Unit, work: Path, fresh: bool, guarded: list[Path]) -> Path:
    """The unit's work folder, emptied first with ``fresh`` (never anything outside ``work`` or the inputs)."""
    if fresh:
        remove_tree(unit.folder, work, protect=guarded)
    return unit.folder


def _units_in_order(plan: Plan, work: Path, config: dict, matchers: MatcherProvider, entries: dict, out: Path,
                    fresh: bool, stop_after: str | None, budget: TimeBudget | None) -> list[Result]:
    """Every unit, one after another, under the budget; the submission is rewritten after each."""
    started = budget.clock() if budget is not None else 0.0
    results = []
    for unit in plan.units:
        logger.info("%s: %d image(s)", unit.key, len(unit.names))
        unit_config, deadline = config, None
        if budget is not None:
            unit_config = budget.plan(unit, config, budget.clock() - started)
            deadline = budget.deadline()
        try:
            result = unit.reconstruct(_prepare(unit, work, fresh, plan.guarded), unit_config,
                                      Context(unit_config, matchers, deadline, None if fresh else work), stop_after)
        except Exception as exc:  # one broken unit must not cost the others their rows
            if fatal_io_error(exc):
                raise  # a full or unwritable disk: the next unit would fail the same way
            logger.error("%s failed: %s", unit.key, exc)
            logger.debug("%s", traceback.format_exc())
            result = unit.failed(exc)
        result.kept_previous = replace_rows(entries, unit, result)
        plan.write(out, entries)
        results.append(result)
        logger.info("%s: %s", unit.key, result.one_line())
    if budget is not None:
        budget.finish(budget.clock() - started)
    return results


def _on_ray(config: dict, plan: Plan, budget: TimeBudget | None, stop_after: str | None) -> bool:
    """Whether scenes run in parallel as Ray tasks after their matching (``run.ray.parallel_scenes``): scene
    layouts only (an IMC2025 dataset matches again inside, per component), without a budget or a stop."""
    return (config["run"]["executor"] == "ray" and bool(config["run"]["ray"]["parallel_scenes"])
            and plan.kind != "imc2025" and budget is None and stop_after is None and len(plan.units) > 1)


def _units_on_ray(plan: Plan, work: Path, config: dict, matchers: MatcherProvider, entries: dict, out: Path,
                  fresh: bool) -> list[Result]:
    """Every scene's matching on the driver (through the matching actors), then the stages after it as Ray
    tasks, which build no matcher; the submission is rewritten after each task. Results in plan order."""
    from pipeline.run import ray_scenes  # imports ray: only when asked for

    jobs = []
    for unit in plan.units:
        folder = _prepare(unit, work, fresh, plan.guarded)
        logger.info("%s: %d image(s), matching", unit.key, len(unit.names))
        try:
            reconstruct_scene(unit.scene, folder, config, Context(config, matchers, work=None if fresh else work), stop_after="matches")
        except Exception as exc:  # the task reports the scene's failure (its stages find the same problem)
            if fatal_io_error(exc):
                raise
            logger.error("%s: matching failed: %s", unit.key, exc)
        jobs.append((unit.scene, folder))
    by_key = {u.key: u for u in plan.units}
    done: dict[str, Result] = {}

    def finished(scene: Any, result: SceneResult) -> None:
        result.kept_previous = replace_rows(entries, by_key[scene.key], result)
        done[scene.key] = result
        plan.write(out, entries)
        logger.info("%s: %s (task)", scene.key, result.one_line())

    ray_scenes.run_scenes(reconstruct_scene, jobs, config, finished)
    return [done[u.key] for u in plan.units]
