"""The reconstruction pipeline, scene by scene: IMC data or a folder of images in, COLMAP models and
an IMC submission out.

Per scene, in ``WORK/<dataset>/<scene>/``, the stages of ``STAGE_TABLE`` run in order, each one
function with one output, reused when its sidecar key matches (:mod:`pipeline.cache`)::

    images.json -> pairs.txt -> matches-<matcher>-<hash>.h5 -> keypoints.h5 -> verified.h5
                -> database.db -> sparse/<k>/

``stages.json`` records the files this run used. The submission is rewritten (atomically) after
every scene, so an interrupted run always leaves a valid file with every expected row.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pipeline import database, hardware, keypoints, mapping, match_pairs, orientation, pairs, verification
from pipeline.atomic import write_text_atomic
from pipeline.cache import done_info, run_stage, stage_key
from pipeline.cameras import CameraPrior, camera_groups, camera_priors
from pipeline.config import save_config
from pipeline.failures import Interrupted, fatal_io_error
from pipeline.geometry import Pose
from pipeline.images import IMAGE_EXTENSIONS, ImageInfo, read_survey, survey_images, write_survey
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.layout import DataLayout, SceneInput, detect_layout
from pipeline.locks import run_lock
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.matchers.provider import MatcherProvider
from pipeline.paths import check_removable, check_roots, inside, protected, remove_tree
from pipeline.runtime import seed_everything, set_colmap_log_level
from pipeline.submission import read_previous_submission, write_submission
from pipeline.summary import STAGES, RunSummary, SceneResult

logger = logging.getLogger(__name__)

__all__ = ["STAGES", "STAGE_TABLE", "RunSummary", "SceneResult", "reconstruct_scene", "run"]


@dataclass
class SceneRun:
    """What one scene's stages share: its inputs and config, and what earlier stages produced."""

    scene: SceneInput
    work: Path
    config: dict
    matchers: MatcherProvider
    infos: dict[str, ImageInfo] = field(default_factory=dict)
    priors: dict[str, CameraPrior] = field(default_factory=dict)
    groups: dict[str, int] = field(default_factory=dict)  # camera index of each image
    pairs: list[Pair] = field(default_factory=list)
    rotations: dict[str, int] = field(default_factory=dict)  # degrees each image is turned by (pipeline.orientation)
    keys: dict[str, str] = field(default_factory=dict)
    match_counts: dict[str, int] = field(default_factory=dict)  # this run's matching (also when not marked done)
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        """The scene's usable images, sorted."""
        return sorted(self.infos)

    @property
    def matcher(self) -> Matcher:
        """The matcher for this scene's config (built once per run)."""
        return self.matchers.get(self.config)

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
        rotations = orientation.detect(s.scene.image_dir, s.names, s.pairs, conf)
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
                                  signature=s.matcher.signature(), rotations=s.rotations)
    else:
        counts = match_pairs.run(s.matcher, s.scene.image_dir, s.pairs, out, s.match_identities, rotations=s.rotations)
    s.match_counts = counts
    return {"counts": counts, "complete": counts["failed"] == 0}  # failed pairs: retried by the next run


def _collect_matches(s: SceneRun, out: Path, result: SceneResult) -> None:
    counts = done_info(out).get("counts") or s.match_counts
    result.pairs_matched = len(s.pairs) - int(counts.get("failed", 0))


def _cell_px(s: SceneRun) -> float | None:
    """The merge grid: none for matchers whose detections are shared across pairs."""
    m = s.matcher
    return None if isinstance(m, FeatureMatcher) and m.shares_keypoints else float(s.config["merge"]["cell_px"])


def _working_scales(s: SceneRun) -> dict[str, float]:
    """Original / working size of each image for the matcher in use (at least 1: matchers that upsample
    small images do not make them more precise than their pixels)."""
    size = s.config["matcher"][s.matcher.name]["max_size"]
    return {n: max(1.0, max(i.width, i.height) / float(size)) if size else 1.0 for n, i in s.infos.items()}


def _collect_verified(s: SceneRun, out: Path, result: SceneResult) -> None:
    result.pairs_verified = int(done_info(out)["verified"])  # what verification.run recorded


def _timeout(s: SceneRun) -> float | None:
    """The time limit of one COLMAP call (``run.colmap_timeout_s``)."""
    value = s.config["run"]["colmap_timeout_s"]
    return None if value is None else float(value)


