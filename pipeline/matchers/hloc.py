"""Keypoints and matches made by another tool, read from hloc's files (``matcher.name: hloc``).

``matcher.hloc.features`` and ``matcher.hloc.matches`` name a ``features.h5`` and a ``matches.h5`` in
hloc's layout (:mod:`pipeline.io.hloc_h5`; hloc, deep-image-matching and ``python -m pipeline export
hloc`` write them). The matching stage then reads each pair's matches by image name instead of
matching images, and the stages after it run as for any matcher: the detections of one image are
shared by all its pairs, so they are merged exactly (no grid). Use ``pairs.strategies: [file]`` with
the tool's ``pairs.txt`` to reconstruct exactly the pairs it matched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import ConfigError, defaults
from pipeline.io.digest import file_sha1
from pipeline.io.hloc_h5 import read_features, read_pair_matches

default_conf: dict[str, Any] = defaults("matcher.hloc")


class HlocMatcher:
    """Matches by image name from hloc's ``features.h5`` / ``matches.h5``; reads no image."""

    name = "hloc"
    shares_keypoints = True  # one detection set per image, as the tool wrote it
    rotation_invariant = True  # nothing is matched here: no image needs turning upright

    def __init__(self, **conf: Any) -> None:
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"unknown hloc options {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = {**default_conf, **conf}
        for key in ("features", "matches"):
            path = self.conf[key]
            if not path or not Path(str(path)).is_file():
                raise ConfigError(f"matcher.hloc.{key}={path!r}: needs hloc's {key}.h5 (matcher.name=hloc reads the "
                                  "keypoints and matches another tool made)")
        self.features, self.matches = Path(str(self.conf["features"])), Path(str(self.conf["matches"]))
        self._digests = {key: file_sha1(getattr(self, key)) for key in ("features", "matches")}
        self._keypoints: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._read: set[str] = set()  # the names looked up in features.h5

    def signature(self) -> dict:
        """The two files' contents (the cache key of the matches file)."""
        return {"name": self.name, **{f"{k}_sha1": v for k, v in self._digests.items()}}

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Not available: this matcher reads matches by image name (:meth:`match_names`)."""
        raise TypeError("matcher hloc matches by image name (match_names), not from pixels")

    def match_names(self, a: str, b: str) -> dict[str, np.ndarray]:
        """The stored matches of images ``a`` and ``b`` (none when the pair is not in the file), keypoints in
        the images' pixels, confidence the stored matching scores."""
        unread = [name for name in (a, b) if name not in self._read]
        if unread:  # once per image, found or not
            self._keypoints.update(read_features(self.features, unread))
            self._read.update(unread)
        sizes = {n: len(self._keypoints[n][0]) for n in (a, b) if n in self._keypoints}
        pairs = read_pair_matches(self.matches, [(a, b)], sizes)
        if (a, b) not in pairs or a not in self._keypoints or b not in self._keypoints:
            return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
                    "confidence": np.zeros(0, np.float32)}
        idx, scores = pairs[(a, b)]
        return {"keypoints0": self._keypoints[a][0][idx[:, 0]], "keypoints1": self._keypoints[b][0][idx[:, 1]],
                "confidence": scores.astype(np.float32)}
