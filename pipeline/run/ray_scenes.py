"""Scenes in parallel on Ray (``run.ray.parallel_scenes``): after every scene's matching, the stages after
matching (keypoints, verification, database, mapping) run as Ray tasks, one scene per task.

The matching itself stays with the driver and its matching actors (:mod:`pipeline.ray.matching`), so
each matches file keeps one writer; a task only reads it. A task builds no matcher: the stages that
need one are taken as the driver made them (their sidecars' keys too, so the later stages' keys, and so
the cached outputs, are exactly the local run's), and the stages after matching read what they need of
the matcher from the matches file. Every task writes only its own scene's work
folder; the driver writes the submission after each task finishes. Like the actors, tasks read the
images from a path every node sees.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import ray

from pipeline.layout import SceneInput
from pipeline.ray.actors import stop_actors
from pipeline.ray.cluster import connect
from pipeline.run.results import SceneResult
from pipeline.stages import Context

logger = logging.getLogger(__name__)

SceneFunction = Callable[..., SceneResult]  # pipeline.run.scene.reconstruct_scene(scene, work, config, context)


@ray.remote
def _scene_task(scene_fn: SceneFunction, scene: SceneInput, work: Path, config: dict) -> SceneResult:
    return scene_fn(scene, work, config, Context(config))  # no matcher: its stages are taken as the driver made them


def run_scenes(scene_fn: SceneFunction, scenes: list[tuple[SceneInput, Path]], config: dict,
               on_result: Callable[[SceneInput, SceneResult], None]) -> None:
    """Run ``scene_fn`` for every (scene, work folder) as Ray tasks; call ``on_result`` on the driver as each finishes.

    The matching actors are stopped first so the tasks get their CPUs (and GPUs). A task that raises
    gives a result with ``error`` set, as the local loop does.
    """
    conf = config["run"]["ray"]
    connect(conf)
    stop_actors()
    task = _scene_task.options(num_cpus=float(conf["cpus_per_worker"]), max_retries=2)
    pending = {task.remote(scene_fn, scene, work, config): scene for scene, work in scenes}
    logger.info("ray: %d scene(s) as tasks", len(pending))
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        scene = pending.pop(done[0])
        try:
            result = ray.get(done[0])
        except ray.exceptions.RayTaskError as exc:
            cause = exc.cause if isinstance(exc.cause, Exception) else exc
            logger.error("scene %s failed: %s", scene.key, cause)
            result = SceneResult.failed(scene.key, len(scene.names), scene.problems, cause)
        on_result(scene, result)
