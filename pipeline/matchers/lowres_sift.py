"""Low-resolution SIFT matches verified by MAGSAC: the cheap look at a scene that pair prematching
(:mod:`pipeline.pairing.prematch`) and orientation detection (:mod:`pipeline.stages.orientation`) both take."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from pipeline.io.images import read_image
from pipeline.io.pairs_file import Pair
from pipeline.matchers.sift import SiftFeatures, SiftMatcher
from pipeline.sfm.geometry import estimate_fundamental

SEED = 0  # MAGSAC's seed here: these looks are not part of run.seed's draws


class LowResSift:
    """SIFT features of every image of ``names`` at ``max_size``, extracted once, and their scales
    (original / working size, at least 1)."""

    def __init__(self, image_dir: Path, names: list[str], max_size: int, max_keypoints: int, **sift: object) -> None:
        self.sift = SiftMatcher(max_size=int(max_size), max_keypoints=int(max_keypoints), **sift)
        self.features: dict[str, SiftFeatures] = {}
        self.scales: dict[str, float] = {}
        for name in sorted(names):
            image = read_image(Path(image_dir) / name)
            self.features[name] = self.sift.extract(image)
            self.scales[name] = max(1.0, max(image.shape[:2]) / float(max_size))

    def verified(self, pairs: Iterable[Pair], threshold_px: float, max_iters: int, with_indices: bool = False
                 ) -> Iterator[tuple[Pair, dict[str, np.ndarray], np.ndarray | None, np.ndarray]]:
        """(pair, its matches, F or None, inlier mask) for each pair of two known images; ``threshold_px`` is in
        original pixels at the working size (scaled by the larger of the two images' scales)."""
        for a, b in pairs:
            if a not in self.features or b not in self.features:
                continue
            m = self.sift.match_features(self.features[a], self.features[b], with_indices=with_indices)
            threshold = float(threshold_px) * max(self.scales[a], self.scales[b])
            F, mask = estimate_fundamental(m["keypoints0"], m["keypoints1"], threshold, 0.999, int(max_iters), SEED)
            yield (a, b), m, F, mask
