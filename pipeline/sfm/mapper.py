"""Sparse reconstruction of a COLMAP database with pycolmap (incremental by default, global as an option),
as the mapping stage and the camera check use it.

A database of more than ``partition.above`` images is mapped in parts (:mod:`pipeline.sfm.partitioned`): each
part's own database is mapped by :func:`map_part` (one after the other here, or by any executor given, e.g. Ray
tasks), then the parts' models are joined and go on as one incremental mapping's models would.

Models are written to ``<out>/<k>/``, largest first; the one with the most registered images is the result.
All of COLMAP's work runs in a child process (:func:`pipeline.infra.isolation.run_isolated`), stopped past
the time limit ``run.colmap_timeout_s``; incremental mapping is asked to finish by a soft limit (half of it,
or what the time budget leaves), keeping the models it has.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.infra.isolation import report_progress, run_isolated
from pipeline.infra.memory import release_freed_memory
from pipeline.infra.paths import remove_tree
from pipeline.infra.progress import progress
from pipeline.io.models import Models, best_model, largest_first, load_models, poses_by_name
from pipeline.sfm import principal_point
from pipeline.sfm.colmap_db import write_part_database
from pipeline.sfm.geometry import similarity
from pipeline.sfm.known_poses import posed_reconstruction
from pipeline.sfm.merging import merge_models, with_best
from pipeline.sfm.partitioned import join_parts, plan_parts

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


def _fixed_intrinsics(conf: dict) -> bool:
    """Whether no adjustment may change a camera's intrinsics (:func:`run_with_info` adds ``fixed_intrinsics`` to the
    section it maps with)."""
    return bool(conf.get("fixed_intrinsics", False))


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
    if _fixed_intrinsics(conf):  # known cameras held fixed (cameras.known: fixed)
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    if clock is not None:
        opts.max_runtime_seconds = clock.left()
    opts.mapper.init_min_num_inliers = int(conf["init_min_num_inliers"])
    opts.mapper.abs_pose_min_num_inliers = int(conf["abs_pose_min_num_inliers"])
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = int(conf["num_threads"])
    if relaxed:
        r = conf["relaxed"]
        opts.min_num_matches = int(r["min_num_matches"])  # 1: every verified pair (verification.min_inliers decided which)
        opts.mapper.abs_pose_min_num_inliers = int(r["abs_pose_min_num_inliers"])
        opts.mapper.abs_pose_min_inlier_ratio = float(r["abs_pose_min_inlier_ratio"])
        opts.mapper.abs_pose_max_error = float(r["abs_pose_max_error"])
        opts.mapper.max_reg_trials = int(r["max_reg_trials"])
    return opts


def _ba_options(conf: dict) -> pycolmap.BundleAdjustmentOptions:
    """Options of the extra global bundle adjustments (merge, ``final_ba``): the mapper's threads and
    principal-point setting (one thread keeps reruns byte-identical)."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_principal_point = conf["principal_point"]["mode"] == "always" and not _fixed_intrinsics(conf)
    if _fixed_intrinsics(conf):
        opts.refine_focal_length = False
        opts.refine_extra_params = False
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
    with pycolmap.Database.open(str(database)) as db:
        total = db.num_images()
    for k in range(int(conf["attempts"])):
        if k and clock.limited:
            break
        out = work / f"attempt-{k}"
        out.mkdir()
        registered = [0]

        def step(count: list[int] = registered) -> None:  # one more image registered (pycolmap's callback)
            count[0] += 1
            report_progress("mapping", count[0], total)

        models = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(out),
                                                   _incremental_options(conf, seed + k, clock=clock),
                                                   next_image_callback=step))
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


