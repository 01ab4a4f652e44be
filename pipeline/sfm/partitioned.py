"""Mapping a large scene in parts: the parts of its database, and the models of the parts joined into one.

Incremental mapping slows down faster than the scene grows (every registration searches the whole model, the
global bundle adjustments grow with it), so above ``mapping.partition.above`` images the scene is cut into
overlapping parts of about ``mapping.partition.max_images`` images (:mod:`pipeline.sfm.partition`), each part is
mapped alone from a database of its own images (:func:`pipeline.sfm.colmap_db.write_part_database`: a part can be
mapped anywhere, e.g. as a Ray task on another node), and the parts' models are joined here:

* the largest model is the frame; then, repeatedly, the model sharing the most registered images with a model
  already placed is moved into the frame by the similarity that its shared images' 3D points give
  (:func:`pipeline.sfm.merging.correspondences`, :func:`pipeline.sfm.geometry.ransac_sim3`, relative errors);
* an image registered in several parts keeps the pose of the first part placed;
* every point is then triangulated again from the whole database with the poses fixed, and one global bundle
  adjustment refines the joined model (the mapper's ``final_ba``, not repeated after it). Models no part could
  be aligned with stay separate models.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pycolmap

from pipeline.infra.memory import release_freed_memory
from pipeline.io.models import Models
from pipeline.sfm.geometry import ransac_sim3
from pipeline.sfm.merging import MIN_INLIER_RATIO, correspondences, registered_names
from pipeline.sfm.partition import partition

logger = logging.getLogger(__name__)

MIN_SHARED = 3  # registered images two models must share to be aligned


def plan_parts(database: Path, max_images: int, overlap: int) -> list[list[str]]:
    """The overlapping parts (image names, sorted) of a database's verified pair graph, inlier counts as weights."""
    with pycolmap.Database.open(str(database)) as db:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    index = {im.image_id: k for k, im in enumerate(images)}
    edges = []
    for pair_id, count in zip(pair_ids, inliers):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if a in index and b in index and count > 0:
            edges.append((index[a], index[b], float(count)))
    return [sorted(images[i].name for i in part) for part in partition(len(images), edges, max_images, overlap)]


def _place(placed: list[pycolmap.Reconstruction], piece: pycolmap.Reconstruction, min_inliers: int,
           max_relative_error: float, seed: int) -> bool:
    """Move ``piece`` into the frame of the placed models through the one it shares the most images with; False
    when no similarity is supported."""
    names = registered_names(piece)
    anchor = max(placed, key=lambda m: len(registered_names(m) & names))
    src, dst, depth_src, depth_dst = correspondences(anchor, piece, [])
    sim, inliers = ransac_sim3(src, dst, depth_src, depth_dst, max_relative_error, seed=seed)
    n_in = int(inliers.sum())
    if sim is None or n_in < min_inliers or n_in < MIN_INLIER_RATIO * len(src):
        logger.info("parts: a model of %d images not aligned (%d of %d correspondences agree)", piece.num_reg_images(),
                    n_in, len(src))
        return False
    scale, R, t = sim
    piece.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    return True


def _union(placed: list[pycolmap.Reconstruction]) -> pycolmap.Reconstruction:
    """One model (no points) with every registered image of the placed models, the first placed pose of each."""
    rec = pycolmap.Reconstruction()
    for model in placed:
        for camera_id, camera in model.cameras.items():
            if not rec.exists_camera(camera_id):
                rec.add_camera_with_trivial_rig(camera)
        for image_id, image in sorted(model.images.items()):
            if image.has_pose and not rec.exists_image(image_id):
                rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=image.camera_id,
                                                                image_id=image_id), image.cam_from_world())
    return rec


def join_parts(pieces: list[pycolmap.Reconstruction], database: Path, image_dir: Path, work: Path,
               triangulation: pycolmap.IncrementalPipelineOptions, ba_options: pycolmap.BundleAdjustmentOptions,
               min_inliers: int, max_relative_error: float, seed: int = 0) -> Models:
    """The parts' models joined (see the module docstring): the joined model first, then those left apart. The list
    ``pieces`` is emptied (the joined model is triangulated without them: only one copy of the points is held)."""
    pool = sorted(pieces, key=lambda m: -m.num_reg_images())
    pieces.clear()
    if not pool:
        return {}
    placed, left = [pool[0]], pool[1:]
    while left:
        shared = [max(len(registered_names(p) & registered_names(m)) for p in placed) for m in left]
        order = sorted(range(len(left)), key=lambda k: -shared[k])
        chosen = next((k for k in order if shared[k] >= MIN_SHARED
                       and _place(placed, left[k], min_inliers, max_relative_error, seed)), None)
        if chosen is None:
            break
        placed.append(left.pop(chosen))
    joined, count = placed[0], len(placed)
    if count > 1:
        union = _union(placed)
        pool.clear()
        placed.clear()  # their points are not needed any more
        work.mkdir(parents=True, exist_ok=True)
        joined = pycolmap.triangulate_points(union, str(database), str(image_dir), str(work), clear_points=True,
                                             options=triangulation)
        del union
    release_freed_memory()  # the parts' models and the triangulator's copy of the database are gone
    pycolmap.bundle_adjustment(joined, ba_options)
    logger.info("parts: %d model(s) of %d part(s) joined into one of %d images (%.2f px); %d left apart",
                count, count + len(left), joined.num_reg_images(), joined.compute_mean_reprojection_error(), len(left))
    names = registered_names(joined)
    return {0: joined, **{i + 1: m for i, m in enumerate(m for m in left if not registered_names(m) <= names)}}
