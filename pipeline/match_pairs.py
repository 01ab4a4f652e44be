"""Stage 2: match every pair of the pairs file into ``matches-<matcher>-<hash>.h5`` (format:
:mod:`pipeline.io.matches_h5`).

Work goes to ``<file>.partial`` first, one flushed pair at a time, so an interrupted run resumes
from the pairs already matched; each pair is marked with the identity of its two images, so a
changed image re-matches exactly its pairs. Pairs that failed (an unreadable image) are retried by
the next run.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cache import stage_key
from pipeline.images import ImageError, read_image, upright, upright_to_stored
from pipeline.io.matches_h5 import MatchesWriter, pair_identity, signature_text
from pipeline.io.pairs_file import Pair
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.progress import progress

logger = logging.getLogger(__name__)


class ImageCache:
    """Decoded images (or per-image features, for feature matchers) by name, least recently used first
    out, each turned upright by its entry in ``rotations`` (degrees; see :mod:`pipeline.orientation`);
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


def output_name(matcher: Matcher) -> str:
    """The matches file of a matcher's settings: ``matches-<name>-<hash of its signature>.h5``."""
    return f"matches-{matcher.name}-{stage_key(matcher.signature())}.h5"


def run(
    matcher: Matcher, image_dir: Path, pairs: list[Pair], out: Path,
    identities: dict[str, str] | None = None, cache_size: int = 64, rotations: dict[str, int] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, int]:
    """Match ``pairs`` of images in ``image_dir`` into ``out``; return counts (matched, failed, resumed,
    skipped: left for lack of time, once ``stop()`` is true: the time budget's end of matching).

    ``identities`` (image name -> content identity) marks each pair, so a pair is reused only for
    the same image contents (include an image's rotation in its identity when ``rotations`` turn it).
    ``rotations``: degrees each image is turned by; it is matched upright (keypoints still in its pixels).
    """
    signature = signature_text(matcher.signature())
    writer = MatchesWriter(out, signature, matcher_facts(matcher))
    counts = {"matched": 0, "failed": 0, "resumed": 0, "skipped": 0}
    cache = ImageCache(image_dir, matcher, cache_size, rotations)
    finished = False
    try:
        todo = writer.todo(pairs, identities, counts)
        for n, (a, b) in enumerate(progress(todo, desc="match", unit="pair")):
            if stop is not None and stop():
                counts["skipped"] = len(todo) - n
                logger.warning("time budget: %d of %d pairs left unmatched (the next run matches them)",
                               counts["skipped"], len(todo))
                break
            try:
                out_pair = match_pair(matcher, cache, a, b)
            except ImageError as exc:
                logger.error("skipping pair %s %s: %s", a, b, exc)
                counts["failed"] += 1
                continue
            writer.write(a, b, out_pair, pair_identity(identities, a, b))
            counts["matched"] += 1
        finished = True
    finally:
        writer.close(finished=finished)
    return counts
