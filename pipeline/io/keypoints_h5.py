"""``keypoints.h5``: merged keypoints per image and index matches per pair (the keypoints stage's output).

``/keypoints/<name>`` float32 (N, 2) and ``/scores/<name>`` float32 (N,) per image;
``/matches/<name0>/<name1>`` uint32 (M, 2) keypoint indices and ``/match_scores/<name0>/<name1>``
float32 (M,) per pair. The attribute ``cell_px`` records the merge grid ("exact" for detector-based
matchers).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.atomic import h5_atomic
from pipeline.io.h5 import read_h5
from pipeline.io.pairs_file import Pair


def write_keypoints_file(
    path: Path, cell_px: float | None, keypoints: dict[str, np.ndarray], scores: dict[str, np.ndarray],
    matches: dict[Pair, np.ndarray], match_scores: dict[Pair, np.ndarray],
) -> None:
    """Write ``keypoints.h5`` atomically."""
    with h5_atomic(path) as fh:
        fh.attrs["cell_px"] = "exact" if cell_px is None else cell_px
        for name in sorted(keypoints):
            fh.create_dataset(f"keypoints/{name}", data=keypoints[name])
            fh.create_dataset(f"scores/{name}", data=scores[name])
        for (a, b), idx in matches.items():
            fh.create_dataset(f"matches/{a}/{b}", data=idx)
            fh.create_dataset(f"match_scores/{a}/{b}", data=match_scores[(a, b)])


def read_keypoints(path: Path) -> dict[str, np.ndarray]:
    """All merged keypoints, by image name."""
    with read_h5(path) as fh:
        if "keypoints" not in fh:
            return {}
        return {name: fh["keypoints"][name][()] for name in fh["keypoints"]}


def read_scores(path: Path) -> dict[str, np.ndarray]:
    """Each merged keypoint's score (its best match's confidence), by image name."""
    with read_h5(path) as fh:
        if "scores" not in fh:
            return {}
        return {name: fh["scores"][name][()] for name in fh["scores"]}


def read_merged_matches(path: Path, pairs: list[Pair], with_scores: bool = False) -> Any:
    """Merged matches (uint32 (M, 2) keypoint indices) of the ``pairs`` present in ``keypoints.h5``; with
    ``with_scores``, also their confidences (float32 (M,)), as a second dict."""
    with read_h5(path) as fh:
        if "matches" not in fh:
            return ({}, {}) if with_scores else {}
        group = fh["matches"]
        found = [(a, b) for a, b in pairs if a in group and b in group[a]]
        matches = {(a, b): group[a][b][()] for a, b in found}
        if not with_scores:
            return matches
        return matches, {(a, b): fh["match_scores"][a][b][()] for a, b in found}
