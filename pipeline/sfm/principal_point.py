"""Principal-point refinement after mapping, for shared cameras whose model determines it.

COLMAP keeps every principal point at the image centre (refining it is ill-posed in general: a shift
of the principal point and a small rotation of every camera explain nearly the same image motion). Real
lenses sit off centre by up to a few percent of the image, and that offset turns into a common rotation
error of the camera frames: every relative translation direction is off by about offset / focal. With
wide-angle images shared by many registered views and thousands of tracks, the bundle adjustment does
tell the two apart. So this step refines the principal point of each camera shared by at least
``min_images`` registered images, asks the bundle adjustment's covariance how well it is determined
(1-sigma under 1 px keypoint noise, worst direction), and keeps the refinement only where that is at
most ``max_sigma`` of the camera's longest side and the shift stays inside ``MAX_SHIFT`` of it; other
cameras keep the centre.

Above ``TRIAL_IMAGES`` registered images the question is asked of a sub-model instead of a copy of the whole one
(a copy, its bundle adjustment and the covariance of every pose held the memory of a large scene several times
over): for each candidate camera, its ``TRIAL_IMAGES`` images nearest to its best-observed one, with the points
they share. A sub-model determines a principal point less well than the whole model does, so the check only gets
stricter. Where it accepts, the whole model is adjusted once, in place, with those principal points free.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pycolmap

from pipeline.infra.memory import release_freed_memory

logger = logging.getLogger(__name__)

MAX_SHIFT = 0.1  # a principal point more than 10% of the longest side from the centre is not believed
COVARIANCE_DAMPING = 1e-6  # Hessian damping of the covariance solve (tolerates poorly conditioned points)
TRIAL_IMAGES = 200  # above this many registered images, the decision is taken on a sub-model of this many per camera


@dataclass(frozen=True)
class Decision:
    """What the check said about one camera: its sigma and shift as shares of the longest side."""

    camera_id: int
    images: int
    sigma: float  # nan when the covariance could not be computed
    shift: float
    refined: bool


def _adjust(rec: pycolmap.Reconstruction, refine: set[int], options: pycolmap.BundleAdjustmentOptions
            ) -> pycolmap.CeresBundleAdjuster | None:
    """Global BA of ``rec`` in place, principal points free for the cameras in ``refine`` (the intrinsics
    of the other cameras held constant); the adjuster, or None when COLMAP fails or the solution is not
    usable (the caller then keeps the centre, never fails the run)."""
    opts = options.__copy__()
    opts.refine_principal_point = True
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    for camera_id in rec.cameras:
        if camera_id not in refine:
            config.set_constant_cam_intrinsics(camera_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    try:
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
        usable = adjuster.solve().is_solution_usable()
    except (RuntimeError, ValueError) as exc:
        logger.warning("principal-point refinement failed (%s): principal points kept at the centre", exc)
        return None
    return adjuster if usable else None


def _sigma(covariance: pycolmap.BACovariance | None, camera: pycolmap.Camera) -> float:
    """Worst-direction 1-sigma of the principal point in pixels (nan when not available)."""
    if covariance is None:
        return float("nan")
    params = camera.params
    cov = covariance.get_other_params_cov(params)
    if cov is None or cov.shape != (len(params), len(params)):
        return float("nan")
    idx = list(camera.principal_point_idxs())
    block = cov[np.ix_(idx, idx)]
    return float(np.sqrt(max(np.linalg.eigvalsh(block).max(), 0.0)))


def _nearest(rec: pycolmap.Reconstruction, camera_id: int, limit: int) -> list[int]:
    """The ``limit`` registered images of ``camera_id`` whose centres are nearest to that of its image observing the
    most 3D points (ties by image id): a compact, well-connected piece of the model."""
    ids = sorted(i for i in rec.reg_image_ids() if rec.images[i].camera_id == camera_id)
    seed = max(ids, key=lambda i: (rec.images[i].num_points3D, -i))
    centres = np.array([rec.images[i].projection_center() for i in ids])
    order = np.argsort(np.linalg.norm(centres - rec.images[seed].projection_center(), axis=1), kind="stable")
    return [ids[k] for k in order[:limit]]


def sub_model(rec: pycolmap.Reconstruction, image_ids: set[int]) -> pycolmap.Reconstruction:
    """A new model of ``image_ids`` (poses, cameras and keypoints of ``rec``) and the points at least two of them
    observe, their tracks cut to those images."""
    sub = pycolmap.Reconstruction()
    for camera_id in sorted({rec.images[i].camera_id for i in image_ids}):
        sub.add_camera_with_trivial_rig(rec.cameras[camera_id])
    point_ids: set[int] = set()
    for image_id in sorted(image_ids):
        image = rec.images[image_id]
        keypoints = np.array([p.xy for p in image.points2D], dtype=np.float64).reshape(-1, 2)
        sub.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id,
                                                        keypoints=keypoints), image.cam_from_world())
        point_ids.update(p.point3D_id for p in image.points2D if p.has_point3D())
    for point_id in sorted(point_ids):
        point = rec.points3D[point_id]
        elements = [e for e in point.track.elements if e.image_id in image_ids]
        if len({e.image_id for e in elements}) >= 2:
            sub.add_point3D(point.xyz, pycolmap.Track(elements), point.color)
    return sub


def refine(rec: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions, max_sigma: float,
           min_images: int, trial_images: int = TRIAL_IMAGES) -> tuple[pycolmap.Reconstruction, list[Decision]]:
    """The model with the principal points refined where determined (``rec`` itself when none is; above
    ``trial_images`` registered images, ``rec`` adjusted in place), and the decision for each camera shared by at
    least ``min_images`` registered images."""
    counts = Counter(rec.images[i].camera_id for i in rec.reg_image_ids())
    candidates = sorted(c for c, n in counts.items() if n >= min_images)
    if not candidates:
        return rec, []
    large = rec.num_reg_images() > trial_images
    if large:
        chosen = {i for c in candidates for i in _nearest(rec, c, trial_images)}
        trial = sub_model(rec, chosen)
        logger.info("principal points: decided on a sub-model of %d of the %d registered images (%d points)",
                    trial.num_reg_images(), rec.num_reg_images(), trial.num_points3D())
    else:
        trial = pycolmap.Reconstruction(rec)
    adjuster = _adjust(trial, set(candidates), options)
    covariance = None
    if adjuster is not None:
        cov_options = pycolmap.BACovarianceOptions()
        cov_options.damping = COVARIANCE_DAMPING
        covariance = pycolmap.estimate_ba_covariance(cov_options, trial, adjuster)  # None when it fails
    decisions = []
    for camera_id in candidates:
        before, after = rec.cameras[camera_id], trial.cameras[camera_id]
        size = float(max(before.width, before.height))
        sigma = _sigma(covariance, after) / size
        shift = float(np.hypot(after.principal_point_x - before.principal_point_x,
                               after.principal_point_y - before.principal_point_y)) / size
        ok = bool(np.isfinite(sigma) and sigma <= max_sigma and shift <= MAX_SHIFT)
        decisions.append(Decision(camera_id, counts[camera_id], sigma, shift, ok))
        logger.info("camera %d (%d images, %dx%d): principal point %s (%.1f, %.1f), estimate (%.1f, %.1f) "
                    "with 1-sigma %.2f%% of %d px (allowed %.2f%%), shift %.2f%%", camera_id, counts[camera_id],
                    before.width, before.height, "refined from" if ok else "kept at",
                    before.principal_point_x, before.principal_point_y, after.principal_point_x,
                    after.principal_point_y, 100 * sigma, size, 100 * max_sigma, 100 * shift)
    del adjuster, covariance
    accepted = {d.camera_id for d in decisions if d.refined}
    if not accepted:
        return rec, decisions
    if large:  # no copy: the whole model adjusted once, its accepted principal points free
        del trial
        release_freed_memory()
        if _adjust(rec, accepted, options) is None:
            logger.warning("principal points: the whole model's adjustment was not usable (kept as it ended)")
        return rec, decisions
    if accepted != set(candidates):
        trial = pycolmap.Reconstruction(rec)
        if _adjust(trial, accepted, options) is None:
            return rec, [Decision(d.camera_id, d.images, d.sigma, d.shift, False) for d in decisions]
    return trial, decisions
