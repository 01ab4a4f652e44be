"""Stage 6: sparse reconstruction with pycolmap (incremental by default, global as an option).

Models are written to ``sparse/<k>/``; the one with the most registered images is the result.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from pipeline import principal_point
from pipeline.merging import Models, merge_models, with_best

logger = logging.getLogger(__name__)

def _incremental_options(conf: dict, seed: int, relaxed: bool = False) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=seed,
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
        ba_refine_principal_point=bool(conf["ba_refine_principal_point"]),
        extract_colors=False,
    )
    opts.mapper.init_min_num_inliers = int(conf["init_min_num_inliers"])
    opts.mapper.abs_pose_min_num_inliers = int(conf["abs_pose_min_num_inliers"])
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = int(conf["num_threads"])
    if relaxed:
        r = conf["relaxed"]
        opts.min_num_matches = int(r["min_num_matches"])
        opts.mapper.abs_pose_min_num_inliers = int(r["abs_pose_min_num_inliers"])
        opts.mapper.abs_pose_min_inlier_ratio = float(r["abs_pose_min_inlier_ratio"])
        opts.mapper.abs_pose_max_error = float(r["abs_pose_max_error"])
        opts.mapper.max_reg_trials = int(r["max_reg_trials"])
    return opts


def _ba_options(conf: dict) -> pycolmap.BundleAdjustmentOptions:
    """Options of the extra global bundle adjustments (merge, ``final_ba``): the mapper's threads and
    principal-point setting (one thread keeps reruns byte-identical)."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = bool(conf["ba_refine_principal_point"])
    opts.ceres.solver_options.num_threads = int(conf["num_threads"])
    return opts


def _global_options(conf: dict) -> pycolmap.GlobalPipelineOptions:
    return pycolmap.GlobalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=int(conf["seed"]),
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
    )


def model_score(models: Models) -> tuple[int, float]:
    """How good a set of models is: (images registered in the best model, minus its mean reprojection error)."""
    k = best_model(models)
    if k is None:
        return (0, 0.0)
    return (models[k].num_reg_images(), -float(models[k].compute_mean_reprojection_error()))


def _attempts(conf: dict, database: Path, image_dir: Path, work: Path) -> Models:
    """``mapping.attempts`` incremental mappings with seeds ``seed, seed+1, ...``; the best set of models."""
    best: Models = {}
    best_score = (0, 0.0)
    for k in range(int(conf["attempts"])):
        out = work / f"attempt-{k}"
        out.mkdir()
        models = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(out),
                                                   _incremental_options(conf, int(conf["seed"]) + k)))
        score = model_score(models)
        if k == 0 or score > best_score:
            if k:
                logger.info("mapping attempt %d (seed %d) is better: %s vs %s", k, int(conf["seed"]) + k,
                            score, best_score)
            best, best_score = models, score
    return best


def _relaxed_pass(conf: dict, database: Path, image_dir: Path, work: Path, models: Models) -> Models:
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
                                              _incremental_options(conf, int(conf["seed"]), relaxed=True),
                                              input_path=str(start)))
    g = best_model(grown)
    if g is None or grown[g].num_reg_images() <= models[k].num_reg_images():
        return models
    result = with_best(grown[g], [m for i, m in models.items() if i != k])
    logger.info("relaxed pass: best model %d -> %d images (%d other model(s) merged into it)",
                models[k].num_reg_images(), grown[g].num_reg_images(), len(models) - len(result))
    return result


def run(conf: dict, database: Path, image_dir: Path, out_dir: Path) -> Models:
    """Map ``database`` into ``out_dir/<k>/`` (``conf``: the ``mapping`` section), replacing it
    atomically; return the models by index (0 = the most registered images).

    Incremental mapping runs ``attempts`` times (different seeds) and keeps the best; with
    ``merge_models``, other models that align with the best one are merged into it
    (:mod:`pipeline.merging`); then, with ``relaxed_pass``, leftover images are registered into the best model with relaxed thresholds
    (merging the models they belong to); ``final_ba`` adds one more global bundle adjustment.
    """
    partial = out_dir.with_name(out_dir.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    scratch = partial / "scratch"
    scratch.mkdir()
    if conf["method"] == "incremental":
        models = _attempts(conf, database, image_dir, scratch)
        if conf["merge_models"] and len(models) > 1:
            m = conf["merge"]
            triangulation = _incremental_options(conf, int(conf["seed"]))
            triangulation.min_num_matches = int(m["min_num_matches"])
            models = merge_models(models, database, image_dir, scratch / "merge", triangulation, _ba_options(conf),
                                  int(m["min_inliers"]), float(m["max_relative_error"]), int(conf["seed"]))
        if conf["relaxed_pass"]:
            models = _relaxed_pass(conf, database, image_dir, scratch, models)
    elif conf["method"] == "global":
        models = dict(pycolmap.global_mapping(str(database), str(image_dir), str(scratch), _global_options(conf)))
    else:
        raise ValueError(f"mapping.method must be 'incremental' or 'global', got {conf['method']!r}")
    if conf["final_ba"] and models:
        best = models[best_model(models)]
        pycolmap.bundle_adjustment(best, _ba_options(conf))
    pp = conf["principal_point"]
    if pp["refine"] and not conf["ba_refine_principal_point"]:
        ba_options = _ba_options(conf)
        for k in list(models):
            models[k], _ = principal_point.refine(models[k], ba_options, float(pp["max_sigma"]), int(pp["min_images"]))
    models = _ordered(models)
    shutil.rmtree(scratch)
    # Write every model ourselves so sparse/<k>/ always matches the returned dict.
    for k, rec in models.items():
        (partial / str(k)).mkdir()
        rec.write(str(partial / str(k)))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    partial.rename(out_dir)
    return models


def _ordered(models: Models) -> Models:
    """Models renumbered 0, 1, ... by registered images (most first; ties keep their order)."""
    order = sorted(models, key=lambda k: (-models[k].num_reg_images(), k))
    return {i: models[k] for i, k in enumerate(order)}


def load_models(out_dir: Path) -> dict[int, pycolmap.Reconstruction]:
    """Read the models of ``sparse/`` back from disk."""
    models = {}
    if out_dir.is_dir():
        for sub in sorted(out_dir.iterdir(), key=lambda p: p.name):
            if sub.is_dir() and sub.name.isdigit():
                models[int(sub.name)] = pycolmap.Reconstruction(str(sub))
    return models


def best_model(models: dict[int, pycolmap.Reconstruction]) -> int | None:
    """Index of the model with the most registered images (lowest index on ties), or None."""
    if not models:
        return None
    return max(sorted(models), key=lambda k: models[k].num_reg_images())


def poses_by_name(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R, t) of every registered image of a model, by image name."""
    out = {}
    for _, im in rec.images.items():
        if im.has_pose:
            T = im.cam_from_world()
            out[im.name] = (np.asarray(T.rotation.matrix(), dtype=np.float64), np.asarray(T.translation, dtype=np.float64))
    return out
