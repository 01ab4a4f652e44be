"""Matching one pair with any matcher: images (or, for feature matchers, their features) decoded once into
an LRU, turned upright where the orientation stage says so, the keypoints brought back to the stored
images' pixels. The matching stage, the Ray actors and the notebook's preview share it."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.images import read_image, upright, upright_to_stored
from pipeline.matchers.base import FeatureMatcher, Matcher


class ImageCache:
    """Decoded images (or per-image features, for feature matchers) by name, least recently used first
    out, each turned upright by its entry in ``rotations`` (degrees; see :mod:`pipeline.stages.orientation`);
    ``loaded`` counts the images decoded so far (shared by the local and the Ray matching)."""

    def __init__(self, image_dir: Path, matcher: Matcher, size: int, rotations: dict[str, int] | None = None) -> None:
        self.image_dir, self.matcher, self.size = image_dir, matcher, size
        self.features = isinstance(matcher, FeatureMatcher)
        self.items: OrderedDict[str, Any] = OrderedDict()
        self.rotations: dict[str, int] = dict(rotations or {})
        self.stored_size: dict[str, tuple[int, int]] = {}  # (width, height) of each image as stored
        self.loaded = 0

    def get(self, name: str, load: Callable[[], np.ndarray] | None = None) -> Any:
        """The image (or its features) ``name``, read from ``image_dir`` (or by ``load``) on a miss."""
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        image = load() if load is not None else read_image(self.image_dir / name)
        self.stored_size[name] = (int(image.shape[1]), int(image.shape[0]))
        image = upright(image, self.rotations.get(name, 0))
        item = self.matcher.extract(image) if self.features else image  # type: ignore[attr-defined]
        self.items[name] = item
        self.loaded += 1
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return item


def match_pair(matcher: Matcher, cache: ImageCache, a: str, b: str,
               loads: tuple[Callable[[], np.ndarray] | None, Callable[[], np.ndarray] | None] = (None, None)) -> dict:
    """Match one pair from ``cache`` (images turned upright as it says); keypoints come back in the stored
    images' pixels. ImageError when an image cannot be read. A matcher of stored matches
    (``match_names``, :mod:`pipeline.matchers.hloc`) reads them by name, without the images."""
    if hasattr(matcher, "match_names"):
        return matcher.match_names(a, b)
    ia, ib = cache.get(a, loads[0]), cache.get(b, loads[1])
    out = matcher.match_features(ia, ib) if cache.features else matcher.match(ia, ib)  # type: ignore[attr-defined]
    turned = {0: cache.rotations.get(a, 0), 1: cache.rotations.get(b, 0)}
    if not any(turned.values()):
        return out
    out = dict(out)
    for side, name in ((0, a), (1, b)):
        for key in (f"keypoints{side}", f"coarse_keypoints{side}"):
            if key in out:
                out[key] = upright_to_stored(out[key], turned[side], cache.stored_size[name])
    return out


def matcher_facts(matcher: Matcher) -> dict:
    """What the stages after matching need to know of ``matcher``, recorded in the matches file."""
    shares = bool(getattr(matcher, "shares_keypoints", False))
    return {"shares_keypoints": shares, "max_size": getattr(matcher, "conf", {}).get("max_size")}
