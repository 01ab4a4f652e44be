"""Stage 5: write the COLMAP database: cameras, images, keypoints, raw matches and verified geometries.

COLMAP puts the pixel origin at the top-left corner of the image (the first pixel centre is at
(0.5, 0.5)), while our keypoints have pixel centres at integers: keypoints get +0.5 and each F is
transformed to match (F' = T^-T F T^-1, T = translation by 0.5). Geometries are written as
UNCALIBRATED with F: pycolmap 4.2 skips UNDEFINED ones when it loads the database.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.atomic import atomic_path
from pipeline.pairs import Pair

logger = logging.getLogger(__name__)

_SHIFT = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraPrior:
    """Size and prior focal length (pixels) of one image; ``from_exif`` says where the focal came from."""

    width: int
    height: int
    focal: float
    from_exif: bool


def shift_fundamental(F: np.ndarray) -> np.ndarray:
    """Express F (pixel centres at integers) in COLMAP's corner-origin coordinates."""
    inv = np.linalg.inv(_SHIFT)
    return inv.T @ F @ inv


def make_camera(model: str, prior: CameraPrior) -> pycolmap.Camera:
    """A pycolmap camera with the prior focal length and the principal point at the image centre."""
    cam = pycolmap.Camera.create_from_model_name(1, model, prior.focal, prior.width, prior.height)
    cam.has_prior_focal_length = prior.from_exif
    return cam


def write_database(
    path: Path,
    priors: dict[str, CameraPrior],
    keypoints: dict[str, np.ndarray],
    raw_matches: dict[Pair, np.ndarray],
    verified: dict[Pair, tuple[np.ndarray, np.ndarray]],
    camera_model: str = "SIMPLE_RADIAL",
    shared_camera: bool = False,
) -> dict[str, int]:
    """Create ``database.db`` (atomically) for the images of ``priors``; return image and pair counts.

    ``shared_camera`` gives all images of the same size one camera (intrinsics refined jointly).
    """
    names = sorted(priors)
    with atomic_path(path, suffix=".db") as tmp:
        tmp.unlink()  # pycolmap creates the file itself
        with pycolmap.Database.open(str(tmp)) as db, pycolmap.DatabaseTransaction(db):
            ids: dict[str, int] = {}
            shared_ids: dict[tuple[int, int], int] = {}  # one shared camera per image size
            for name in names:
                size = (priors[name].width, priors[name].height)
                if shared_camera and size in shared_ids:
                    cam_id = shared_ids[size]
                else:
                    cam_id = shared_ids[size] = db.write_camera(make_camera(camera_model, priors[name]))
                ids[name] = db.write_image(pycolmap.Image(name=name, camera_id=cam_id))
                kp = keypoints.get(name, np.zeros((0, 2), np.float32)).astype(np.float32) + 0.5
                db.write_keypoints(ids[name], kp)
            for (a, b), m in raw_matches.items():
                if a in ids and b in ids and len(m):
                    db.write_matches(ids[a], ids[b], m.astype(np.uint32))
            for (a, b), (F, inliers) in verified.items():
                if a not in ids or b not in ids:
                    continue
                tvg = pycolmap.TwoViewGeometry()
                tvg.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                tvg.F = shift_fundamental(F)
                tvg.inlier_matches = inliers.astype(np.uint32)
                db.write_two_view_geometry(ids[a], ids[b], tvg)
    return {"images": len(names), "verified_pairs": len(verified)}
