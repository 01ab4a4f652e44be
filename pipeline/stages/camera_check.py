"""The camera check: whether the cameras the database stage shared were right to share, and the scene's
final models in ``sparse/<k>/``.

When cameras were shared (``cameras.fallback_per_image``) and the grouped model gives a reason to doubt
the grouping (``cameras.fallback_when: doubt``, :func:`doubt`: its best model leaves images out, or its
images' own focal lengths, each refitted alone against its points, spread above
``cameras.doubt_focal_spread`` within a shared camera; ``always``: every scene), the scene is mapped
again with one camera per image, and the two are judged by registered images and by what the per-image
model says of the sharing
(:func:`keep_per_image`). Where the per-image focal lengths of a shared camera's images disagree (their
90th / 10th percentile above ``cameras.fallback_focal_spread``: two lenses of one image size without
EXIF), per-image cameras are kept when they register more images, or as many while the grouped model's
mean reprojection error is above ``cameras.fallback_error_ratio`` times their own. Where the focal
lengths agree, the capture is one camera as the grouping said, and one camera constrains its intrinsics
far better than one per image: the per-image model must then register clearly more
(``cameras.fallback_min_gain`` of the grouped count more, and at least 2). Otherwise, and when the mapping ran out of time, or the time
budget has too little left, or a model was grown (``mapping.grow_from``: its cameras are the ones it had), or
the cameras are known (``cameras.file``), or
the check fails (a full disk, a COLMAP crash: the grouped model stands,
named in one line), ``sparse/`` holds the mapping stage's models as they are.
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path

from pipeline.infra.deadline import MIN_MAPPING_S
from pipeline.infra.failures import fatal_io_error
from pipeline.infra.paths import remove_tree
from pipeline.io.models import Models, best_model, copy_models, load_models
from pipeline.io.pairs_file import read_pairs
from pipeline.io.survey import read_survey
from pipeline.sfm import focal_refit
from pipeline.sfm.cameras import camera_groups, camera_priors
from pipeline.sfm.colmap_db import build_database
from pipeline.sfm.mapper import model_score, run_with_info
from pipeline.stages import StageInputs
from pipeline.stages.cache import done_info, note

logger = logging.getLogger(__name__)


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Check the grouping of the scene's cameras and write its final models to ``out``."""
    mapped, cameras = inputs["mapping"], conf["cameras"]
    infos = read_survey(inputs["images"])
    groups, _ = camera_groups(infos, cameras["mode"])
    deadline = inputs.context.deadline
    decision = None
    if (cameras["fallback_per_image"] and len(set(groups.values())) < len(groups) and not conf["mapping"]["grow_from"]
            and not cameras["file"]
            and not done_info(mapped).get("time_limited") and (deadline is None or deadline.left() > MIN_MAPPING_S)):
        grouped = load_models(mapped)
        why = doubt(grouped, groups, float(cameras["doubt_focal_spread"]))
        if why is None and cameras["fallback_when"] == "doubt":
            logger.info("%s: the grouped model registers every image and its images' own focal lengths agree: "
                        "no per-image camera check", inputs.scene().key)
            decision = {"kept": "grouped", "doubt": None}
        else:
            decision = {**_check(conf, inputs, infos, groups, grouped, out), "doubt": why}
    if decision is None or decision["kept"] != "per_image":
        copy_models(mapped, out)
    models = load_models(out)
    note(out, models={k: m.num_reg_images() for k, m in models.items()}, **({"fallback": decision} if decision else {}))
    return out


