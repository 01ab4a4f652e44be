"""Stage 2: match every pair of the pairs file and store the matches in HDF5.

``matches.h5`` holds one group per pair, ``/<name0>/<name1>``, with ``keypoints0``, ``keypoints1``
(float32 (N, 2), original-image pixels, pixel centres at integer coordinates) and ``confidence``.
Work goes to ``<file>.partial`` first, one flushed pair at a time, so an interrupted run resumes
from the pairs already matched. The file is renamed into place at the end of the stage; pairs that
failed (an unreadable image) are retried by the next run.
"""

from __future__ import annotations

import json
import logging
import os
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from pipeline.images import ImageError, read_image
from pipeline.matchers.base import Matcher
from pipeline.pairs import Pair

logger = logging.getLogger(__name__)


class _ImageCache:
    """Decoded images (and per-image features, for matchers that have ``extract``), least recently used."""

    def __init__(self, image_dir: Path, matcher: Matcher, size: int) -> None:
        self.image_dir, self.matcher, self.size = image_dir, matcher, size
        self.items: OrderedDict[str, object] = OrderedDict()

    def get(self, name: str) -> object:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        image = read_image(self.image_dir / name)
        item = self.matcher.extract(image) if hasattr(self.matcher, "extract") else image
        self.items[name] = item
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return item


def _open_partial(partial: Path, signature: str) -> h5py.File:
    """Open the partial file for appending, starting afresh if it is unreadable or from other settings."""
    if partial.exists():
        try:
            fh = h5py.File(partial, "a")
            if fh.attrs.get("signature") == signature:
                return fh
            fh.close()
            logger.info("%s was made with other matcher settings; starting it again", partial)
        except OSError:
            logger.warning("%s is unreadable (interrupted write?); starting it again", partial)
        partial.unlink()
    fh = h5py.File(partial, "w")
    fh.attrs["signature"] = signature
    return fh


def pair_done(fh: h5py.File, a: str, b: str) -> bool:
    """True when the pair group exists and was completely written."""
    return a in fh and b in fh[a] and bool(fh[a][b].attrs.get("complete", False))


def match_pairs(
    matcher: Matcher, image_dir: Path, pairs: list[Pair], out_path: Path, cache_size: int = 64
) -> dict[str, int]:
    """Match ``pairs`` of images in ``image_dir`` into ``out_path``; return counts (matched, failed, resumed)."""
    signature = json.dumps(matcher.signature(), sort_keys=True, default=str)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if out_path.exists():
        with h5py.File(out_path, "r") as fh:
            if fh.attrs.get("signature") == signature and all(pair_done(fh, a, b) for a, b in pairs):
                return {"matched": 0, "failed": 0, "resumed": len(pairs)}
        os.replace(out_path, out_path.with_name(out_path.name + ".partial"))  # extend it with new pairs
    partial = out_path.with_name(out_path.name + ".partial")
    fh = _open_partial(partial, signature)
    counts = {"matched": 0, "failed": 0, "resumed": 0}
    cache = _ImageCache(image_dir, matcher, cache_size)
    try:
        todo = [p for p in pairs if not pair_done(fh, *p)]
        counts["resumed"] = len(pairs) - len(todo)
        if counts["resumed"]:
            logger.info("resuming: %d of %d pairs already matched", counts["resumed"], len(pairs))
        for a, b in tqdm(todo, desc="match", unit="pair", leave=False):
            try:
                ia, ib = cache.get(a), cache.get(b)
            except ImageError as exc:
                logger.error("skipping pair %s %s: %s", a, b, exc)
                counts["failed"] += 1
                continue
            out = matcher.match_features(ia, ib) if hasattr(matcher, "match_features") else matcher.match(ia, ib)
            group = fh.require_group(a)
            if b in group:
                del group[b]
            g = group.create_group(b)
            for key in ("keypoints0", "keypoints1", "confidence"):
                g.create_dataset(key, data=np.asarray(out[key], dtype=np.float32))
            g.attrs["complete"] = True
            fh.flush()
            counts["matched"] += 1
    finally:
        fh.close()
    os.replace(partial, out_path)
    return counts


def read_all_matches(path: Path, pairs: list[Pair]) -> dict[Pair, dict[str, np.ndarray]]:
    """Read the matches of ``pairs`` (empty arrays for a pair that is absent), opening the file once."""
    empty = {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32), "confidence": np.zeros(0, np.float32)}
    out = {}
    with h5py.File(path, "r") as fh:
        for a, b in pairs:
            if pair_done(fh, a, b):
                g = fh[a][b]
                out[(a, b)] = {k: g[k][()] for k in ("keypoints0", "keypoints1", "confidence")}
            else:
                out[(a, b)] = empty
    return out
