"""One scene's reconstruction: its images in, its COLMAP models out, stage by stage.

In ``WORK/<dataset>/<scene>/`` the stages of ``STAGE_TABLE`` run in order, each one function with one
output, reused when its sidecar key matches (:mod:`pipeline.cache`)::

    images.json -> pairs.txt -> orientation.json -> matches-<matcher>-<hash>.h5 -> keypoints.h5
                -> verified.h5 -> database.db -> sparse/<k>/

Only the stages up to matching use the matcher; the stages after it read what they need of it from
the matches file (:func:`pipeline.io.matches_h5.read_facts`), so they also run where no matcher is
built (``matchers=None``: the stages up to matching are then taken as ``stages.json`` recorded them).
``stages.json`` records the file, key and status of every stage of the last run. The run loop over
scenes and datasets, the submission and the time budget are :mod:`pipeline.runner`'s.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pipeline import database, hardware, keypoints, mapping, match_pairs, orientation, pairs, verification
from pipeline.atomic import write_text_atomic
from pipeline.budget import MIN_MAPPING_S, Deadline
from pipeline.cache import done_info, is_done, read_json, run_stage, stage_key
from pipeline.cameras import CameraPrior, camera_groups, camera_priors
from pipeline.config import save_config
from pipeline.failures import Interrupted, fatal_io_error
from pipeline.images import ImageInfo, read_survey, survey_images, write_survey
from pipeline.io.matches_h5 import read_facts
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.layout import SceneInput
from pipeline.matchers.base import Matcher
from pipeline.matchers.provider import MatcherProvider
from pipeline.paths import inside, remove_tree, work_name
from pipeline.runtime import seed_everything, set_colmap_log_level
from pipeline.summary import STAGES, SceneResult

logger = logging.getLogger(__name__)

__all__ = ["MATCHER_STAGES", "STAGES", "STAGE_TABLE", "SceneResult", "reconstruct_scene", "scene_work_dir", "start_run"]

MATCHER_STAGES = ("pairs", "orientation", "matches")  # the stages that need the matcher (their keys, their work)


@dataclass
class SceneRun:
    """What one scene's stages share: its inputs and config, and what earlier stages produced."""

    scene: SceneInput
    work: Path
    config: dict
    matchers: MatcherProvider | None  # None: the matcher's stages were run before (stages.json)
    deadline: Deadline | None = None  # the time budget's share of this scene (None: no budget)
    infos: dict[str, ImageInfo] = field(default_factory=dict)
    priors: dict[str, CameraPrior] = field(default_factory=dict)
    groups: dict[str, int] = field(default_factory=dict)  # camera index of each image
    pairs: list[Pair] = field(default_factory=list)
    rotations: dict[str, int] = field(default_factory=dict)  # degrees each image is turned by (pipeline.orientation)
    keys: dict[str, str] = field(default_factory=dict)
    paths: dict[str, Path] = field(default_factory=dict)
    info: dict[str, dict] = field(default_factory=dict)  # what each stage recorded (cached) or returned (this run)

    @property
    def names(self) -> list[str]:
        """The scene's usable images, sorted."""
        return sorted(self.infos)

    @property
    def matcher(self) -> Matcher:
        """The matcher for this scene's config (built once per run)."""
        if self.matchers is None:
            raise RuntimeError(f"{self.scene.key}: no matcher here; its matching was done before")
        return self.matchers.get(self.config)

    def stop(self, stage: str) -> Callable[[], bool] | None:
        """Whether ``stage`` should take no more work (None: no budget): the orientation look and matching
        from the deadline's matching end on, verification from its end."""
        if self.deadline is None:
            return None
        return self.deadline.matching_past if stage in ("orientation", "matches") else self.deadline.past

    @property
    def identities(self) -> dict[str, str]:
        """Image name -> content identity."""
        return {n: i.identity for n, i in self.infos.items()}

    @property
    def match_identities(self) -> dict[str, str]:
        """Image name -> what its matches depend on: its content and the turn it is matched upright from."""
        return {n: f"{i.identity}@{self.rotations[n]}" if self.rotations.get(n) else i.identity
                for n, i in self.infos.items()}


