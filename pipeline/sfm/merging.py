"""Merging partial models of one scene: align one model to another, then re-triangulate and adjust.

COLMAP's mapper starts a new model when it cannot register an image into the current one, so a
scene joined by a weak link (a few pairs with too few inliers for the registration thresholds)
comes out as several models. Two models can be put in one frame when they see the same 3D points:

* through a shared image: a keypoint of an image registered in both models that has a 3D point
  in each;
* through a verified match between an image of one model and an image of the other, when both
  keypoints have a 3D point in their own model.

Each such pair gives a 3D-3D correspondence; a similarity (scale, rotation, translation) is fitted
to them robustly (:func:`pipeline.sfm.geometry.ransac_sim3`, the error taken relative to the point's
depth in each model, so it does not depend on the models' arbitrary scales). The other
model's images are added to the target with transformed poses, every point is triangulated again
from the database with the poses fixed, and one global bundle adjustment refines the result. The
merge is kept only when the re-triangulated model has enough tracks that span both parts (a wrong
alignment leaves the weak-link matches without a consistent point) and its mean reprojection error
after the adjustment is at most MAX_ERROR_GROWTH times the worse of the two models'; a COLMAP
error during the merge leaves the models as they were. A camera shared by the two parts starts
from the best model's estimate (logged when the focal lengths differ by more than 2%).
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.io.models import Models
from pipeline.sfm.geometry import ransac_sim3

logger = logging.getLogger(__name__)

MIN_INLIER_RATIO = 0.3  # of the correspondences, for an alignment to count
MAX_ERROR_GROWTH = 1.5  # merged mean reprojection error allowed, relative to the worse of the two models


def _observations(rec: pycolmap.Reconstruction) -> dict[tuple[int, int], int]:
    """(image_id, point2D_idx) -> point3D_id for every observation of a model."""
    out = {}
    for pid, point in rec.points3D.items():
        for el in point.track.elements:
            out[(el.image_id, el.point2D_idx)] = pid
    return out


def _registered(rec: pycolmap.Reconstruction) -> set[int]:
    return {iid for iid, im in rec.images.items() if im.has_pose}


def registered_names(rec: pycolmap.Reconstruction) -> set[str]:
    """Names of a model's registered images."""
    return {im.name for im in rec.images.values() if im.has_pose}


def with_best(best: pycolmap.Reconstruction, others: list[pycolmap.Reconstruction]) -> Models:
    """Models numbered with ``best`` at 0, then ``others`` in order, less those with no image outside ``best``."""
    names = registered_names(best)
    return {0: best, **{i + 1: m for i, m in enumerate(m for m in others if not registered_names(m) <= names)}}


def read_inlier_pairs(database: Path) -> list[tuple[int, int, np.ndarray]]:
    """(image_id1, image_id2, inlier matches (K, 2)) of every verified pair in a COLMAP database."""
    with pycolmap.Database.open(str(database)) as db:
        pair_ids, tvgs = db.read_two_view_geometries()
    out = []
    for pid, tvg in zip(pair_ids, tvgs):
        matches = np.asarray(tvg.inlier_matches)
        if len(matches):
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            out.append((int(i1), int(i2), matches))
    return out


