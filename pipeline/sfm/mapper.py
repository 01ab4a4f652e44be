"""Sparse reconstruction of a COLMAP database with pycolmap (incremental by default, global as an option),
as the mapping stage and the camera check use it.

Models are written to ``<out>/<k>/``, largest first; the one with the most registered images is the result.
All of COLMAP's work runs in a child process (:func:`pipeline.infra.isolation.run_isolated`), stopped past
the time limit ``run.colmap_timeout_s``; incremental mapping is asked to finish by a soft limit (half of it,
or what the time budget leaves), keeping the models it has.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import pycolmap

from pipeline.infra.isolation import run_isolated
from pipeline.infra.paths import remove_tree
from pipeline.io.models import Models, best_model, largest_first, load_models
from pipeline.sfm import principal_point
from pipeline.sfm.merging import merge_models, with_best

logger = logging.getLogger(__name__)


class _Clock:
    """The soft time limit of one mapping: what is left of it for each incremental mapping call."""

    def __init__(self, seconds: float | None) -> None:
        self.end = None if seconds is None else time.monotonic() + seconds
        self.limited = False

    def left(self) -> int:
        """Whole seconds left (-1: no limit; at least 1 once started, so COLMAP still returns a model)."""
        if self.end is None:
            return -1
        return max(1, int(self.end - time.monotonic()))

    def check(self) -> None:
        """Note whether the limit was reached (the models may then be incomplete)."""
        if self.end is not None and time.monotonic() >= self.end - 1:
            self.limited = True


def _incremental_options(conf: dict, seed: int, relaxed: bool = False, clock: _Clock | None = None
                         ) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=seed,
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
        ba_refine_principal_point=conf["principal_point"]["mode"] == "always",
        extract_colors=False,
    )
    if clock is not None:
        opts.max_runtime_seconds = clock.left()
    opts.mapper.init_min_num_inliers = int(conf["init_min_num_inliers"])
    opts.mapper.abs_pose_min_num_inliers = int(conf["abs_pose_min_num_inliers"])
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = int(conf["num_threads"])
    if relaxed:
        r = conf["relaxed"]
        opts.min_num_matches = 1  # every verified pair of the database (verification.min_inliers decided which)
        opts.mapper.abs_pose_min_num_inliers = int(r["abs_pose_min_num_inliers"])
        opts.mapper.abs_pose_min_inlier_ratio = float(r["abs_pose_min_inlier_ratio"])
        opts.mapper.abs_pose_max_error = float(r["abs_pose_max_error"])
        opts.mapper.max_reg_trials = int(r["max_reg_trials"])
    return opts


def _ba_options(conf: dict) -> pycolmap.BundleAdjustmentOptions:
    """Options of the extra global bundle adjustments (merge, ``final_ba``): the mapper's threads and
    principal-point setting (one thread keeps reruns byte-identical)."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = conf["principal_point"]["mode"] == "always"
    opts.ceres.solver_options.num_threads = int(conf["num_threads"])
    return opts


def _global_options(conf: dict, seed: int) -> pycolmap.GlobalPipelineOptions:
    return pycolmap.GlobalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=seed,
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
    )


def model_score(models: Models, min_size: int = 3) -> tuple[int, int, float]:
    """How good a set of models is, compared in this order: images registered in the largest model (the
    one an IMC2023/2024 submission takes), images registered in all models of at least ``min_size``
    images (what the other models add: an IMC2025 cluster each), minus the largest model's mean
    reprojection error."""
    k = best_model(models)
    if k is None:
        return (0, 0, 0.0)
    names = {im.name for m in models.values() if m.num_reg_images() >= min_size
             for im in m.images.values() if im.has_pose}
    return (models[k].num_reg_images(), len(names), -float(models[k].compute_mean_reprojection_error()))


def _attempts(conf: dict, seed: int, database: Path, image_dir: Path, work: Path, clock: _Clock) -> Models:
    """``mapping.attempts`` incremental mappings with seeds ``seed, seed+1, ...``; the best set of models."""
    best: Models = {}
    best_score = (0, 0, 0.0)
    for k in range(int(conf["attempts"])):
        if k and clock.limited:
            break
        out = work / f"attempt-{k}"
        out.mkdir()
        models = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(out),
                                                   _incremental_options(conf, seed + k, clock=clock)))
        clock.check()
        score = model_score(models, int(conf["min_model_size"]))
        if k == 0 or score > best_score:
            if k:
                logger.info("mapping attempt %d (seed %d) is better: %s vs %s", k, seed + k,
                            score, best_score)
            best, best_score = models, score
    return best