@dataclass(frozen=True)
class Stage:
    """One row of the stage table: where the output goes, what its key depends on, how to compute it,
    and what to read back into the scene's result."""

    name: str
    output: Callable[[SceneRun], Path]
    depends: Callable[[SceneRun], object]  # hashed with the previous stage's key
    compute: Callable[[SceneRun, Path], dict | None]
    collect: Callable[[SceneRun, Path, SceneResult], None]
    resumable: bool = False  # the stage resumes its own partial output (matching, pair by pair)


def _collect_pairs(s: SceneRun, out: Path, result: SceneResult) -> None:
    s.pairs = read_pairs(out)
    result.pairs = len(s.pairs)


def _orientation_inputs(s: SceneRun) -> object:
    """What the orientation stage depends on: its settings, and whether the matcher needs images upright."""
    return [s.config["orientation"], bool(getattr(s.matcher, "rotation_invariant", False))]


def _compute_orientation(s: SceneRun, out: Path) -> dict:
    conf = s.config["orientation"]
    if getattr(s.matcher, "rotation_invariant", False) or not conf["detect"]:
        why = "off (orientation.detect)" if not conf["detect"] else f"not needed ({s.matcher.name} is rotation invariant)"
        rotations: dict[str, int] = {}
    else:
        rotations = orientation.detect(s.scene.image_dir, s.names, s.pairs, conf, stop=s.stop("orientation"))
        turned = {n: d for n, d in rotations.items() if d}
        why = f"{len(turned)} of {len(rotations)} image(s) turned" + (
            ": " + ", ".join(f"{n} {d}" for n, d in sorted(turned.items())[:8]) if turned else "")
    logger.info("%s: orientation %s", s.scene.key, why)
    write_text_atomic(out, json.dumps({"rotations": {n: d for n, d in sorted(rotations.items()) if d}}, indent=1))
    return {"turned": sum(1 for d in rotations.values() if d)}


def _collect_orientation(s: SceneRun, out: Path, result: SceneResult) -> None:
    s.rotations = {n: int(d) for n, d in json.loads(out.read_text(encoding="utf-8"))["rotations"].items()}


def _compute_matches(s: SceneRun, out: Path) -> dict:
    if s.config["run"]["executor"] == "ray":
        from pipeline import ray_matching  # imports ray: only when asked for

        # the matcher in use (SIFT after a TopicFM fallback), so the actors build the same one
        conf = {**s.config["matcher"], "name": s.matcher.name}
        counts = ray_matching.run(conf, s.scene.image_dir, s.pairs, out, s.match_identities, s.config["run"]["ray"],
                                  signature=s.matcher.signature(), rotations=s.rotations,
                                  facts=match_pairs.matcher_facts(s.matcher), stop=s.stop("matches"))
    else:
        counts = match_pairs.run(s.matcher, s.scene.image_dir, s.pairs, out, s.match_identities, rotations=s.rotations,
                                 stop=s.stop("matches"))
    # Pairs that failed or were left for lack of time are matched by the next run (the stage is not done).
    return {"counts": counts, "complete": counts["failed"] == 0 and counts.get("skipped", 0) == 0}


def _collect_matches(s: SceneRun, out: Path, result: SceneResult) -> None:
    counts = s.info["matches"].get("counts") or {}
    result.pairs_matched = len(s.pairs) - int(counts.get("failed", 0)) - int(counts.get("skipped", 0))


def _cell_px(s: SceneRun) -> float | None:
    """The merge grid, from the matches file: none for matchers whose detections are shared across pairs."""
    shared = read_facts(s.paths["matches"]).get("shares_keypoints", False)
    return None if shared else float(s.config["keypoints"]["cell_px"])


def _working_scales(s: SceneRun) -> dict[str, float]:
    """Original / working size of each image for the matches' matcher, from the matches file (at least 1:
    matchers that upsample small images do not make them more precise than their pixels)."""
    size = read_facts(s.paths["matches"]).get("max_size")
    return {n: max(1.0, max(i.width, i.height) / float(size)) if size else 1.0 for n, i in s.infos.items()}


def _collect_verified(s: SceneRun, out: Path, result: SceneResult) -> None:
    result.pairs_verified = int(s.info["verification"].get("verified", 0))  # what verification.run recorded