def _grow(conf: dict, seed: int, database: Path, image_dir: Path, work: Path, clock: _Clock
          ) -> tuple[pycolmap.Reconstruction, pycolmap.Reconstruction, dict] | None:
    """The database's images registered into the model ``mapping.grow_from`` made before from some of them: its
    images keep their poses and intrinsics as the start (their points triangulated again from this database),
    the new ones are registered by the incremental mapper continuing from it, and a bundle adjustment follows
    (``final_ba``). Returns the grown model, the old one (whose frame it goes back to) and the counts (the old
    model's images, those registered now, the database's); None, with a warning, when fewer than 2 of its images
    are in the database."""
    old = pycolmap.Reconstruction(str(conf["grow_from"]))
    with pycolmap.Database.open(str(database)) as db:
        names = {im.name for im in db.read_all_images()}
    poses = {n: p for n, p in poses_by_name(old).items() if n in names}
    if len(poses) < 2:
        logger.warning("mapping: %s holds %d of this scene's images; mapping from scratch", conf["grow_from"], len(poses))
        return None
    cameras = {n: old.cameras[old.find_image_with_name(n).camera_id] for n in poses}
    start, _ = posed_reconstruction(database, poses, cameras)
    base, out = work / "grow-base", work / "grow"
    base.mkdir()
    out.mkdir()
    triangulation = _incremental_options(conf, seed)
    start = pycolmap.triangulate_points(start, str(database), str(image_dir), str(base), clear_points=True,
                                        options=triangulation)
    start.write(str(base))
    if len(poses) == len(names):
        logger.info("mapping: every image is in %s already: kept at its poses", conf["grow_from"])
        return start, old, {"model": len(poses), "registered": start.num_reg_images(), "images": len(names)}
    grown = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(out),
                                              _incremental_options(conf, seed, clock=clock), input_path=str(base)))
    clock.check()
    g = best_model(grown)
    best = grown[g] if g is not None and grown[g].num_reg_images() >= start.num_reg_images() else start
    logger.info("mapping: grew the model of %d images (%s) by %d new image(s) of %d: %d registered", len(poses),
                conf["grow_from"], best.num_reg_images() - len(poses), len(names) - len(poses), best.num_reg_images())
    return best, old, {"model": len(poses), "registered": best.num_reg_images(), "images": len(names)}


