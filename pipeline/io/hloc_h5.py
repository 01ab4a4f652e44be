"""hloc's feature and match files (cvg/Hierarchical-Localization), which deep-image-matching and the IMC
baselines share, read and written with h5py alone.

* ``features.h5``: one group per image name (a ``/`` in a name makes nested groups) holding
  ``keypoints`` (float32 (N, 2), pixel centres at integer coordinates, as ours), ``scores`` (float32
  (N,)) and ``image_size`` (int (2,): width, height);
* ``matches.h5``: for a pair, the group ``<name0>/<name1>`` with each name's ``/`` replaced by ``-``
  (hloc's ``names_to_pair``), holding ``matches0`` (int32 (N0,): the index into image 1's keypoints of
  each keypoint of image 0, -1 when it has no match) and ``matching_scores0`` (float32 (N0,)). A pair
  stored the other way round is read swapped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.atomic import h5_atomic
from pipeline.io.h5 import read_h5
from pipeline.io.pairs_file import Pair


def names_to_pair(name0: str, name1: str) -> str:
    """The group of a pair in ``matches.h5`` (hloc's naming)."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_features(path: Path, keypoints: dict[str, np.ndarray], scores: dict[str, np.ndarray],
                   sizes: dict[str, tuple[int, int]]) -> None:
    """Write ``features.h5`` atomically (keypoints and scores per image, its (width, height))."""
    with h5_atomic(path) as fh:
        for name in sorted(keypoints):
            group = fh.require_group(name)
            group.create_dataset("keypoints", data=np.asarray(keypoints[name], np.float32))
            group.create_dataset("scores", data=np.asarray(scores[name], np.float32))
            group.create_dataset("image_size", data=np.asarray(sizes[name], np.int64))


def write_matches(path: Path, matches: dict[Pair, np.ndarray], scores: dict[Pair, np.ndarray],
                  n_keypoints: dict[str, int]) -> None:
    """Write ``matches.h5`` atomically from one-to-one index pairs (M, 2) and their scores, per pair."""
    with h5_atomic(path) as fh:
        for (a, b), idx in sorted(matches.items()):
            matches0 = np.full(n_keypoints[a], -1, np.int32)
            scores0 = np.zeros(n_keypoints[a], np.float32)
            if len(idx):
                matches0[idx[:, 0]] = idx[:, 1]
                scores0[idx[:, 0]] = scores[(a, b)]
            group = fh.require_group(names_to_pair(a, b))
            group.create_dataset("matches0", data=matches0)
            group.create_dataset("matching_scores0", data=scores0)


def read_features(path: Path, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(keypoints float32 (N, 2), scores float32 (N,)) of each of ``names`` present in ``features.h5``
    (scores of 1 when the file has none)."""
    out = {}
    with read_h5(path) as fh:
        for name in names:
            if name in fh and "keypoints" in fh[name]:
                kp = np.asarray(fh[name]["keypoints"][()], np.float32).reshape(-1, 2)
                sc = np.asarray(fh[name]["scores"][()], np.float32) if "scores" in fh[name] else np.ones(len(kp), np.float32)
                out[name] = (kp, sc)
    return out


def read_pair_matches(path: Path, pairs: list[Pair]) -> dict[Pair, tuple[np.ndarray, np.ndarray]]:
    """Index pairs (int64 (M, 2): image 0's keypoint, image 1's) and scores of each pair found in ``matches.h5``."""
    out = {}
    with read_h5(path) as fh:
        for a, b in pairs:
            forward, backward = names_to_pair(a, b), names_to_pair(b, a)
            key = forward if forward in fh else backward if backward in fh else None
            if key is None:
                continue
            m0 = np.asarray(fh[key]["matches0"][()], np.int64)
            s0 = (np.asarray(fh[key]["matching_scores0"][()], np.float32) if "matching_scores0" in fh[key]
                  else np.ones(len(m0), np.float32))
            i = np.flatnonzero(m0 >= 0)
            idx = np.stack([i, m0[i]], axis=1)
            out[(a, b)] = (idx if key == forward else idx[:, ::-1].copy(), s0[i])
    return out
