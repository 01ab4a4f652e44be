"""What a scene will cost: seconds per stage predicted from its image count, its image sizes and the config, with
rates measured by ``bench/bench_scale.py`` (the time budget's prior; :class:`pipeline.run.budget.TimeBudget` then
scales it by what the scenes already run took against their own prediction).

The model follows how each stage grows:

* per image (listing, retrieval features, keypoints, database): proportional to the pixels each is worked at;
* pairs: exhaustive below ``pairs.exhaustive_below``, else about ``PAIRS_PER_TOP_K * top_k`` per image (retrieval
  keeps top-k partners, and most pairs are picked from both sides);
* matching per pair: SIFT a fixed part plus one growing with the keypoints squared (the descriptor product);
  TopicFM with the pixels of its working size, per device;
* mapping: incremental mapping grows as ``N ** MAP_EXPONENT`` (faster as N grows) and with the keypoints to the power
  ``KEYPOINT_EXPONENT``; above ``mapping.partition.above`` images it is that cost per part (the bisection makes a
  power of two of parts) plus the join (triangulation, bundle adjustment, principal points), which grows as
  ``N ** JOIN_EXPONENT`` (:mod:`pipeline.sfm.partitioned`); then the camera check's refits, linear.

Rates are for the reference machine (``REFERENCE``); elsewhere the first scenes' measured times correct them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from PIL import Image as PILImage

REFERENCE = "2 cores of an AMD EPYC (Zen 4, AVX-512 BF16), bench/bench_scale.py (bench/README.md, Scale)"
SAMPLED_IMAGES = 50  # image headers read to estimate a scene's image sizes
# Rates fitted on the rendered streets of bench_scale.py (640x480, SIFT; default and cheap profiles, 100-800 views)
PAIRS_PER_TOP_K = 0.54  # retrieval pairs per image, per unit of top_k (0.54-0.55 measured at 100-800 views)
KEYPOINTS_PER_MP = 9000.0  # SIFT keypoints found per working megapixel (capped by max_keypoints)
IMAGE_S_PER_MP = 0.16  # per image and working megapixel: listing, keypoints, database
RETRIEVAL_S_PER_MP = 0.35  # per image and megapixel at the retrieval size
SIFT_PAIR_S = (0.025, 0.0052)  # matching + verification per pair: a + b * (keypoints / 1000) ** 2
TOPICFM_PAIR_S_PER_MP = {"cpu": 16.0, "cuda": 0.25}  # per pair and working megapixel (bench_topicfm on 2 cores; a GPU)
MAP_S = 0.0332  # incremental mapping: seconds = MAP_S * N ** MAP_EXPONENT * (keypoints / 2000) ** KEYPOINT_EXPONENT
MAP_EXPONENT = 1.6  # 1.31 from 100 to 200 views (cheap), 1.76 from a 120-view part to 400 views (default)
KEYPOINT_EXPONENT = 1.5
MAP_REFERENCE_KEYPOINTS = 2000.0
JOIN_S = 0.0117  # joining the parts: seconds = JOIN_S * N ** JOIN_EXPONENT * (keypoints / 2000) ** KEYPOINT_EXPONENT
JOIN_EXPONENT = 1.6
CAMERA_CHECK_S_PER_IMAGE = 0.03  # the refitted focal lengths of the camera check (no second mapping)


@dataclass(frozen=True)
class Prediction:
    """Predicted seconds of one scene, per stage group, and the numbers they come from."""

    images: int
    pairs: float
    keypoints: float
    per_image: float
    matching: float
    mapping: float

    @property
    def total(self) -> float:
        """Seconds of the whole scene."""
        return self.per_image + self.matching + self.mapping

    def describe(self) -> str:
        """One line: the total and its parts."""
        return (f"{self.total:.0f}s predicted ({self.images} images, {self.pairs:.0f} pairs, {self.keypoints:.0f} "
                f"keypoints/image: images {self.per_image:.0f}s, matching {self.matching:.0f}s, mapping {self.mapping:.0f}s)")


def mean_megapixels(paths: Sequence[Path]) -> float:
    """Mean size in megapixels of the images (headers of at most ``SAMPLED_IMAGES`` spread over them; unreadable
    ones are skipped; 0.3 when none can be read)."""
    if not paths:
        return 0.3
    step = max(1, math.ceil(len(paths) / SAMPLED_IMAGES))
    sizes = []
    for path in list(paths)[::step]:
        try:
            with PILImage.open(path) as im:
                sizes.append(im.size[0] * im.size[1] / 1e6)
        except (OSError, ValueError, PILImage.DecompressionBombError):
            continue
    return sum(sizes) / len(sizes) if sizes else 0.3


def unit_megapixels(units: Sequence) -> dict[str, float]:
    """:func:`mean_megapixels` of each unit (a scene or an IMC2025 dataset: its ``key``, ``image_dir`` and
    ``names``), by key: what :class:`pipeline.run.budget.TimeBudget` shares the time by."""
    return {u.key: mean_megapixels([Path(u.image_dir) / n for n in u.names]) for u in units}


def _working(megapixels: float, max_size: object) -> float:
    """Megapixels of an image of ``megapixels`` (4:3) once its longest side is at most ``max_size`` (None: as is)."""
    if not max_size:
        return megapixels
    longest = math.sqrt(megapixels * 1e6 * 4 / 3)
    return megapixels * min(1.0, float(max_size) / longest) ** 2  # type: ignore[arg-type]


def _mapping_seconds(n: int, keypoints: float, mapping: Mapping) -> float:
    """Incremental mapping of ``n`` images, or the parts and their join above ``partition.above``; then the camera
    check's refits."""
    scale = (max(keypoints, 1.0) / MAP_REFERENCE_KEYPOINTS) ** KEYPOINT_EXPONENT
    part = mapping["partition"]
    above, size, overlap = int(part["above"]), int(part["max_images"]), int(part["overlap"])
    check = CAMERA_CHECK_S_PER_IMAGE * n
    if not above or n <= above or mapping["method"] != "incremental":
        return MAP_S * scale * n**MAP_EXPONENT + check
    parts = 2 ** max(0, math.ceil(math.log2(n / size)))  # recursive bisection: halves until a part fits
    per_part = n / parts + overlap
    return parts * MAP_S * scale * per_part**MAP_EXPONENT + JOIN_S * scale * n**JOIN_EXPONENT + check