def _check(conf: dict, inputs: StageInputs, infos: dict, groups: dict[str, int], grouped: Models, out: Path) -> dict:
    """Map again with per-image cameras; the decision (and, when per-image wins, its models are in ``out``)."""
    key = inputs.scene().key
    work = out.parent
    alt_db, alt_out = work / "database-per-image.db", work / "sparse-per-image"
    per_image = camera_groups(infos, "per_image")[0]
    soft, hard = inputs.context.mapping_limits()
    try:
        build_database(conf["cameras"], camera_priors(infos, float(conf["cameras"]["focal_prior"])), per_image,
                       inputs["keypoints"], inputs["verification"], read_pairs(inputs["pairs"]), alt_db,
                       inputs.context.colmap_timeout())
        alt, _ = run_with_info(conf["mapping"], int(conf["run"]["seed"]), alt_db, inputs.scene().image_dir, alt_out, hard,
                               soft=soft, parts_executor=inputs.context.parts_executor())
    except (OSError, RuntimeError) as exc:  # a full disk, a COLMAP crash or timeout: the grouped model stands
        why = fatal_io_error(exc) or f"{type(exc).__name__}: {exc}"
        logger.warning("%s: the per-image camera check failed (%s); keeping the grouped model", key, why)
        for leftover in (alt_db, alt_out):
            with contextlib.suppress(OSError):
                remove_tree(leftover, work)
        return {"kept": "grouped", "error": why}
    finally:
        with contextlib.suppress(OSError):
            remove_tree(alt_db, work)
    min_size = int(conf["mapping"]["min_model_size"])
    score_grouped, score_alt = model_score(grouped, min_size), model_score(alt, min_size)
    (n_grouped, all_grouped, neg_grouped), (n_alt, all_alt, neg_alt) = score_grouped, score_alt
    spread = focal_spread(alt, groups)
    keep = keep_per_image(score_grouped, score_alt, spread, conf["cameras"])
    logger.info("%s: grouped cameras: %d images (%d in all models) at %.3f px; per-image cameras: %d images (%d) "
                "at %.3f px, focal spread %.3f within a shared camera: kept %s", key, n_grouped, all_grouped,
                -neg_grouped, n_alt, all_alt, -neg_alt, spread, "per-image" if keep else "grouped")
    if keep:
        remove_tree(out, work)
        alt_out.rename(out)
    else:
        remove_tree(alt_out, work)
    return {"grouped": [n_grouped, all_grouped, round(-neg_grouped, 4)], "per_image": [n_alt, all_alt, round(-neg_alt, 4)],
            "focal_spread": round(spread, 4), "kept": "per_image" if keep else "grouped"}


def doubt(grouped: Models, groups: dict[str, int], max_spread: float) -> str | None:
    """Why the grouped model leaves the camera grouping in doubt (None: it does not): its best model misses some of
    the ``groups``' images, or its images' refitted focal lengths (:mod:`pipeline.sfm.focal_refit`) spread above
    ``max_spread`` within a shared camera."""
    k = best_model(grouped)
    if k is None:
        return "no grouped model"
    registered = sum(image.has_pose and image.name in groups for image in grouped[k].images.values())
    if registered < len(groups):
        return f"the grouped model registers {registered} of {len(groups)} images"
    s = focal_refit.spread(focal_refit.refitted_focals(grouped[k]), groups)
    if s > max_spread:
        return f"its images' own focal lengths spread {s:.3f}x within a shared camera"
    return None


def focal_spread(models: Models, groups: dict[str, int]) -> float:
    """How far the per-image focal lengths of one shared camera's images disagree, in the best per-image model:
    the largest 90th / 10th percentile ratio over the groups with at least 2 registered images (1.0: agree)."""
    k = best_model(models)
    if k is None:
        return 1.0
    rec = models[k]
    focals = {im.name: float(rec.cameras[im.camera_id].mean_focal_length()) for im in rec.images.values() if im.has_pose}
    return focal_refit.spread(focals, groups)


def keep_per_image(grouped: tuple[int, int, float], per_image: tuple[int, int, float], spread: float,
                   cameras: dict) -> bool:
    """Whether the per-image model wins (scores of :func:`pipeline.sfm.mapper.model_score`; ``cameras``: the
    config section; see the module docstring)."""
    (n_grouped, all_grouped, neg_grouped), (n_alt, all_alt, neg_alt) = grouped, per_image
    if spread > float(cameras["fallback_focal_spread"]):  # the per-image focals say the sharing mixed lenses
        return (n_alt, all_alt) > (n_grouped, all_grouped) or (
            (n_alt, all_alt) == (n_grouped, all_grouped) and -neg_grouped > float(cameras["fallback_error_ratio"]) * -neg_alt)
    return n_alt >= n_grouped + max(2, math.ceil(float(cameras["fallback_min_gain"]) * n_grouped))