def _compute_mapping(s: SceneRun, out: Path) -> dict:
    if not done_info(s.paths["verification"])["verified"]:
        out.mkdir()
        return {"models": {}}
    models, mapped = mapping.run_with_info(s.config["mapping"], s.paths["database"], s.scene.image_dir, out, _timeout(s))
    info: dict = {"models": {k: m.num_reg_images() for k, m in models.items()}, "cameras": len(set(s.groups.values()))}
    if s.config["cameras"]["fallback_per_image"] and len(set(s.groups.values())) < len(s.groups) and not mapped["time_limited"]:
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
        alt = mapping.run(s.config["mapping"], alt_db, s.scene.image_dir, alt_out, _timeout(s))
    finally:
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
          lambda s: [s.identities, pairs.pairs_signature(s.config["pairs"], s.config["matcher"]["topicfm"])],
          lambda s, out: {"counts": pairs.run(s.config["pairs"], s.config["matcher"]["topicfm"], s.scene.image_dir,
                                              s.names, out)},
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
                                          seed=int(s.config["run"]["seed"]), scales=_working_scales(s)),
          _collect_verified),
    Stage("database", lambda s: s.work / "database.db",
          lambda s: [s.config["cameras"], {n: asdict(p) for n, p in s.priors.items()}, s.groups],
          lambda s, out: database.run(s.config["cameras"], s.priors, s.groups, s.paths["keypoints"],
                                      s.paths["verification"], s.pairs, out, _timeout(s)),
          _nothing),
    Stage("mapping", lambda s: s.work / "sparse", lambda s: s.config["mapping"], _compute_mapping, _collect_models),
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


def reconstruct_scene(scene: SceneInput, work: Path, config: dict, matchers: MatcherProvider,
                      stop_after: str | None = None) -> SceneResult:
    """Run every stage of one scene in ``work`` (resuming from what is cached); never raises for bad input."""
    result = SceneResult(scene.key, images=len(scene.names), problems=list(scene.problems))
    for p in scene.problems:
        logger.error("%s: %s", scene.key, p)
    if not scene.image_dir.is_dir() or not scene.names:
        return result
    work.mkdir(parents=True, exist_ok=True)
    s = SceneRun(scene, work, config, matchers)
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
    for stage in STAGE_TABLE:
        try:
            with _timed(result, stage.name):
                out = stage.output(s)
                key = stage_key(previous, stage.depends(s))
                result.status[stage.name] = run_stage(out, key, functools.partial(stage.compute, s, out),
                                                      resumable=stage.resumable)
                # An incomplete output (pairs that failed to match) gives later stages another key, so the
                # complete rerun does not reuse what was built on it.
                previous = key if result.status[stage.name] != "incomplete" else stage_key(key, "incomplete")
                s.keys[stage.name], s.paths[stage.name] = key, out
                result.files[stage.name] = out.name
                _write_manifest(s, result)
                stage.collect(s, out, result)
        except KeyboardInterrupt as exc:
            raise Interrupted(scene.key, stage.name, exc) from None
        if stop_after == stage.name:
            break
    return result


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


def run(
    data: str | Path,
    out: str | Path,
    config: dict,
    work: str | Path = "work",
    scenes: list[str] | None = None,
    split: str | None = None,
    stop_after: str | None = None,
    plan: Callable[[SceneInput, dict, float], dict] | None = None,
    fresh: bool = False,
) -> RunSummary:
    """Reconstruct every scene of ``data`` and write the submission ``out``; see the module docstring.

    ``plan(scene, config, elapsed_seconds)``, when given, returns the config to use for that scene
    (e.g. a time budget that lowers resolution or pair counts for late scenes). The registered rows of
    an existing submission at ``out`` are kept for every scene this run does not finish (interrupted,
    failed, or stopped early), so a rerun never leaves fewer results than it started from; ``fresh``
    clears each scene's cached stages before the scene is redone (its rows are replaced once it is).
    The run holds the locks of ``work`` and ``out`` (:mod:`pipeline.locks`) throughout.
    """
    t0 = time.perf_counter()
    work, out, data = Path(work), Path(out), Path(data)
    with contextlib.ExitStack() as held:
        held.enter_context(run_lock(work))
        layout: DataLayout = detect_layout(data, split=split, scenes=scenes)
        logger.info("found %s", layout.describe())
        check_roots(data, work, out, IMAGE_EXTENSIONS)
        guarded = protected(data, work, [s.image_dir for s in layout.scenes])
        for scene in layout.scenes:  # every scene's work folder stays under --work, checked before any work
            folder = scene_work_dir(work, scene)
            if fresh:
                check_removable(folder, work, guarded)
        held.enter_context(run_lock(work, out))  # the submission's lock, once --out is known to be safe
        if scenes and out.is_file() and layout.sample_submission is None:
            layout.rows = layout.all_rows  # the other scenes' rows of --out stay as they are
        matchers = start_run(config, work)
        # Kept until each scene is redone (with fresh too): a killed rerun never leaves fewer rows than before.
        poses: dict[tuple[str, str, str], Pose] = read_previous_submission(out, layout.rows)
        if poses:
            logger.info("%s: keeping its %d registered row(s) until their scenes are redone", out, len(poses))
        write_submission(out, layout.rows, poses)
        if _parallel_scenes(config, layout, plan, stop_after):
            results = _run_scenes_on_ray(layout, work, config, matchers, poses, out, fresh, guarded)
        else:
            results = _run_scenes_in_order(layout, work, config, matchers, poses, out, fresh, stop_after, plan, t0,
                                           guarded)
        summary = RunSummary(layout.describe(), matchers.name, matchers.fallback, str(out), results,
                             time.perf_counter() - t0, layout.split)
        write_text_atomic(work / "summary.json", json.dumps(summary.to_json(), indent=1, sort_keys=True))
    return summary


