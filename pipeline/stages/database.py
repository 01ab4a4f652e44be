"""The database stage: the COLMAP database of the scene (:mod:`pipeline.sfm.colmap_db`), with one camera
per group of images that share one (:func:`pipeline.sfm.cameras.camera_groups`, ``cameras.mode``) and
each group's prior focal length (EXIF, else ``cameras.focal_prior`` times the longest side)."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

from pipeline.io.known_cameras import read_known_cameras
from pipeline.io.pairs_file import read_pairs
from pipeline.io.survey import read_survey
from pipeline.sfm.cameras import CameraPrior, camera_groups, camera_priors
from pipeline.sfm.colmap_db import build_database
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def with_known_cameras(path: Path, infos: dict, groups: dict[str, int], priors: dict[str, CameraPrior]
                       ) -> tuple[dict[str, int], dict[str, CameraPrior]]:
    """Groups and priors with the known cameras of ``path`` (:mod:`pipeline.io.known_cameras`): images of one known
    camera share it; the others keep their groups."""
    known = read_known_cameras(path, {n: (i.width, i.height) for n, i in infos.items()})
    ids: dict[object, int] = {}
    out_groups, out_priors = {}, {}
    for name in sorted(groups):
        camera = known.get(name)
        key = ("known", camera) if camera is not None else ("group", groups[name])
        out_groups[name] = ids.setdefault(key, len(ids))
        prior = priors[name]
        out_priors[name] = prior if camera is None else replace(prior, known=(camera.model, camera.params))
    return out_groups, out_priors


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Write the scene's ``database.db`` (see the module docstring)."""
    cameras = conf["cameras"]
    infos = read_survey(inputs["images"])
    groups, reason = camera_groups(infos, cameras["mode"])
    logger.info("%s: cameras %s", inputs.scene().key, reason)
    priors = camera_priors(infos, float(cameras["focal_prior"]))
    if cameras["file"]:
        groups, priors = with_known_cameras(Path(cameras["file"]), infos, groups, priors)
        logger.info("%s: %d of %d images have a known camera (%s, %s)", inputs.scene().key,
                    sum(p.known is not None for p in priors.values()), len(priors), cameras["file"], cameras["known"])
    counts = build_database(cameras, priors, groups, inputs["keypoints"], inputs["verification"],
                            read_pairs(inputs["pairs"]), out, inputs.context.colmap_timeout())
    note(out, **counts)
    return out
