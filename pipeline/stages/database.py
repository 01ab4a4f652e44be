"""The database stage: the COLMAP database of the scene (:mod:`pipeline.sfm.colmap_db`), with one camera
per group of images that share one (:func:`pipeline.sfm.cameras.camera_groups`, ``cameras.mode``) and
each group's prior focal length (EXIF, else ``cameras.focal_prior`` times the longest side)."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.io.pairs_file import read_pairs
from pipeline.io.survey import read_survey
from pipeline.sfm.cameras import camera_groups, camera_priors
from pipeline.sfm.colmap_db import build_database
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Write the scene's ``database.db`` (see the module docstring)."""
    cameras = conf["cameras"]
    infos = read_survey(inputs["images"])
    groups, reason = camera_groups(infos, cameras["mode"])
    logger.info("%s: cameras %s", inputs.scene().key, reason)
    counts = build_database(cameras, camera_priors(infos, float(cameras["focal_prior"])), groups, inputs["keypoints"],
                            inputs["verification"], read_pairs(inputs["pairs"]), out, inputs.context.colmap_timeout())
    note(out, **counts)
    return out