def correspondences(
    target: pycolmap.Reconstruction, other: pycolmap.Reconstruction, pairs: list[tuple[int, int, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3D-3D correspondences between two models: points of ``other`` (N, 3), points of ``target`` (N, 3),
    and each point's depth from the camera observing it in ``other`` and in ``target`` (N,) each; see
    the module docstring."""
    obs_t, obs_o = _observations(target), _observations(other)
    reg_t, reg_o = _registered(target), _registered(other)
    found: dict[tuple[int, int], tuple[int, int]] = {}  # (target point, other point) -> observing images
    for (iid, idx), pt in obs_t.items():
        po = obs_o.get((iid, idx))
        if po is not None:
            found.setdefault((pt, po), (iid, iid))
    for i1, i2, matches in pairs:
        for a, b, cols in ((i1, i2, (0, 1)), (i2, i1, (1, 0))):
            if a not in reg_t or b not in reg_o:
                continue
            for ka, kb in matches[:, cols].tolist():
                pt, po = obs_t.get((a, ka)), obs_o.get((b, kb))
                if pt is not None and po is not None:
                    found.setdefault((pt, po), (a, b))
    if not found:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    keys = sorted(found)
    src = np.array([other.points3D[po].xyz for _, po in keys])
    dst = np.array([target.points3D[pt].xyz for pt, _ in keys])
    depth_src = np.array([np.linalg.norm(src[n] - other.images[found[k][1]].projection_center()) for n, k in enumerate(keys)])
    depth_dst = np.array([np.linalg.norm(dst[n] - target.images[found[k][0]].projection_center()) for n, k in enumerate(keys)])
    return src, dst, depth_src, depth_dst


def _combined(target: pycolmap.Reconstruction, other: pycolmap.Reconstruction,
              sim: tuple[float, np.ndarray, np.ndarray]) -> pycolmap.Reconstruction:
    """A model with the target's posed images and the other's remaining ones, moved into the target frame
    (x_target = s R x_other + t); no 3D points."""
    s, R, t = sim
    rec = pycolmap.Reconstruction()
    for source in (target, other):
        for cid, cam in source.cameras.items():
            if not rec.exists_camera(cid):
                rec.add_camera_with_trivial_rig(cam)
    reg_t = _registered(target)
    for iid in sorted(reg_t):
        im = target.images[iid]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid),
                                         im.cam_from_world())
    for iid in sorted(_registered(other) - reg_t):
        im = other.images[iid]
        T = im.cam_from_world()
        Rb, tb = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
        # x_cam = Rb x_other + tb = Rb R^T (x_target - t) / s + tb; camera coordinates scaled by s.
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rb @ R.T), s * tb - Rb @ R.T @ t)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=iid), pose)
    return rec


def _spanning_tracks(rec: pycolmap.Reconstruction, part: set[int]) -> int:
    """Number of 3D points observed both by images in ``part`` and by images outside it."""
    n = 0
    for _, point in rec.points3D.items():
        ids = {el.image_id for el in point.track.elements}
        n += bool(ids & part) and bool(ids - part)
    return n


def _merge_one(
    target: pycolmap.Reconstruction,
    other: pycolmap.Reconstruction,
    pairs: list[tuple[int, int, np.ndarray]],
    database: Path,
    image_dir: Path,
    out: Path,
    options: pycolmap.IncrementalPipelineOptions,
    ba_options: pycolmap.BundleAdjustmentOptions,
    min_inliers: int,
    max_relative_error: float,
    seed: int,
) -> pycolmap.Reconstruction | None:
    """``other`` merged into ``target`` (a new model), or None when the merge is not supported (logged)."""
    size = other.num_reg_images()
    src, dst, depth_src, depth_dst = correspondences(target, other, pairs)
    sim, inliers = ransac_sim3(src, dst, depth_src, depth_dst, max_relative_error, seed=seed)
    n_in = int(inliers.sum())
    if sim is None or n_in < min_inliers or n_in < MIN_INLIER_RATIO * len(src):
        logger.info("merge: model of %d images not aligned (%d of %d correspondences agree)", size, n_in, len(src))
        return None
    for cid, cam in other.cameras.items():  # a camera shared by both parts keeps the target's estimate
        if cid in target.cameras and abs(cam.mean_focal_length() / target.cameras[cid].mean_focal_length() - 1) > 0.02:
            logger.info("merge: camera %d has focal %.1f in the best model and %.1f in the other; "
                        "the adjustment starts from the best model's", cid, target.cameras[cid].mean_focal_length(),
                        cam.mean_focal_length())
    out.mkdir(parents=True)
    before = max(target.compute_mean_reprojection_error(), other.compute_mean_reprojection_error())
    try:
        merged = pycolmap.triangulate_points(_combined(target, other, sim), str(database), str(image_dir), str(out),
                                             clear_points=True, options=options)
        spanning = _spanning_tracks(merged, _registered(target))
        if spanning < min_inliers:
            logger.info("merge: model of %d images aligned (%d inliers) but only %d tracks span both; not merged",
                        size, n_in, spanning)
            return None
        pycolmap.bundle_adjustment(merged, ba_options)
    except (RuntimeError, ValueError) as exc:  # a failed COLMAP check: keep the models as they were
        logger.warning("merge: model of %d images not merged: %s", size, exc)
        return None
    error = merged.compute_mean_reprojection_error()
    if not error <= MAX_ERROR_GROWTH * before:
        logger.info("merge: model of %d images not merged: mean reprojection error %.2f px after the merge, "
                    "%.2f px before", size, error, before)
        return None
    logger.info("merge: model of %d images merged into one of %d (%d inliers of %d, %d spanning tracks, "
                "%.2f px): %d images", size, target.num_reg_images(), n_in, len(src), spanning, error,
                merged.num_reg_images())
    return merged


def _merge_next(pool: list, versions: list[int], failed: set[tuple[int, int]], fresh: Iterator[int],
                attempt: Callable) -> bool:
    """Make the first merge left in ``pool`` (largest first) in place: a model with nothing of its own is
    dropped, a pair not yet failed at these versions is tried with ``attempt``; False when none is left."""
    for i in range(len(pool)):
        for j in range(i + 1, len(pool)):
            if (versions[i], versions[j]) in failed:
                continue
            if _registered(pool[j]) <= _registered(pool[i]):  # nothing of its own: dropped, the target unchanged
                del pool[j], versions[j]
                return True
            merged = attempt(pool[i], pool[j])
            if merged is None:
                failed.add((versions[i], versions[j]))
                continue
            pool[i], versions[i] = merged, next(fresh)
            del pool[j], versions[j]
            return True
    return False


def merge_models(
    models: Models,
    database: Path,
    image_dir: Path,
    work: Path,
    options: pycolmap.IncrementalPipelineOptions,
    ba_options: pycolmap.BundleAdjustmentOptions,
    min_inliers: int,
    max_relative_error: float,
    seed: int = 0,
) -> Models:
    """Merge every pair of models that aligns, largest first, until no merge is left; returns the new models.

    Each model is tried as the target of every smaller one, in order of size; a merge replaces the
    target and drops the merged model, and a pair that failed is tried again only once one of the
    two has changed (grown by another merge). So models that align only with each other (not with
    the largest) are merged too, and a model that aligns only with the grown best one still joins.

    ``options``: the triangulation options (their ``min_num_matches`` decides which verified pairs
    make tracks); ``ba_options``: the final bundle adjustment's; ``min_inliers``: the least
    correspondences that agree with the similarity, and the least tracks spanning the two parts,
    for a merge to be kept; ``max_relative_error``: the alignment error allowed, as a share of
    the point's depth.
    """
    if len(models) < 2:
        return models
    pool = [models[k] for k in sorted(models, key=lambda k: (-models[k].num_reg_images(), k))]
    versions = list(range(len(pool)))  # a new number whenever a model changes
    fresh = itertools.count(len(pool))
    failed: set[tuple[int, int]] = set()
    pairs = read_inlier_pairs(database)
    attempts = itertools.count(1)

    def attempt(target: pycolmap.Reconstruction, other: pycolmap.Reconstruction) -> pycolmap.Reconstruction | None:
        return _merge_one(target, other, pairs, database, image_dir, work / f"merge-{next(attempts)}",
                          options, ba_options, min_inliers, max_relative_error, seed)

    while len(pool) > 1 and _merge_next(pool, versions, failed, fresh, attempt):
        order = sorted(range(len(pool)), key=lambda k: -pool[k].num_reg_images())  # keep largest first
        pool[:], versions[:] = [pool[k] for k in order], [versions[k] for k in order]
    if len(pool) < len(models):
        logger.info("merge: %d model(s) -> %d (%s images)", len(models), len(pool),
                    ", ".join(str(m.num_reg_images()) for m in pool))
    return with_best(pool[0], pool[1:])
