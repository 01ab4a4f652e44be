"""The images stage: every image of the scene hashed, decoded once (to validate it) and measured, with its
EXIF, into ``images.json`` (:mod:`pipeline.io.survey`). Images that cannot be used are named as problems
and left out; the others' identities are what every later stage's cache key depends on."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.io.digest import file_sha1
from pipeline.io.images import ImageError, checked_focal, image_size, read_exif
from pipeline.io.survey import ImageInfo, read_survey, write_survey
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)

MIN_SIDE = 16  # smaller images cannot be matched (the matchers' coarse grids are 8-16 px cells)



def survey_images(image_dir: Path, names: list[str], known: dict[str, ImageInfo]) -> tuple[dict[str, ImageInfo], list[str]]:
    """Hash, decode (to validate) and measure every image; return infos of the usable ones and problems.

    An image whose bytes hash to the same value as in ``known`` (a previous survey) is not decoded again.
    """
    infos: dict[str, ImageInfo] = {}
    problems: list[str] = []
    for name in names:
        path = Path(image_dir) / name
        try:
            digest = file_sha1(path)
        except OSError as exc:
            problems.append(f"{path}: cannot read image file: {exc.strerror or exc}")
            continue
        info = known.get(name)
        if info is None or info.sha1 != digest:
            try:
                w, h = image_size(path)
            except ImageError as exc:
                problems.append(str(exc))
                continue
            exif = read_exif(path, w, h)
            info = ImageInfo(digest, w, h, exif.focal_px, exif.make, exif.model, exif.orientation)
        elif info.exif_focal is not None and checked_focal(info.exif_focal, info.width, info.height, path) is None:
            info = ImageInfo(info.sha1, info.width, info.height, None, info.make, info.model, info.orientation)
        if min(info.width, info.height) < MIN_SIDE:
            problems.append(f"{path}: image is {info.width}x{info.height}, below the minimum side of {MIN_SIDE} px; skipped")
            continue
        if info.orientation != 1:
            logger.warning("%s: EXIF orientation %d ignored: pixels are used as stored (as COLMAP and the IMC "
                           "ground truth use them)", path, info.orientation)
        infos[name] = info
    return infos, problems


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Survey the scene's images into ``out`` (``images.json``), reusing what an earlier survey there found of
    images whose bytes have not changed."""
    scene = inputs.scene()
    infos, problems = survey_images(scene.image_dir, list(scene.names), read_survey(out))
    for problem in problems:
        logger.error("%s: %s", scene.key, problem)
    write_survey(out, infos)
    note(out, images=len(infos), problems=problems)
    return out
