"""Localizing a new image against a fixed model (hloc's ``localize_sfm``): its matches with model images give
2D-3D correspondences through the model's observations, and COLMAP's absolute pose (LO-RANSAC, then a
refinement) gives its pose. The model is only read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

SNAP_PX = 1.5  # a match's end in a model image takes the 3D point of the model keypoint this close (pixels)


@dataclass
class Localized:
    """One query's result: its world-to-camera pose (None when it could not be localized) and inliers."""

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: int
    correspondences: int


def observed_points(rec: pycolmap.Reconstruction, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints of model image ``name`` that observe a 3D point (pixel centres at integers) and those points' ids."""
    image = rec.find_image_with_name(name)
    xy, ids = [], []
    for p in image.points2D:
        if p.has_point3D():
            xy.append(np.asarray(p.xy, np.float64) - 0.5)  # COLMAP's origin is the image corner
            ids.append(p.point3D_id)
    return np.asarray(xy, np.float64).reshape(-1, 2), np.asarray(ids, np.int64)


def correspondences(query_xy: np.ndarray, model_xy: np.ndarray, observed_xy: np.ndarray, observed_ids: np.ndarray,
                    snap_px: float = SNAP_PX) -> tuple[np.ndarray, np.ndarray]:
    """Matches (query keypoint, model image keypoint) turned into (query keypoint, 3D point id) where the model
    image's end lies within ``snap_px`` of one of its observations (the nearest)."""
    if len(model_xy) == 0 or len(observed_xy) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    keep_q, keep_id = [], []
    for start in range(0, len(model_xy), 1024):
        block = model_xy[start:start + 1024]
        d2 = ((block[:, None, :] - observed_xy[None, :, :]) ** 2).sum(axis=2)
        nearest = d2.argmin(axis=1)
        close = d2[np.arange(len(block)), nearest] <= snap_px ** 2
        keep_q.append(query_xy[start:start + 1024][close])
        keep_id.append(observed_ids[nearest[close]])
    return np.concatenate(keep_q), np.concatenate(keep_id)


def absolute_pose(points2d: np.ndarray, points3d: np.ndarray, camera: pycolmap.Camera, refine_focal: bool,
                  max_error_px: float, min_inliers: int, seed: int = 0) -> Localized:
    """COLMAP's absolute pose of 2D points (pixel centres at integers) seeing ``points3d``; a pose only with at
    least ``min_inliers`` inliers."""
    n = len(points2d)
    if n < max(4, min_inliers):
        return Localized(None, None, 0, n)
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = refine_focal
    estimation.ransac.max_error = float(max_error_px)
    estimation.ransac.random_seed = int(seed)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = refine_focal
    answer = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2d, np.float64) + 0.5,
                                                        np.asarray(points3d, np.float64), camera, estimation, refinement)
    if answer is None or int(answer["num_inliers"]) < min_inliers:
        return Localized(None, None, 0 if answer is None else int(answer["num_inliers"]), n)
    pose = answer["cam_from_world"]
    return Localized(np.asarray(pose.rotation.matrix()), np.asarray(pose.translation), int(answer["num_inliers"]), n)