def _relaxed_pass(conf: dict, seed: int, database: Path, image_dir: Path, work: Path, models: Models,
                  clock: _Clock) -> Models:
    """Register leftover images into the best model with relaxed pose thresholds, continuing from it.

    Images of the other models that connect to it are registered too (the models are merged); a model
    left with no image outside the best one is dropped.
    """
    k = best_model(models)
    if k is None:
        return models
    with pycolmap.Database.open(str(database)) as db:
        total = db.num_images()
    if models[k].num_reg_images() >= total:
        return models
    start, out = work / "relaxed-input", work / "relaxed"
    start.mkdir()
    out.mkdir()
    models[k].write(str(start))
    grown = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(out),
                                              _incremental_options(conf, seed, relaxed=True, clock=clock),
                                              input_path=str(start)))
    clock.check()
    g = best_model(grown)
    if g is None or grown[g].num_reg_images() <= models[k].num_reg_images():
        return models
    result = with_best(grown[g], [m for i, m in models.items() if i != k])
    logger.info("relaxed pass: best model %d -> %d images (%d other model(s) merged into it)",
                models[k].num_reg_images(), grown[g].num_reg_images(), len(models) - len(result))
    return result


def run(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, timeout: float | None = None,
        isolated: bool = True, soft: float | None = None) -> Models:
    """Map ``database`` into ``out_dir/<k>/`` (``conf``: the ``mapping`` section, ``seed``: ``run.seed``),
    replacing it atomically; return the models by index (0 = the most registered images). See
    :func:`run_with_info`."""
    return run_with_info(conf, seed, database, image_dir, out_dir, timeout, isolated, soft)[0]


def run_with_info(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, timeout: float | None = None,
                  isolated: bool = True, soft: float | None = None) -> tuple[Models, dict]:
    """:func:`run`, plus what happened: ``{"time_limited": bool}`` (the soft limit, ``soft`` seconds or half
    of ``timeout``, was reached, so the models may lack images a longer run would register).

    Incremental mapping runs ``attempts`` times (different seeds) and keeps the best; with
    ``merge_models``, other models that align with the best one are merged into it
    (:mod:`pipeline.sfm.merging`); then, with ``relaxed_pass``, leftover images are registered into the best model with relaxed thresholds
    (merging the models they belong to); ``final_ba`` adds one more global bundle adjustment. It all
    runs in a child process, stopped (IsolatedTimeout) past ``timeout`` seconds (``isolated=False``:
    in this process, without the hard limit). COLMAP writes into a database it maps (it adds rigs and
    frames), so the mapping reads a copy: ``database`` stays as its stage wrote it.
    """
    out_dir = Path(out_dir)
    if soft is None and timeout is not None:
        soft = timeout / 2
    call = (conf, int(seed), Path(database), Path(image_dir), out_dir, soft)
    if isolated:
        info = run_isolated(_map, call, f"mapping of {database}", timeout, disk=out_dir.parent)
    else:
        info = _map(*call)
    return load_models(out_dir), info


def _map(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, soft_limit: float | None) -> dict:
    """The body of :func:`run_with_info`, in the child process: writes ``out_dir``, returns its info."""
    clock = _Clock(soft_limit)
    partial = out_dir.with_name(out_dir.name + ".partial")
    remove_tree(partial, out_dir.parent)
    partial.mkdir(parents=True)
    scratch = partial / "scratch"
    scratch.mkdir()
    source, database = database, Path(shutil.copy2(database, scratch / "database.db"))  # COLMAP writes into what it maps
    mapper_sizes: list[int] = []
    if conf["method"] == "incremental":
        models = _attempts(conf, seed, database, image_dir, scratch, clock)
        mapper_sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        if len(models) > 1:
            logger.info("mapping: the mapper gave %d models (%s images)", len(models), ", ".join(map(str, mapper_sizes)))
        if conf["merge_models"] and len(models) > 1:
            m = conf["merge"]
            triangulation = _incremental_options(conf, seed)
            triangulation.min_num_matches = 1  # every verified pair of the database makes tracks
            models = merge_models(models, database, image_dir, scratch / "merge", triangulation, _ba_options(conf),
                                  int(m["min_inliers"]), float(m["max_relative_error"]), seed)
        if conf["relaxed_pass"] and not clock.limited:
            models = _relaxed_pass(conf, seed, database, image_dir, scratch, models, clock)
    elif conf["method"] == "global":
        models = dict(pycolmap.global_mapping(str(database), str(image_dir), str(scratch), _global_options(conf, seed)))
    else:
        raise ValueError(f"mapping.method must be 'incremental' or 'global', got {conf['method']!r}")
    if conf["final_ba"] and models:
        best = models[best_model(models)]
        pycolmap.bundle_adjustment(best, _ba_options(conf))
    pp = conf["principal_point"]
    if pp["mode"] == "where_determined":
        ba_options = _ba_options(conf)
        for k in list(models):
            models[k], _ = principal_point.refine(models[k], ba_options, float(pp["max_sigma"]), int(pp["min_images"]))
    models = largest_first(models)
    remove_tree(scratch, partial)
    # Write every model ourselves so sparse/<k>/ always matches the returned dict.
    for k, rec in models.items():
        (partial / str(k)).mkdir()
        rec.write(str(partial / str(k)))
    remove_tree(out_dir, out_dir.parent)
    partial.rename(out_dir)
    if clock.limited:
        logger.warning("mapping of %s reached its time limit (%.0f s, half of run.colmap_timeout_s): keeping the "
                       "%d model(s) it has", source, soft_limit, len(models))
    return {"time_limited": clock.limited, "mapper_models": mapper_sizes}