def _run_scenes_in_order(layout: DataLayout, work: Path, config: dict, matchers: MatcherProvider,
                         poses: dict[tuple[str, str, str], Pose], out: Path, fresh: bool, stop_after: str | None,
                         plan: Callable[[SceneInput, dict, float], dict] | None, t0: float, guarded: list[Path]
                         ) -> list[SceneResult]:
    """Every scene, one after another; the submission is rewritten after each scene."""
    results = []
    for scene in layout.scenes:
        logger.info("scene %s: %d image(s)", scene.key, len(scene.names))
        scene_work = _scene_work(work, scene, fresh, guarded)
        scene_config = plan(scene, config, time.perf_counter() - t0) if plan else config
        try:
            res = reconstruct_scene(scene, scene_work, scene_config, matchers, stop_after)
        except Exception as exc:  # one broken scene must not cost the others their rows
            if fatal_io_error(exc):
                raise  # a full or unwritable disk: the next scene would fail the same way
            logger.error("scene %s failed: %s", scene.key, exc)
            logger.debug("%s", traceback.format_exc())
            res = SceneResult.failed(scene.key, len(scene.names), scene.problems, exc)
        _merge_poses(poses, scene, res)
        results.append(res)
        write_submission(out, layout.rows, poses)
        logger.info("scene %s: %d/%d registered (%s)%s", scene.key, res.registered, res.images,
                    ", ".join(f"{k} {v:.1f}s" for k, v in res.times.items()),
                    f"; model {res.model_dir}" if res.model_dir else "")
    return results


def scene_work_dir(work: Path, scene: SceneInput) -> Path:
    """The scene's work folder ``work/<dataset>/<scene>``; UnsafePathError when it would lie outside ``work``."""
    return inside(work, scene.dataset, scene.scene, what=f"the work folder of scene {scene.key}")


def _scene_work(work: Path, scene: SceneInput, fresh: bool, guarded: list[Path]) -> Path:
    """The scene's work folder, emptied first with ``fresh`` (never anything outside ``work``, nor the
    ``guarded`` input folders)."""
    scene_work = scene_work_dir(work, scene)
    if fresh:
        remove_tree(scene_work, work, protect=guarded)
    return scene_work


def _parallel_scenes(config: dict, layout: DataLayout, plan: Callable | None, stop_after: str | None) -> bool:
    """Whether the stages after matching run as Ray tasks, one scene per task (``run.ray.parallel_scenes``)."""
    return (config["run"]["executor"] == "ray" and bool(config["run"]["ray"]["parallel_scenes"]) and plan is None
            and stop_after is None and len(layout.scenes) > 1)


def _run_scenes_on_ray(layout: DataLayout, work: Path, config: dict, matchers: MatcherProvider,
                       poses: dict[tuple[str, str, str], Pose], out: Path, fresh: bool, guarded: list[Path]
                       ) -> list[SceneResult]:
    """Every scene's matching on the driver (through the matching actors), then the later stages as Ray
    tasks; the submission is rewritten after each task. Results in layout order."""
    from pipeline import ray_scenes  # imports ray: only when asked for

    jobs = []
    for scene in layout.scenes:
        scene_work = _scene_work(work, scene, fresh, guarded)
        logger.info("scene %s: %d image(s), matching", scene.key, len(scene.names))
        try:
            reconstruct_scene(scene, scene_work, config, matchers, stop_after="matches")
        except Exception as exc:  # the task reports the scene's failure (its stages find the same problem)
            if fatal_io_error(exc):
                raise
            logger.error("scene %s: matching failed: %s", scene.key, exc)
        jobs.append((scene, scene_work))
    done: dict[str, SceneResult] = {}

    def finished(scene: SceneInput, res: SceneResult) -> None:
        _merge_poses(poses, scene, res)
        done[scene.key] = res
        write_submission(out, layout.rows, poses)
        logger.info("scene %s: %d/%d registered (task %s)", scene.key, res.registered, res.images,
                    ", ".join(f"{k} {v:.1f}s" for k, v in res.times.items()))

    ray_scenes.run_scenes(reconstruct_scene, jobs, config, matchers.get(config), finished)
    return [done[s.key] for s in layout.scenes]


def _merge_poses(poses: dict[tuple[str, str, str], Pose], scene: SceneInput, res: SceneResult) -> None:
    """Replace a scene's rows by this run's poses when the scene was reconstructed to the end; otherwise
    keep the rows an earlier submission had for it (and say so)."""
    keys = [(scene.dataset, scene.scene, n) for n in scene.names]
    if "mapping" not in res.status:
        kept = sum(k in poses for k in keys)
        if kept:
            res.kept_previous = kept
            logger.warning("scene %s was not finished: keeping its %d registered row(s) from the earlier submission",
                           scene.key, kept)
        return
    for k in keys:
        poses.pop(k, None)
    for name, pose in res.poses.items():
        poses[(scene.dataset, scene.scene, name)] = pose