def _timeout(s: SceneRun) -> float | None:
    """The time limit of one COLMAP call (``run.colmap_timeout_s``)."""
    value = s.config["run"]["colmap_timeout_s"]
    return None if value is None else float(value)


def _mapping_limits(s: SceneRun) -> tuple[float | None, float | None]:
    """(soft, hard) seconds for one mapping: half of ``run.colmap_timeout_s`` and all of it, the soft one
    cut to what the time budget leaves (:meth:`pipeline.budget.Deadline.mapping_seconds`), the hard one
    then to twice that plus 30 s."""
    hard = _timeout(s)
    soft = None if hard is None else hard / 2
    if s.deadline is not None:
        given = s.deadline.mapping_seconds()
        soft = given if soft is None else min(soft, given)
        hard = 2 * soft + 30 if hard is None else min(hard, 2 * soft + 30)
    return soft, hard


def _compute_mapping(s: SceneRun, out: Path) -> dict:
    if not int(s.info["verification"].get("verified", 0)):
        out.mkdir()
        return {"models": {}}
    soft, hard = _mapping_limits(s)
    models, mapped = mapping.run_with_info(s.config["mapping"], int(s.config["run"]["seed"]), s.paths["database"],
                                           s.scene.image_dir, out, hard, soft=soft)
    info: dict = {"models": {k: m.num_reg_images() for k, m in models.items()}, "cameras": len(set(s.groups.values())),
                  "mapper_models": mapped.get("mapper_models", [])}
    if (s.config["cameras"]["fallback_per_image"] and len(set(s.groups.values())) < len(s.groups)
            and not mapped["time_limited"] and (s.deadline is None or s.deadline.left() > MIN_MAPPING_S)):
        info["fallback"] = _check_grouping(s, out, models)
    if mapped["time_limited"]:
        info["complete"] = False  # the models are used now; the next run maps the scene again
    return info


def _check_grouping(s: SceneRun, out: Path, models: mapping.Models) -> dict:
    """The camera fallback: map again with one camera per image and keep that model when the grouped
    one registers fewer images, or its mean reprojection error exceeds ``cameras.fallback_error_ratio``
    times the per-image one (cameras wrongly shared: e.g. two lenses of one image size without EXIF)."""
    alt_db, alt_out = s.work / "database-per-image.db", s.work / "sparse-per-image"
    per_image = camera_groups(s.infos, "per_image")[0]
    try:
        database.run(s.config["cameras"], s.priors, per_image, s.paths["keypoints"], s.paths["verification"], s.pairs,
                     alt_db, _timeout(s))
        soft, hard = _mapping_limits(s)
        alt = mapping.run(s.config["mapping"], int(s.config["run"]["seed"]), alt_db, s.scene.image_dir, alt_out, hard,
                          soft=soft)
    except (OSError, RuntimeError) as exc:  # a full disk, a COLMAP crash or timeout: the grouped model stands
        why = fatal_io_error(exc) or f"{type(exc).__name__}: {exc}"
        logger.warning("%s: the per-image camera check failed (%s); keeping the grouped model", s.scene.key, why)
        for leftover in (alt_db, alt_out):
            with contextlib.suppress(OSError):
                remove_tree(leftover, s.work)
        return {"kept": "grouped", "error": why}
    finally:
        with contextlib.suppress(OSError):
            remove_tree(alt_db, s.work)
    min_size = int(s.config["mapping"]["min_model_size"])
    (n_grouped, all_grouped, neg_grouped) = mapping.model_score(models, min_size)
    (n_alt, all_alt, neg_alt) = mapping.model_score(alt, min_size)
    ratio = float(s.config["cameras"]["fallback_error_ratio"])
    keep = (n_alt, all_alt) > (n_grouped, all_grouped) or (
        (n_alt, all_alt) == (n_grouped, all_grouped) and -neg_grouped > ratio * -neg_alt)
    logger.info("%s: grouped cameras: %d images (%d in all models) at %.3f px; per-image cameras: %d images (%d) "
                "at %.3f px: kept %s", s.scene.key, n_grouped, all_grouped, -neg_grouped, n_alt, all_alt, -neg_alt,
                "per-image" if keep else "grouped")
    if keep:
        remove_tree(out, s.work)
        alt_out.rename(out)
    else:
        remove_tree(alt_out, s.work)
    return {"grouped": [n_grouped, all_grouped, round(-neg_grouped, 4)], "per_image": [n_alt, all_alt, round(-neg_alt, 4)],
            "kept": "per_image" if keep else "grouped"}


