"""The COLMAP database of a scene: cameras, images, keypoints, raw matches and verified geometries (the
database stage, and the camera check's per-image one).

COLMAP puts the pixel origin at the top-left corner of the image (the first pixel centre is at
(0.5, 0.5)), while our keypoints have pixel centres at integers: keypoints get +0.5 and each F is
transformed to match (:func:`pipeline.sfm.geometry.shift_fundamental`). Geometries are written as
UNCALIBRATED with F: pycolmap 4.2 skips UNDEFINED ones when it loads the database.
"""

from __future__ import annotations

import errno
import logging
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.infra.isolation import run_isolated
from pipeline.io.atomic import atomic_path, remove_stale_temporaries
from pipeline.io.keypoints_h5 import read_keypoints, read_merged_matches
from pipeline.io.pairs_file import Pair
from pipeline.io.verified_h5 import Verified, read_verified
from pipeline.sfm.cameras import CameraPrior
from pipeline.sfm.geometry import shift_fundamental

logger = logging.getLogger(__name__)


def make_camera(model: str, prior: CameraPrior) -> pycolmap.Camera:
    """A pycolmap camera with the prior focal length and the principal point at the image centre, or the known
    camera of the prior (its model and parameters)."""
    if prior.known is not None:
        name, params = prior.known
        cam = pycolmap.Camera.create_from_model_name(1, name, prior.focal, prior.width, prior.height)
        cam.params = list(params)
        cam.has_prior_focal_length = True
        return cam
    cam = pycolmap.Camera.create_from_model_name(1, model, prior.focal, prior.width, prior.height)
    cam.has_prior_focal_length = prior.from_exif
    return cam


def write_database(
    path: Path,
    priors: dict[str, CameraPrior],
    keypoints: dict[str, np.ndarray],
    raw_matches: dict[Pair, np.ndarray],
    verified: Verified,
    groups: dict[str, int],
    camera_model: str = "SIMPLE_RADIAL",
) -> dict[str, int]:
    """Create ``database.db`` (atomically) for the images of ``priors``; return image, pair and camera counts.

    ``groups`` gives each image its camera index (images of one index share one camera, whose prior
    is that of the group's first image by name; see :func:`pipeline.sfm.cameras.camera_groups`).
    """
    names = sorted(priors)
    with atomic_path(path, suffix=".db") as tmp:
        tmp.unlink()  # pycolmap creates the file itself
        try:
            camera_count = _fill(tmp, names, groups, priors, keypoints, raw_matches, verified, camera_model)
        finally:
            sidecars = [tmp.with_name(tmp.name + s) for s in ("-wal", "-shm")]
            unfinished = sidecars[0].exists()  # SQLite could not fold its log back (a full disk)
            for extra in sidecars:
                extra.unlink(missing_ok=True)
        if unfinished:
            raise OSError(errno.ENOSPC, "the SQLite log could not be written back (is the disk full?)", str(path))
    return {"images": len(names), "verified_pairs": len(verified), "cameras": camera_count}


def _fill(tmp: Path, names: list[str], groups: dict[str, int], priors: dict[str, CameraPrior],
          keypoints: dict[str, np.ndarray], raw_matches: dict[Pair, np.ndarray], verified: Verified,
          camera_model: str) -> int:
    """Write cameras, images, keypoints, matches and two-view geometries into a new database; return the camera count."""
    with pycolmap.Database.open(str(tmp)) as db, pycolmap.DatabaseTransaction(db):
        ids: dict[str, int] = {}
        camera_ids: dict[int, int] = {}
        for name in names:
            group = groups[name]
            if group not in camera_ids:
                camera_ids[group] = db.write_camera(make_camera(camera_model, priors[name]))
            ids[name] = db.write_image(pycolmap.Image(name=name, camera_id=camera_ids[group]))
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
    return len(camera_ids)


def build_database(conf: dict, priors: dict[str, CameraPrior], groups: dict[str, int], keypoints_path: Path,
                   verified_path: Path, pairs: list[Pair], out: Path, timeout: float | None = None) -> dict[str, int]:
    """Write the database ``out`` from the merged keypoints and the verified pairs, with the cameras of
    ``groups`` (``conf``: the ``cameras`` section).

    It runs in a child process (:func:`pipeline.infra.isolation.run_isolated`): SQLite failing on a full disk
    can abort COLMAP's process, and then only the child dies; its temporary files are removed and
    the failure is raised here (ENOSPC when the disk is full).
    """
    try:
        return run_isolated(_from_files, (conf["model"], priors, groups, Path(keypoints_path), Path(verified_path),
                                          list(pairs), Path(out)), f"writing {out}", timeout, disk=Path(out).parent)
    except BaseException:
        remove_stale_temporaries(out)
        raise


def _from_files(model: str, priors: dict[str, CameraPrior], groups: dict[str, int], keypoints_path: Path,
                verified_path: Path, pairs: list[Pair], out: Path) -> dict[str, int]:
    """The body of :func:`build_database`, in the child process."""
    raw = read_merged_matches(keypoints_path, pairs)
    return write_database(out, priors, read_keypoints(keypoints_path), raw, read_verified(verified_path), groups, model)


def write_part_database(source: Path, names: set[str], out: Path) -> int:
    """A database of the images ``names`` of ``source`` only (a part of a large scene, :mod:`pipeline.sfm.partitioned`):
    their cameras, keypoints and the two-view geometries between them, every image and camera keeping its id (so
    the models of several parts name the same images alike); returns the number of images written."""
    with pycolmap.Database.open(str(source)) as src:
        images = [im for im in src.read_all_images() if im.name in names]
        ids = {im.image_id for im in images}
        cameras = {c.camera_id: c for c in src.read_all_cameras() if c.camera_id in {im.camera_id for im in images}}
        keypoints = {im.image_id: src.read_keypoints(im.image_id) for im in images}
        pair_ids, geometries = src.read_two_view_geometries()
    with pycolmap.Database.open(str(out)) as db, pycolmap.DatabaseTransaction(db):
        for camera_id in sorted(cameras):
            db.write_camera(cameras[camera_id], use_camera_id=True)
        for image in sorted(images, key=lambda im: im.image_id):
            db.write_image(pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
                           use_image_id=True)
            db.write_keypoints(image.image_id, keypoints[image.image_id])
        for pair_id, tvg in zip(pair_ids, geometries):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            if a in ids and b in ids:
                db.write_two_view_geometry(a, b, tvg)
    return len(images)
