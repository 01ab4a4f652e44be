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
from tqdm import tqdm

from pipeline.cache import stage_key
from pipeline.images import ImageError, read_image
from pipeline.io.matches_h5 import MatchesWriter, pair_identity, signature_text
from pipeline.io.pairs_file import Pair
from pipeline.matchers.base import FeatureMatcher, Matcher

logger = logging.getLogger(__name__)


class ImageCache:
    """Decoded images (or per-image features, for feature matchers) by name, least recently used first
    out; ``loaded`` counts the images decoded so far (shared by the local and the Ray matching)."""

    def __init__(self, image_dir: Path, matcher: Matcher, size: int) -> None:
        self.image_dir, self.matcher, self.size = image_dir, matcher, size
        self.features = isinstance(matcher, FeatureMatcher)
        self.items: OrderedDict[str, Any] = OrderedDict()
        self.loaded = 0

    def get(self, name: str, load: Callable[[], np.ndarray] | None = None) -> Any:
        """The image (or its features) ``name``, read from ``image_dir`` (or by ``load``) on a miss."""
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        image = load() if load is not None else read_image(self.image_dir / name)
        item = self.matcher.extract(image) if self.features else image  # type: ignore[attr-defined]
        self.items[name] = item
        self.loaded += 1
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return item


def output_name(matcher: Matcher) -> str:
    """The matches file of a matcher's settings: ``matches-<name>-<hash of its signature>.h5``."""
    return f"matches-{matcher.name}-{stage_key(matcher.signature())}.h5"


def run(
    matcher: Matcher, image_dir: Path, pairs: list[Pair], out: Path,
    identities: dict[str, str] | None = None, cache_size: int = 64,
) -> dict[str, int]:
    """Match ``pairs`` of images in ``image_dir`` into ``out``; return counts (matched, failed, resumed).

    ``identities`` (image name -> content identity) marks each pair, so a pair is reused only for
    the same image contents.
    """
    signature = signature_text(matcher.signature())
    writer = MatchesWriter(out, signature)
    counts = {"matched": 0, "failed": 0, "resumed": 0}
    cache = ImageCache(image_dir, matcher, cache_size)
    finished = False
    try:
        todo = writer.todo(pairs, identities, counts)
        for a, b in tqdm(todo, desc="match", unit="pair", leave=False):
            try:
                ia, ib = cache.get(a), cache.get(b)
            except ImageError as exc:
                logger.error("skipping pair %s %s: %s", a, b, exc)
                counts["failed"] += 1
                continue
            if cache.features:
                out_pair = matcher.match_features(ia, ib)  # type: ignore[attr-defined]
            else:
                out_pair = matcher.match(ia, ib)
            writer.write(a, b, out_pair, pair_identity(identities, a, b))
            counts["matched"] += 1
        finished = True
    finally:
        writer.close(finished=finished)
    return counts