def _collect_models(s: SceneRun, out: Path, result: SceneResult) -> None:
    models = mapping.load_models(out)
    result.models = len(models)
    result.best_model = mapping.best_model(models)
    if result.best_model is None:
        result.problems.append("no model could be reconstructed")
        return
    result.model_dir = str(out / str(result.best_model))
    result.poses = mapping.poses_by_name(models[result.best_model])
    result.registered = len(result.poses)


def _nothing(s: SceneRun, out: Path, result: SceneResult) -> None:
    return None


STAGE_TABLE: tuple[Stage, ...] = (
    Stage("pairs", lambda s: s.work / "pairs.txt",
          lambda s: [s.identities, pairs.pairs_signature(s.config["pairs"], s.config["matcher"]["topicfm"],
                                                         (s.scene.dataset, s.scene.scene))],
          lambda s, out: {"counts": pairs.run(s.config["pairs"], s.config["matcher"]["topicfm"], s.scene.image_dir,
                                              s.names, out, (s.scene.dataset, s.scene.scene))},
          _collect_pairs),
    Stage("orientation", lambda s: s.work / "orientation.json", _orientation_inputs, _compute_orientation,
          _collect_orientation),
    Stage("matches", lambda s: s.work / match_pairs.output_name(s.matcher),
          lambda s: s.matcher.signature(), _compute_matches, _collect_matches, resumable=True),
    Stage("keypoints", lambda s: s.work / "keypoints.h5", _cell_px,
          lambda s, out: keypoints.run(_cell_px(s), s.paths["matches"], s.pairs, out, s.match_identities), _nothing),
    Stage("verification", lambda s: s.work / "verified.h5",
          lambda s: [s.config["verification"], s.config["run"]["seed"], _working_scales(s)],
          lambda s, out: verification.run(s.config["verification"], s.paths["keypoints"], s.pairs, out,
                                          seed=int(s.config["run"]["seed"]), scales=_working_scales(s),
                                          stop=s.stop("verification")),
          _collect_verified),
    Stage("database", lambda s: s.work / "database.db",
          lambda s: [s.config["cameras"], {n: asdict(p) for n, p in s.priors.items()}, s.groups],
          lambda s, out: database.run(s.config["cameras"], s.priors, s.groups, s.paths["keypoints"],
                                      s.paths["verification"], s.pairs, out, _timeout(s)),
          _nothing),
    Stage("mapping", lambda s: s.work / "sparse", lambda s: [s.config["mapping"], s.config["run"]["seed"]],
          _compute_mapping, _collect_models),
)
assert tuple(st.name for st in STAGE_TABLE) == STAGES[1:]


