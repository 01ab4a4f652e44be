"""One scene's reconstruction: its images in, its COLMAP models out, stage by stage.

In the scene's work folder ``WORK/<dataset>/<scene>/`` the run first writes ``scene.json`` (the image folder
and images) and ``config.yaml`` (the config the scene runs with: a time budget's level, the IMC2025
profile), then runs the stages of :data:`pipeline.stages.TABLE` in order, each reading the files of the
stages before it::

    scene.json -> images.json -> pairs.txt -> orientation.json -> matches.h5 -> keypoints.h5 -> verified.h5
               -> database.db -> mapped/<k>/ -> sparse/<k>/

Each output is reused when its sidecar holds the same key (:mod:`pipeline.stages.cache`); :func:`run_stage`
runs one stage on the files already in a work folder (``python -m pipeline stage`` calls it too).
``stages.json`` records the file, key and status of every stage of the last run. The run loop over scenes
and datasets, the submission and the time budget are :mod:`pipeline.run.runner`'s.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path

from pipeline.config import save_config
from pipeline.infra import hardware
from pipeline.infra.failures import InputError, Interrupted
from pipeline.infra.locks import run_lock
from pipeline.infra.memory import release_freed_memory
from pipeline.infra.paths import inside, work_name
from pipeline.infra.runtime import seed_everything, set_colmap_log_level
from pipeline.io.atomic import write_text_atomic
from pipeline.io.digest import file_sha1, stage_key
from pipeline.io.models import best_model, load_models, poses_by_name
from pipeline.io.scene_file import SceneFile, write_scene_file
from pipeline.layout import SceneInput
from pipeline.matchers.provider import MatcherProvider
from pipeline.run.results import SceneResult
from pipeline.stages import SCENE_FILE, STAGES, TABLE, Context, Stage, inputs_in, stage_config
from pipeline.stages.cache import done_info, invalidate, mark_done, output_key
from pipeline.stages.cache import run_stage as cached_stage

logger = logging.getLogger(__name__)

__all__ = ["STAGES", "SceneResult", "reconstruct_scene", "run_stage", "scene_work_dir", "start_run"]


class StageInputError(InputError):
    """A stage whose inputs are not there (run the stages before it first); the message names them."""


def stage_key_of(stage: Stage, config: dict, work: Path, context: Context) -> str:
    """The key of ``stage`` in ``work``: its config (or its module's ``key_parts``) with the keys of the outputs
    it reads. A stage that needs the matcher where none may be built keeps the key of its complete output."""
    inputs = inputs_in(work, stage, context)
    keys = []
    for name in stage.inputs:
        if name == "scene":
            continue
        key = output_key(inputs[name])
        if key is None:
            raise StageInputError(f"{work}: the {stage.name} stage needs the output of {name} ({inputs[name].name}), "
                                  "which is not there: run the stages before it first")
        keys.append(key)
    if stage.matcher and context.matchers is None:
        made = done_info(work / stage.output)
        if "key" not in made or made.get("complete") is False:
            raise StageInputError(f"{work}: its {stage.name} stage was not done before, and no matcher is built here; "
                                  "run the scene with its matcher first")
        return str(made["key"])
    conf = stage_config(config, stage.sections)
    module = stage.load()
    parts = module.key_parts(conf, inputs) if hasattr(module, "key_parts") else conf
    return stage_key(stage.name, parts, keys)


def run_stage(stage: Stage, config: dict, work: Path, context: Context) -> tuple[str, dict]:
    """Run ``stage`` on the files in the scene work folder ``work`` unless its output is done for its key;
    return its status (cached, computed, incomplete) and what it said of its output."""
    out = work / stage.output
    inputs = inputs_in(work, stage, context)
    conf = stage_config(config, stage.sections)
    module = stage.load()
    if not stage.cached:  # it runs every time; its key is what it found (the images' identities)
        before = done_info(out).get("key")
        invalidate(out, remove_output=False)
        module.run(conf, inputs, out)
        info = {k: v for k, v in done_info(out).items() if k not in ("key", "fingerprint")}
        key = stage_key(stage.name, file_sha1(out))
        mark_done(out, key, **info)
        return ("cached" if key == before else "computed"), info
    key = stage_key_of(stage, config, work, context)
    if stage.matcher and context.matchers is None:  # taken as the driver made it
        return "cached", done_info(out)
    return cached_stage(out, key, lambda: module.run(conf, inputs, out), resumable=stage.resumable, work=context.work)


@contextlib.contextmanager
def _timed(result: SceneResult, stage: str) -> Iterator[None]:
    """Add the elapsed time of the ``with`` block to ``result.times[stage]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        result.times[stage] = round(result.times.get(stage, 0.0) + time.perf_counter() - t0, 3)


def _collect(stage: str, work: Path, info: dict, result: SceneResult) -> None:
    """What the scene's result takes from a stage's output and its sidecar."""
    if stage == "images":
        result.valid_images = int(info.get("images", 0))
        result.problems += [p for p in info.get("problems", []) if p not in result.problems]
    elif stage == "pairs":
        result.pairs = int(info.get("pairs", 0))
    elif stage == "matches":
        counts = info.get("counts") or {}
        result.pairs_matched = result.pairs - int(counts.get("failed", 0)) - int(counts.get("skipped", 0))
    elif stage == "verification":
        result.pairs_verified = int(info.get("verified", 0))
    elif stage == TABLE[-1].name:
        out = work / TABLE[-1].output
        models = load_models(out)
        result.models = len(models)
        result.best_model = best_model(models)
        if result.best_model is None:
            result.problems.append("no model could be reconstructed")
            return
        result.model_dir = str(out / str(result.best_model))
        result.poses = poses_by_name(models[result.best_model])
        result.registered = len(result.poses)


def reconstruct_scene(scene: SceneInput, work: Path, config: dict, context: Context,
                      stop_after: str | None = None) -> SceneResult:
    """Run every stage of one scene in ``work`` (resuming from what is cached); never raises for bad input.

    ``context``: the run's matcher provider (None in it: the stages that need a matcher are taken as they
    were made, by the driver of a Ray run) and the time budget's deadline of this scene. When the deadline
    runs out, the orientation look and matching stop first, what was matched is verified and mapped within
    what is left (:class:`pipeline.infra.deadline.Deadline`), and the scene is ``partial``: the next run does
    the rest.
    """
    result = SceneResult(scene.key, images=len(scene.names), problems=list(scene.problems))
    for p in scene.problems:
        logger.error("%s: %s", scene.key, p)
    if not scene.image_dir.is_dir() or not scene.names:
        return result
    work.mkdir(parents=True, exist_ok=True)
    with run_lock(work, what="scene work folder"):  # python -m pipeline stage on the same scene waits its turn
        return _stages(scene, work, config, context, stop_after, result)


def _stages(scene: SceneInput, work: Path, config: dict, context: Context, stop_after: str | None,
            result: SceneResult) -> SceneResult:
    """The stage loop of :func:`reconstruct_scene`."""
    write_scene_file(work / SCENE_FILE, SceneFile(scene.dataset, scene.scene, scene.image_dir, tuple(scene.names)))
    save_config(config, work / "config.yaml")
    manifest: dict[str, dict] = {}
    for stage in TABLE:
        try:
            with _timed(result, stage.name):
                status, info = run_stage(stage, config, work, context)
        except KeyboardInterrupt as exc:
            raise Interrupted(scene.key, stage.name, exc) from None
        release_freed_memory()  # what the stage freed leaves this process (the next stage's children need it)
        result.status[stage.name] = status
        result.partial = result.partial or status == "incomplete"
        result.files[stage.name] = stage.output
        manifest[stage.name] = {"file": stage.output, "key": done_info(work / stage.output).get("key"), "status": status}
        write_text_atomic(work / "stages.json", json.dumps(manifest, indent=1, sort_keys=True))
        _collect(stage.name, work, info, result)
        if stage.name == "images" and result.valid_images < 2:
            msg = f"{scene.image_dir}: {result.valid_images} usable image(s); at least 2 are needed to reconstruct"
            result.problems.append(msg)
            logger.error("%s: %s", scene.key, msg)
            return result
        if stop_after == stage.name:
            break
    return result


def start_run(config: dict, work: Path) -> MatcherProvider:
    """What every run does first: the work folder and its saved config, seeds, pycolmap's log level,
    and the matcher (unusable weights are an error here, before any scene; a missing file falls back
    to SIFT)."""
    work.mkdir(parents=True, exist_ok=True)
    save_config(config, work / "config.yaml")
    logger.info("hardware: %s", hardware.describe())
    seed_everything(int(config["run"]["seed"]))
    set_colmap_log_level(int(config["run"]["colmap_log_level"]))
    matchers = MatcherProvider(config)
    matchers.get()
    return matchers


def scene_work_dir(work: Path, scene: SceneInput) -> Path:
    """The scene's work folder ``work/<dataset>/<scene>`` (long names shortened, :func:`pipeline.infra.paths.work_name`);
    UnsafePathError when it would lie outside ``work``."""
    return inside(work, work_name(scene.dataset), work_name(scene.scene), what=f"the work folder of scene {scene.key}")
