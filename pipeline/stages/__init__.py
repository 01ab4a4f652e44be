"""The stages of one scene, each a module with one function of one shape, as hloc's ``main(conf, paths...)``::

    run(conf: dict, inputs: StageInputs, out: Path) -> Path

``conf`` is the part of the config the stage reads (the sections its row of :data:`TABLE` names, at their
places in the config tree); ``inputs`` names the files of the stages before it in the scene's work folder
(and what the run lends: the matcher, the time budget's deadline, COLMAP's time limit); ``out`` is the file
(or folder) it writes, atomically. Besides its output a stage leaves only what it says of it in the
output's sidecar (:func:`pipeline.stages.cache.note`: counts, and ``complete: false`` when it could not do
all its work). Files are the only interface between stages: no stage imports another, and the stage loop
(:mod:`pipeline.run.scene`) or ``python -m pipeline stage NAME --work SCENE_WORK`` runs any one of them on
the files already there.

:data:`TABLE` is the stage table as data: each row's name, module, the stages it reads, its output and the
config it depends on. A stage's cache key hashes its config (or what its module's ``key_parts`` says it
depends on) with the keys of the outputs it reads (their sidecars), so a changed setting or image reruns
the stage and what comes after it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from pipeline.infra.deadline import Deadline
from pipeline.io.scene_file import SceneFile, read_scene_file

SCENE_FILE = "scene.json"  # what the run says of the scene before any stage: its image folder and images


@dataclass(frozen=True)
class Stage:
    """One row of the stage table."""

    name: str
    module: str  # the module whose ``run(conf, inputs, out)`` computes it
    inputs: tuple[str, ...]  # the stages whose outputs it reads ("scene": scene.json)
    output: str  # its file or folder in the scene's work folder
    sections: tuple[str, ...] = ()  # the config it reads, as dotted paths (sections or keys)
    matcher: bool = False  # it needs the run's matcher (its key too: the matcher's own signature)
    cached: bool = True  # False: it runs every time, and its key is its output's content (the images stage)
    resumable: bool = False  # it resumes its own partial output (matching, pair by pair)

    def load(self) -> ModuleType:
        """The stage's module."""
        return importlib.import_module(self.module)


TABLE: tuple[Stage, ...] = (
    Stage("images", "pipeline.stages.images", ("scene",), "images.json", cached=False),
    Stage("pairs", "pipeline.stages.pairs", ("scene", "images"), "pairs.txt", ("pairs", "matcher.topicfm")),
    Stage("orientation", "pipeline.stages.orientation", ("scene", "images", "pairs"), "orientation.json",
          ("orientation",), matcher=True),
    Stage("matches", "pipeline.stages.matches", ("scene", "images", "pairs", "orientation"), "matches.h5", ("matcher",),
          matcher=True, resumable=True),
    Stage("keypoints", "pipeline.stages.keypoints", ("scene", "images", "pairs", "orientation", "matches"), "keypoints.h5",
          ("keypoints", "masks")),
    Stage("verification", "pipeline.stages.verification", ("images", "pairs", "matches", "keypoints"), "verified.h5",
          ("verification", "run.seed")),
    Stage("database", "pipeline.stages.database", ("scene", "images", "pairs", "keypoints", "verification"), "database.db",
          ("cameras",)),
    Stage("mapping", "pipeline.stages.mapping", ("scene", "verification", "database"), "mapped",
          ("mapping", "run.seed", "cameras.file", "cameras.known")),
    Stage("camera_check", "pipeline.stages.camera_check",
          ("scene", "images", "pairs", "keypoints", "verification", "mapping"), "sparse", ("cameras", "mapping", "run.seed")),
)
STAGES: tuple[str, ...] = tuple(s.name for s in TABLE)
BY_NAME: dict[str, Stage] = {s.name: s for s in TABLE}
MATCHER_STAGES = tuple(s.name for s in TABLE if s.matcher)


def stage_config(config: Mapping, sections: tuple[str, ...]) -> dict:
    """The part of ``config`` at the dotted paths ``sections``, in its place in the tree
    (``("verification", "run.seed")`` -> ``{"verification": {...}, "run": {"seed": 0}}``)."""
    out: dict = {}
    for path in sections:
        *parents, last = path.split(".")
        source: Any = config
        target = out
        for part in parents:
            source = source[part]
            target = target.setdefault(part, {})
        target[last] = source[last]
    return out


@dataclass(frozen=True)
class Context:
    """What a run lends its stages besides files: its config (the matcher provider builds the matcher from
    it), the matcher provider (None where no matcher may be built: a Ray scene task after the driver
    matched), the time budget's deadline, and the ``run`` settings (COLMAP's time limit, the executor)."""

    config: Mapping = field(default_factory=dict)
    matchers: Any = None  # pipeline.matchers.provider.MatcherProvider
    deadline: Deadline | None = None
    work: Path | None = None  # the run's work folder: outputs indexed by key there (pipeline.stages.cache.reuse)

    @property
    def run(self) -> Mapping:
        """The config's ``run`` section."""
        return self.config.get("run", {})

    def colmap_timeout(self) -> float | None:
        """The time limit of one COLMAP call (``run.colmap_timeout_s``; None: none)."""
        value = self.run.get("colmap_timeout_s")
        return None if value is None else float(value)

    def parts_executor(self) -> Any:
        """Who maps the parts of a large scene (:data:`pipeline.sfm.mapper.PartsExecutor`): Ray tasks with
        ``run.executor: ray``, else None (one after the other on this machine)."""
        if self.run.get("executor") != "ray":
            return None
        from pipeline.ray.mapping import parts_executor  # imports ray: only when asked for

        return parts_executor(self.run["ray"])

    def mapping_limits(self) -> tuple[float | None, float | None]:
        """(soft, hard) seconds for one mapping: half of ``run.colmap_timeout_s`` and all of it, the soft one
        cut to what the time budget leaves (:meth:`pipeline.infra.deadline.Deadline.mapping_seconds`), the hard
        one then to twice that plus 30 s."""
        hard = self.colmap_timeout()
        soft = None if hard is None else hard / 2
        if self.deadline is not None:
            given = self.deadline.mapping_seconds()
            soft = given if soft is None else min(soft, given)
            hard = 2 * soft + 30 if hard is None else min(hard, 2 * soft + 30)
        return soft, hard

    def stop(self, stage: str) -> Any:
        """Whether ``stage`` should take no more work (None without a budget): the orientation look and
        matching from the deadline's matching end on, verification from its end."""
        if self.deadline is None:
            return None
        return self.deadline.matching_past if stage in ("orientation", "matches") else self.deadline.past

    def matcher(self) -> Any:
        """The run's matcher (built once); RuntimeError where none may be built."""
        if self.matchers is None:
            raise RuntimeError("no matcher here: the stages that need one were run before, by the driver")
        return self.matchers.get(self.config)


@dataclass(frozen=True)
class StageInputs:
    """The files a stage reads, by the name of the stage that wrote them (``scene``: ``scene.json``), and the
    run's context."""

    files: Mapping[str, Path]
    context: Context = field(default_factory=Context)

    def __getitem__(self, name: str) -> Path:
        return self.files[name]

    def scene(self) -> SceneFile:
        """The scene: its dataset and name, image folder and images."""
        return read_scene_file(self.files["scene"])


def inputs_in(work: Path, stage: Stage, context: Context) -> StageInputs:
    """The inputs of ``stage`` in the scene work folder ``work``."""
    files = {name: work / (SCENE_FILE if name == "scene" else BY_NAME[name].output) for name in stage.inputs}
    return StageInputs(files, context)