def predict_scene(n_images: int, megapixels: float, config: Mapping, device: str = "cpu") -> Prediction:
    """Seconds a scene of ``n_images`` images of ``megapixels`` each will take with ``config`` (see the module
    docstring); ``device``: where TopicFM runs (cpu | cuda)."""
    n = max(0, int(n_images))
    pairs_conf, matcher = config["pairs"], config["matcher"]
    if "exhaustive" in pairs_conf["strategies"] or n < int(pairs_conf["exhaustive_below"]):
        pairs = n * (n - 1) / 2
    else:
        pairs = min(n * (n - 1) / 2, PAIRS_PER_TOP_K * int(pairs_conf["retrieval"]["top_k"]) * n)
    sift = matcher["sift"]
    working = _working(megapixels, sift["max_size"])
    keypoints = min(float(sift["max_keypoints"]), KEYPOINTS_PER_MP * working)
    retrieval = _working(megapixels, pairs_conf["retrieval"]["max_size"])
    per_image = n * (IMAGE_S_PER_MP * working + RETRIEVAL_S_PER_MP * retrieval)
    if matcher["name"] == "topicfm":
        rate = TOPICFM_PAIR_S_PER_MP.get(device, TOPICFM_PAIR_S_PER_MP["cpu"])
        per_pair = rate * _working(megapixels, matcher["topicfm"]["max_size"])
    else:
        a, b = SIFT_PAIR_S
        per_pair = a + b * (keypoints / 1000.0) ** 2
    return Prediction(n, pairs, keypoints, per_image, pairs * per_pair, _mapping_seconds(n, keypoints, config["mapping"]))
