"""``verified.h5``: the geometrically verified pairs (the verification stage's output).

Per kept pair, ``/<name0>/<name1>/F`` (3x3, original-image pixels, pixel centres at integers) and
``inliers`` (uint32 (K, 2) indices into the merged keypoints of ``keypoints.h5``), attribute
``num_matches`` (matches before verification). Pairs with too few inliers are not stored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io.atomic import h5_atomic
from pipeline.io.h5 import read_h5
from pipeline.io.pairs_file import Pair

Verified = dict[Pair, tuple[np.ndarray, np.ndarray]]


def write_verified(path: Path, verified: Verified, num_matches: dict[Pair, int]) -> None:
    """Write ``verified.h5`` atomically."""
    with h5_atomic(path) as fh:
        for (a, b), (F, inliers) in verified.items():
            g = fh.require_group(a).create_group(b)
            g.create_dataset("F", data=F)
            g.create_dataset("inliers", data=inliers.astype(np.uint32))
            g.attrs["num_matches"] = num_matches[(a, b)]


def read_verified(path: Path) -> Verified:
    """All verified pairs: {(name0, name1): (F, inlier index pairs)}."""
    out = {}
    with read_h5(path) as fh:
        for a in sorted(fh):
            for b in sorted(fh[a]):
                out[(a, b)] = (fh[a][b]["F"][()], fh[a][b]["inliers"][()])
    return out


def read_inlier_counts(path: Path) -> dict[Pair, int]:
    """Inlier count of every verified pair: the weighted edges of the verified graph."""
    with read_h5(path) as fh:
        return {(a, b): len(fh[a][b]["inliers"]) for a in sorted(fh) for b in sorted(fh[a])}