@contextlib.contextmanager
def _timed(result: SceneResult, stage: str) -> Iterator[None]:
    """Add the elapsed time of the ``with`` block to ``result.times[stage]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        result.times[stage] = round(result.times.get(stage, 0.0) + time.perf_counter() - t0, 3)


def _survey(s: SceneRun, result: SceneResult) -> None:
    """The images stage: identity, size and EXIF of every image (``images.json``), and camera priors."""
    survey_path = s.work / "images.json"
    s.infos, problems = survey_images(s.scene.image_dir, s.scene.names, read_survey(survey_path))
    for p in problems:
        logger.error("%s: %s", s.scene.key, p)
    result.problems += problems
    write_survey(survey_path, s.infos)
    s.priors = camera_priors(s.infos, float(s.config["cameras"]["focal_prior"]))
    s.groups, reason = camera_groups(s.infos, s.config["cameras"]["mode"])
    logger.info("%s: cameras %s", s.scene.key, reason)
    s.paths["images"] = survey_path
    result.files["images"] = survey_path.name
    result.valid_images = len(s.infos)


def reconstruct_scene(scene: SceneInput, work: Path, config: dict, matchers: MatcherProvider | None,
                      stop_after: str | None = None, deadline: Deadline | None = None) -> SceneResult:
    """Run every stage of one scene in ``work`` (resuming from what is cached); never raises for bad input.

    ``matchers=None``: the stages up to matching are not run but taken as ``stages.json`` recorded them
    (a Ray task after the driver matched); ``deadline``: the time budget's share of this scene. When it runs
    out, the orientation look and matching stop first, what was matched is verified and mapped within what
    is left (:class:`pipeline.budget.Deadline`), and the scene is ``partial``: the next run does the rest.
    """
    result = SceneResult(scene.key, images=len(scene.names), problems=list(scene.problems))
    for p in scene.problems:
        logger.error("%s: %s", scene.key, p)
    if not scene.image_dir.is_dir() or not scene.names:
        return result
    work.mkdir(parents=True, exist_ok=True)
    s = SceneRun(scene, work, config, matchers, deadline)
    try:
        with _timed(result, "images"):
            _survey(s, result)
    except KeyboardInterrupt as exc:
        raise Interrupted(scene.key, "images", exc) from None
    if len(s.names) < 2:
        msg = f"{scene.image_dir}: {len(s.names)} usable image(s); at least 2 are needed to reconstruct"
        result.problems.append(msg)
        logger.error("%s: %s", scene.key, msg)
        return result
    if stop_after == "images":
        return result
    previous = stage_key(s.identities)
    recorded = _recorded(s) if matchers is None else {}
    for stage in STAGE_TABLE:
        try:
            with _timed(result, stage.name):
                if stage.name in recorded:
                    out, key = recorded[stage.name]
                    result.status[stage.name], s.info[stage.name] = "cached", done_info(out)
                else:
                    out = stage.output(s)
                    key = stage_key(previous, stage.depends(s))
                    result.status[stage.name], s.info[stage.name] = run_stage(
                        out, key, functools.partial(stage.compute, s, out), resumable=stage.resumable)
                # An incomplete output (pairs that failed to match, or were left for lack of time) gives later
                # stages another key, which says how far it got: neither the complete rerun nor one that gets
                # further reuses what was built on it.
                if result.status[stage.name] == "incomplete":
                    previous = stage_key(key, "incomplete", s.info[stage.name])
                    result.partial = True
                else:
                    previous = key
                s.keys[stage.name], s.paths[stage.name] = key, out
                result.files[stage.name] = out.name
                _write_manifest(s, result)
                stage.collect(s, out, result)
        except KeyboardInterrupt as exc:
            raise Interrupted(scene.key, stage.name, exc) from None
        if stop_after == stage.name:
            break
    return result


def _recorded(s: SceneRun) -> dict[str, tuple[Path, str]]:
    """The outputs and keys ``stages.json`` recorded for the matcher's stages, each still done."""
    manifest = read_json(s.work / "stages.json")
    manifest = manifest if isinstance(manifest, dict) else {}
    found = {}
    for name in MATCHER_STAGES:
        entry = manifest.get(name) or {}
        out = s.work / str(entry.get("file", ""))
        if not entry or not is_done(out, str(entry.get("key"))):
            raise RuntimeError(f"{s.scene.key}: its {name} stage was not done before (no usable entry in "
                               f"{s.work / 'stages.json'}); run the scene with its matcher first")
        found[name] = (out, str(entry["key"]))
    return found


def _write_manifest(s: SceneRun, result: SceneResult) -> None:
    """``stages.json``: each stage's output file, key and status in this run (read by the pictures)."""
    manifest = {name: {"file": s.paths[name].name, "key": s.keys[name], "status": result.status[name]} for name in s.keys}
    write_text_atomic(s.work / "stages.json", json.dumps(manifest, indent=1, sort_keys=True))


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
    """The scene's work folder ``work/<dataset>/<scene>`` (long names shortened, :func:`pipeline.paths.work_name`);
    UnsafePathError when it would lie outside ``work``."""
    return inside(work, work_name(scene.dataset), work_name(scene.scene), what=f"the work folder of scene {scene.key}")
