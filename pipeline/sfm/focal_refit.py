"""Each registered image's own focal length in a model whose images share cameras: its pose and focal length
refined alone against the model's 3D points (the points and the shared camera stay as they are). Where one camera
was wrongly shared by two lenses, the refitted focal lengths of its images fall into two groups."""

from __future__ import annotations

import copy

import numpy as np
import pycolmap

MIN_POINTS = 30  # an image seeing fewer of the model's points gets no refitted focal length


def refitted_focals(rec: pycolmap.Reconstruction) -> dict[str, float]:
    """Refitted mean focal length (pixels) of every registered image with at least ``MIN_POINTS`` 3D points, by name."""
    options = pycolmap.AbsolutePoseRefinementOptions(refine_focal_length=True)
    out: dict[str, float] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        observed = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        if len(observed) < MIN_POINTS:
            continue
        points2d = np.array([xy for xy, _ in observed], np.float64)
        points3d = np.array([rec.points3D[pid].xyz for _, pid in observed], np.float64)
        camera = copy.copy(rec.cameras[image.camera_id])  # refined in place: the model's camera stays
        result = pycolmap.refine_absolute_pose(image.cam_from_world(), points2d, points3d,
                                               np.ones(len(points2d), bool), camera, options)
        if result is not None:
            out[image.name] = float(camera.mean_focal_length())
    return out


def spread(focals: dict[str, float], groups: dict[str, int]) -> float:
    """The largest 90th / 10th percentile ratio of the focal lengths within one camera group (groups with at least
    2 focal lengths; 1.0: they agree)."""
    by_group: dict[int, list[float]] = {}
    for name, focal in focals.items():
        if name in groups:
            by_group.setdefault(groups[name], []).append(focal)
    ratios = [float(np.percentile(f, 90) / max(np.percentile(f, 10), 1e-9)) for f in by_group.values() if len(f) >= 2]
    return max(ratios, default=1.0)
