"""Scenes in parallel on Ray (``run.ray.parallel_scenes``): after every scene's matching, the stages after
matching (keypoints, verification, database, mapping) run as Ray tasks, one scene per task.

The matching itself stays with the driver and its matching actors (:mod:`pipeline.ray_matching`), so
each matches file keeps one writer; a task only reads it. A task sees the driver's matcher as a
frozen stand-in (its name, signature and keypoint sharing), so the stage keys, and so the cached
outputs, are exactly the local run's; the task never matches. Every task writes only its own scene's
work folder; the driver writes the submission after each task finishes. Like the actors, tasks read
the images from a path every node sees.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import ray

from pipeline.layout import SceneInput
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.ray_matching import connect, stop_actors
from pipeline.summary import SceneResult

logger = logging.getLogger(__name__)

SceneFunction = Callable[..., SceneResult]  # reconstruct.reconstruct_scene(scene, work, config, matchers)


class FrozenMatcher:
    """A dense matcher as the stages after matching see it: name and signature, no network."""

    def __init__(self, name: str, signature: dict, rotation_invariant: bool) -> None:
        self.name, self._signature, self.rotation_invariant = name, signature, rotation_invariant

    def signature(self) -> dict:
        """The driver's matcher settings (the matches file name and the stage keys come from them)."""
        return self._signature

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Never called: matching runs on the driver before the scene tasks start."""
        raise RuntimeError("a scene task does not match; the driver matched every pair before")


class FrozenFeatureMatcher(FrozenMatcher):
    """A detector-based matcher as the stages after matching see it (its keypoints are shared across pairs)."""

    shares_keypoints = True

    def extract(self, image: np.ndarray) -> Any:
        """Never called (see ``FrozenMatcher.match``)."""
        raise RuntimeError("a scene task does not extract features")

    def match_features(self, features0: Any, features1: Any) -> dict[str, np.ndarray]:
        """Never called (see ``FrozenMatcher.match``)."""
        raise RuntimeError("a scene task does not match")


def freeze(matcher: Matcher) -> FrozenMatcher:
    """The stand-in of ``matcher`` that a scene task uses."""
    shared = isinstance(matcher, FeatureMatcher) and bool(matcher.shares_keypoints)
    return (FrozenFeatureMatcher if shared else FrozenMatcher)(matcher.name, matcher.signature(),
                                                               bool(matcher.rotation_invariant))


class FrozenProvider:
    """What ``reconstruct_scene`` asks for its matcher, in a task: always the frozen stand-in."""

    def __init__(self, matcher: FrozenMatcher) -> None:
        self.matcher, self.fallback = matcher, None

    @property
    def name(self) -> str:
        """The matcher's name."""
        return self.matcher.name

    def get(self, config: dict | None = None) -> FrozenMatcher:
        """The frozen matcher, whatever the config."""
        return self.matcher


@ray.remote
def _scene_task(scene_fn: SceneFunction, scene: SceneInput, work: Path, config: dict, matcher: FrozenMatcher) -> SceneResult:
    return scene_fn(scene, work, config, FrozenProvider(matcher))


def run_scenes(scene_fn: SceneFunction, scenes: list[tuple[SceneInput, Path]], config: dict, matcher: Matcher,
               on_result: Callable[[SceneInput, SceneResult], None]) -> None:
    """Run ``scene_fn`` for every (scene, work folder) as Ray tasks; call ``on_result`` on the driver as each finishes.

    The matching actors are stopped first so the tasks get their CPUs (and GPUs). A task that raises
    gives a result with ``error`` set, as the local loop does.
    """
    conf = config["run"]["ray"]
    connect(conf)
    stop_actors()
    frozen = freeze(matcher)
    task = _scene_task.options(num_cpus=float(conf["cpus_per_worker"]), max_retries=2)
    pending = {task.remote(scene_fn, scene, work, config, frozen): scene for scene, work in scenes}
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