def _in_frame_of(rec: pycolmap.Reconstruction, old: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """``rec`` moved by the similarity (least squares over the camera centres of the images both hold, by name)
    that takes it into ``old``'s frame."""
    mine, theirs = poses_by_name(rec), poses_by_name(old)
    names = sorted(set(mine) & set(theirs))
    if len(names) < 3:
        return rec
    src = np.array([-mine[n][0].T @ mine[n][1] for n in names])
    dst = np.array([-theirs[n][0].T @ theirs[n][1] for n in names])
    scale, R, t = similarity(src, dst)
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    return rec


def run(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, timeout: float | None = None,
        isolated: bool = True, soft: float | None = None) -> Models:
    """Map ``database`` into ``out_dir/<k>/`` (``conf``: the ``mapping`` section, ``seed``: ``run.seed``),
    replacing it atomically; return the models by index (0 = the most registered images). See
    :func:`run_with_info`."""
    return run_with_info(conf, seed, database, image_dir, out_dir, timeout, isolated, soft)[0]


PartJob = tuple[dict, int, Path, Path, Path, "float | None"]  # the arguments of map_part
PartsExecutor = Callable[[list[PartJob], "float | None"], list[dict]]  # part jobs, time limit -> their infos


def map_parts_here(jobs: list[PartJob], timeout: float | None) -> list[dict]:
    """Map the parts one after the other, each in a child process (the default executor of the parts)."""
    return [run_isolated(map_part, job, f"mapping of part {k + 1}/{len(jobs)} ({job[2]})", timeout,
                         disk=Path(job[4]).parent)
            for k, job in enumerate(progress(jobs, desc="mapping parts", unit="part"))]


def _partitioned(conf: dict, database: Path) -> bool:
    """Whether ``database`` is mapped in parts: incremental mapping from scratch of more than ``partition.above``
    images (0: never)."""
    above = int(conf["partition"]["above"])
    if not above or conf["method"] != "incremental" or conf.get("grow_from"):
        return False
    # read-only SQLite: opening the database with pycolmap would write into it, and its stage would see it changed
    with contextlib.closing(sqlite3.connect(f"{Path(database).resolve().as_uri()}?mode=ro", uri=True)) as db:
        return int(db.execute("SELECT COUNT(*) FROM images").fetchone()[0]) > above


def _budgeted(soft: float | None, timeout: float | None) -> bool:
    """Whether ``soft`` is a time budget's limit for the whole mapping (shorter than the half of ``timeout`` that
    is each COLMAP call's own soft limit), to be shared by the parts and what follows them."""
    return soft is not None and (timeout is None or soft < timeout / 2 - 1)


def _map_parts(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, timeout: float | None,
               soft: float | None, executor: PartsExecutor | None) -> tuple[Path, dict]:
    """Every part of ``database`` mapped into ``<out_dir>.parts/<k>/``; that folder and what happened."""
    folder = out_dir.with_name(out_dir.name + ".parts")
    remove_tree(folder, out_dir.parent)
    folder.mkdir(parents=True)
    try:
        return folder, _map_parts_into(folder, conf, seed, database, image_dir, timeout, soft, executor)
    except BaseException:  # a part that crashed or ran out of time: no database copies left behind
        remove_tree(folder, out_dir.parent)
        raise


def _map_parts_into(folder: Path, conf: dict, seed: int, database: Path, image_dir: Path, timeout: float | None,
                    soft: float | None, executor: PartsExecutor | None) -> dict:
    """The body of :func:`_map_parts`: the parts planned, written and mapped under ``folder``; what happened."""
    part = conf["partition"]
    database = Path(shutil.copy2(database, folder / "database.db"))  # pycolmap writes into what it opens
    parts = plan_parts(database, int(part["max_images"]), int(part["overlap"]))
    sizes = [len(p) for p in parts]
    logger.info("mapping in %d parts of %s images each, the overlap included (partition.above %s)", len(parts),
                f"{min(sizes)}-{max(sizes)}" if sizes else "0", part["above"])
    # Each part is a COLMAP call of its own, with its own soft limit (half of the hard one); a time budget's shorter
    # limit is shared by the parts (three quarters of it: the join and the passes after it get the rest).
    share = 0.75 * soft / max(1, len(parts)) if _budgeted(soft, timeout) else soft
    jobs: list[PartJob] = []
    for k, names in enumerate(parts):
        (folder / str(k)).mkdir()
        db = folder / str(k) / "database.db"
        write_part_database(database, set(names), db)
        jobs.append((conf, seed, db, image_dir, folder / str(k) / "models", share))
    infos = (executor or map_parts_here)(jobs, timeout)
    for _, _, db, _, _, _ in jobs:
        db.unlink(missing_ok=True)
    return {"parts": [len(p) for p in parts], "time_limited": any(i.get("time_limited") for i in infos),
            "nodes": sorted({i["node"] for i in infos if i.get("node")})}


def map_part(conf: dict, seed: int, database: Path, image_dir: Path, out: Path, soft: float | None) -> dict:
    """Map one part's database into ``out/<k>/`` (the models of at least ``min_model_size`` images, largest first,
    the folder replaced at the end); returns ``{"registered": [...], "time_limited": bool}``. ``database`` is changed (COLMAP
    adds rigs and frames): give it a part database of its own."""
    clock = _Clock(soft)
    out = Path(out)
    partial = out.with_name(out.name + ".partial")
    remove_tree(partial, out.parent)
    scratch = partial / "scratch"
    scratch.mkdir(parents=True)
    models = dict(pycolmap.incremental_mapping(str(database), str(image_dir), str(scratch),
                                               _incremental_options(conf, seed, clock=clock)))
    clock.check()
    remove_tree(scratch, partial)
    kept = largest_first({k: m for k, m in models.items() if m.num_reg_images() >= int(conf["min_model_size"])})
    for k, rec in kept.items():
        (partial / str(k)).mkdir()
        rec.write(str(partial / str(k)))
    remove_tree(out, out.parent)
    partial.rename(out)
    return {"registered": [m.num_reg_images() for m in kept.values()], "time_limited": clock.limited}


def run_with_info(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, timeout: float | None = None,
                  isolated: bool = True, soft: float | None = None, fixed_intrinsics: bool = False,
                  parts_executor: PartsExecutor | None = None) -> tuple[Models, dict]:
    """:func:`run`, plus what happened: ``{"time_limited": bool}`` (the soft limit, ``soft`` seconds or half
    of ``timeout``, was reached, so the models may lack images a longer run would register).

    Incremental mapping runs ``attempts`` times (different seeds) and keeps the best; with
    ``merge_models``, other models that align with the best one are merged into it
    (:mod:`pipeline.sfm.merging`); then, with ``relaxed_pass``, leftover images are registered into the best model with relaxed thresholds
    (merging the models they belong to); ``final_ba`` adds one more global bundle adjustment. It all
    runs in a child process, stopped (IsolatedTimeout) past ``timeout`` seconds (``isolated=False``:
    in this process, without the hard limit). COLMAP writes into a database it maps (it adds rigs and
    frames), so the mapping reads a copy: ``database`` stays as its stage wrote it. ``fixed_intrinsics``: no
    adjustment changes a camera's intrinsics (known cameras, ``cameras.known: fixed``). A database of more than
    ``partition.above`` images is mapped in parts first (:func:`map_part` for each, through ``parts_executor``,
    one after the other in child processes by default), and their models joined go on as the mapper's would.
    """
    out_dir = Path(out_dir)
    if soft is None and timeout is not None:
        soft = timeout / 2
    conf = {**conf, "fixed_intrinsics": bool(fixed_intrinsics)}
    parts, parted = None, {}
    started = time.monotonic()
    if _partitioned(conf, Path(database)):
        parts, parted = _map_parts(conf, int(seed), Path(database), Path(image_dir), out_dir, timeout, soft,
                                   parts_executor)
        if _budgeted(soft, timeout):  # a time budget's limit: what is left of it
            soft = max(1.0, soft - (time.monotonic() - started))
    call = (conf, int(seed), Path(database), Path(image_dir), out_dir, soft, parts)
    try:
        if isolated:
            info = run_isolated(_map, call, f"mapping of {database}", timeout, disk=out_dir.parent)
        else:
            info = _map(*call)
    finally:
        if parts is not None:
            remove_tree(parts, out_dir.parent)
    if parted:
        info = {**info, "parts": parted["parts"], "time_limited": info["time_limited"] or parted["time_limited"],
                **({"nodes": parted["nodes"]} if parted["nodes"] else {})}
    return load_models(out_dir), info


def _map(conf: dict, seed: int, database: Path, image_dir: Path, out_dir: Path, soft_limit: float | None,
         parts: Path | None = None) -> dict:
    """The body of :func:`run_with_info`, in the child process: writes ``out_dir``, returns its info. ``parts``: the
    folder of the parts' models (:func:`_map_parts`), joined instead of mapping the database."""
    clock = _Clock(soft_limit)
    partial = out_dir.with_name(out_dir.name + ".partial")
    remove_tree(partial, out_dir.parent)
    partial.mkdir(parents=True)
    scratch = partial / "scratch"
    scratch.mkdir()
    source, database = database, Path(shutil.copy2(database, scratch / "database.db"))  # COLMAP writes into what it maps
    mapper_sizes: list[int] = []
    grown = _grow(conf, seed, database, image_dir, scratch, clock) if conf.get("grow_from") else None
    grew: dict = {}
    adjusted = None  # the joined parts' model: adjusted by the join already
    if grown is not None:
        start, old, grew = grown
        models = {0: start}
    elif conf["method"] == "incremental":
        if parts is not None:
            m = conf["merge"]
            triangulation = _incremental_options(conf, seed)
            triangulation.min_num_matches = 1  # every verified pair of the database makes tracks
            folders = sorted((p for p in parts.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
            pieces = [rec for folder in folders for rec in load_models(folder / "models").values()]
            models = join_parts(pieces, database, image_dir, scratch / "join", triangulation, _ba_options(conf),
                                int(m["min_inliers"]), float(m["max_relative_error"]), seed)
            adjusted = models.get(0)
        else:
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
    if conf["final_ba"] and models and models[best_model(models)] is not adjusted:
        pycolmap.bundle_adjustment(models[best_model(models)], _ba_options(conf))
    if grew:  # the mapper and the adjustments normalise the frame: put the model back in the one it had
        models[0] = _in_frame_of(models[0], old)
    pp = conf["principal_point"]
    release_freed_memory()  # the mapper's and the adjustments' working memory, before principal points
    if pp["mode"] == "where_determined" and not _fixed_intrinsics(conf):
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
    return {"time_limited": clock.limited, "mapper_models": mapper_sizes, **({"grew": grew} if grew else {})}
