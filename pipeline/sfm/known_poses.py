"""Points from known poses (COLMAP's ``point_triangulator``): a model whose images keep the poses given, and
whose points are triangulated from the database's verified matches (``pycolmap.triangulate_points``),
the intrinsics refined with the poses held fixed. It runs in a child process
(:mod:`pipeline.infra.isolation`), as all of COLMAP's work does."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.infra.isolation import run_isolated
from pipeline.sfm.geometry import Pose

logger = logging.getLogger(__name__)


def posed_reconstruction(database: Path, poses: dict[str, Pose], intrinsics: dict[str, pycolmap.Camera] | None = None
                         ) -> tuple[pycolmap.Reconstruction, list[str]]:
    """A model holding the database's cameras and, for every database image with a pose in ``poses`` (by
    name), that image at that pose (no points yet); and the names of the database images without one.
    ``intrinsics``: cameras by image name whose parameters that image's database camera takes (the first
    image of each camera decides; only where the camera models agree)."""
    rec = pycolmap.Reconstruction()
    missing = []
    with pycolmap.Database.open(str(database)) as db:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        decided: set[int] = set()
        for image in images:
            known = (intrinsics or {}).get(image.name)
            camera = cameras.get(image.camera_id)
            if (known is not None and camera is not None and image.camera_id not in decided and known.model == camera.model
                    and (known.width, known.height) == (camera.width, camera.height)):
                camera.params = known.params
                decided.add(image.camera_id)
        for camera in cameras.values():
            rec.add_camera_with_trivial_rig(camera)
        for image in images:
            if image.name not in poses:
                missing.append(image.name)
                continue
            R, t = poses[image.name]
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, np.float64)), np.asarray(t, np.float64))
            rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=image.camera_id,
                                                            image_id=image.image_id), pose)
    return rec, missing


def _triangulate(database: str, image_dir: str, poses: dict[str, Pose], out: str, refine_intrinsics: bool,
                 min_num_matches: int) -> dict:
    """The child's work: build, triangulate, write ``out``; what it found."""
    rec, missing = posed_reconstruction(Path(database), poses)
    options = pycolmap.IncrementalPipelineOptions()
    options.min_num_matches = int(min_num_matches)
    result = pycolmap.triangulate_points(rec, database, image_dir, out, clear_points=True, options=options,
                                         refine_intrinsics=refine_intrinsics)
    result.write(out)
    return {"images": result.num_reg_images(), "points": result.num_points3D(), "without_pose": missing}


def triangulate_known_poses(database: Path, image_dir: Path, poses: dict[str, Pose], out: Path,
                            refine_intrinsics: bool = True, min_num_matches: int = 15, timeout: float | None = None
                            ) -> dict:
    """Write the model of ``poses`` with points triangulated from ``database`` into ``out`` (created); return
    its image and point counts and the database images that had no pose (left out)."""
    out.mkdir(parents=True, exist_ok=True)
    return run_isolated(_triangulate, (str(database), str(image_dir), dict(poses), str(out), bool(refine_intrinsics),
                                       int(min_num_matches)), f"triangulating {database}", timeout, disk=out)
