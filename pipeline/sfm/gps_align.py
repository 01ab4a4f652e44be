"""A model put in metres, in a local east-north-up frame, by its images' GPS: a similarity from the camera
centres to the GPS positions, robust to wrong fixes (RANSAC over triples of images, then least squares on the
inliers). Where too few images have GPS, or the positions do not agree with the model, it stays as it was."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from pipeline.io.gps import to_enu
from pipeline.io.models import poses_by_name
from pipeline.sfm.geometry import similarity

logger = logging.getLogger(__name__)

RANSAC_TRIALS = 500


@dataclass
class GpsAlignment:
    """What the alignment found: whether the model was moved, why not, the origin of the frame, per-image residuals."""

    aligned: bool
    reason: str
    origin: tuple[float, float, float] | None = None
    residuals_m: dict[str, float] = field(default_factory=dict)


def align_to_gps(rec: pycolmap.Reconstruction, gps: dict[str, tuple[float, float, float]], max_error_m: float,
                 min_share: float, seed: int = 0) -> GpsAlignment:
    """Move ``rec`` (in place) into metres east-north-up of its images' ``gps`` (see the module docstring)."""
    poses = poses_by_name(rec)
    names = sorted(n for n in poses if n in gps)
    if len(names) < 3 or len(names) < min_share * len(poses):
        return GpsAlignment(False, f"{len(names)} of {len(poses)} registered images have GPS")
    origin = gps[names[0]]
    dst = to_enu(np.array([gps[n] for n in names]), origin)
    src = np.array([-poses[n][0].T @ poses[n][1] for n in names])
    if np.ptp(dst, axis=0).max() < 3 * max_error_m:
        return GpsAlignment(False, f"the GPS positions span {np.ptp(dst, axis=0).max():.1f} m, within the GPS error")
    rng = np.random.default_rng(seed)
    best = np.zeros(len(names), bool)
    for _ in range(RANSAC_TRIALS):
        pick = rng.choice(len(names), 3, replace=False)
        scale, R, t = similarity(src[pick], dst[pick])
        inliers = np.linalg.norm(scale * src @ R.T + t - dst, axis=1) < max_error_m
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < max(3, 0.5 * len(names)):
        return GpsAlignment(False, f"the GPS of only {int(best.sum())} of {len(names)} images agrees with the model "
                                   f"within {max_error_m:g} m: inconsistent, the model is kept as it was")
    scale, R, t = similarity(src[best], dst[best])
    residual = np.linalg.norm(scale * src @ R.T + t - dst, axis=1)
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    return GpsAlignment(True, f"{int(best.sum())} of {len(names)} images within {max_error_m:g} m", origin,
                        {n: round(float(r), 3) for n, r in zip(names, residual)})
