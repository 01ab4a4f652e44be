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

import h5py
import numpy as np

from pipeline.infra.failures import InputError, shorten
from pipeline.io.atomic import h5_atomic
from pipeline.io.h5 import read_h5
from pipeline.io.pairs_file import Pair


class HlocFileError(InputError):
    """A features.h5 / matches.h5 entry that cannot be used (shape, index range, non-finite values); the
    message names the file and the image or pair."""


def names_to_pair(name0: str, name1: str) -> str:
    """The group of a pair in ``matches.h5`` (hloc's naming)."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_features(path: Path, keypoints: dict[str, np.ndarray], scores: dict[str, np.ndarray],
                   sizes: dict[str, tuple[int, int]], descriptors: dict[str, np.ndarray] | None = None) -> None:
    """Write ``features.h5`` atomically (keypoints and scores per image, its (width, height), and, where given,
    its descriptors as hloc stores them: (dimension, N) float32)."""
    with h5_atomic(path) as fh:
        for name in sorted(keypoints):
            group = fh.require_group(name)
            group.create_dataset("keypoints", data=np.asarray(keypoints[name], np.float32))
            group.create_dataset("scores", data=np.asarray(scores[name], np.float32))
            group.create_dataset("image_size", data=np.asarray(sizes[name], np.int64))
            if descriptors is not None and name in descriptors:
                group.create_dataset("descriptors", data=np.asarray(descriptors[name], np.float32).T)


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
    (scores of 1 when the file has none). HlocFileError for keypoints that are not (N, 2) finite numbers,
    or scores that do not give one finite value per keypoint."""
    out = {}
    with read_h5(path) as fh:
        for name in names:
            if name in fh and isinstance(fh[name], h5py.Group) and "keypoints" in fh[name]:
                where = f"{path}: image {shorten(repr(name))}"
                raw = np.asarray(fh[name]["keypoints"][()])
                if raw.ndim != 2 or raw.shape[1] < 2 or not np.issubdtype(raw.dtype, np.number):
                    raise HlocFileError(f"{where}: keypoints of shape {raw.shape} ({raw.dtype}); expected (N, 2) numbers")
                kp = np.ascontiguousarray(raw[:, :2], np.float32)
                if not np.isfinite(kp).all():
                    raise HlocFileError(f"{where}: {int((~np.isfinite(kp)).any(axis=1).sum())} keypoint(s) are nan or inf")
                sc = np.asarray(fh[name]["scores"][()], np.float32).reshape(-1) if "scores" in fh[name] else np.ones(len(kp), np.float32)
                if len(sc) != len(kp) or not np.isfinite(sc).all():
                    raise HlocFileError(f"{where}: {len(sc)} scores for {len(kp)} keypoints, or some are nan or inf")
                out[name] = (kp, sc)
    return out


def read_pair_matches(path: Path, pairs: list[Pair], sizes: dict[str, int] | None = None
                      ) -> dict[Pair, tuple[np.ndarray, np.ndarray]]:
    """Index pairs (int64 (M, 2): image 0's keypoint, image 1's) and scores of each pair found in ``matches.h5``.

    ``sizes`` (image name -> number of keypoints) checks the indices: ``matches0`` must hold one entry per
    keypoint of the pair's first image, each -1 or an index of the second image's keypoints.
    HlocFileError names the file and the pair otherwise (and for
    non-finite scores, or entries that are not 1-D integer arrays).
    """
    out = {}
    with read_h5(path) as fh:
        for a, b in pairs:
            forward, backward = names_to_pair(a, b), names_to_pair(b, a)
            key = forward if forward in fh else backward if backward in fh else None
            if key is None or not isinstance(fh[key], h5py.Group) or "matches0" not in fh[key]:
                continue
            first, second = (a, b) if key == forward else (b, a)
            where = f"{path}: pair {shorten(repr(first))} {shorten(repr(second))}"
            raw = np.asarray(fh[key]["matches0"][()])
            if raw.ndim != 1 or not np.issubdtype(raw.dtype, np.integer):
                raise HlocFileError(f"{where}: matches0 of shape {raw.shape} ({raw.dtype}); expected (N,) integers")
            m0 = raw.astype(np.int64)
            s0 = (np.asarray(fh[key]["matching_scores0"][()], np.float32).reshape(-1) if "matching_scores0" in fh[key]
                  else np.ones(len(m0), np.float32))
            if len(s0) != len(m0) or not np.isfinite(s0).all():
                raise HlocFileError(f"{where}: {len(s0)} matching scores for {len(m0)} entries of matches0, or some "
                                    "are nan or inf")
            if sizes is not None and first in sizes and second in sizes:
                if len(m0) != sizes[first]:
                    raise HlocFileError(f"{where}: matches0 has {len(m0)} entries for the {sizes[first]} keypoints of "
                                        f"{shorten(repr(first))}")
                bad = (m0 < -1) | (m0 >= sizes[second])
                if bad.any():
                    raise HlocFileError(f"{where}: match index {int(m0[bad][0])} is out of range for the "
                                        f"{sizes[second]} keypoints of {shorten(repr(second))}")
            i = np.flatnonzero(m0 >= 0)
            idx = np.stack([i, m0[i]], axis=1)
            out[(a, b)] = (idx if key == forward else idx[:, ::-1].copy(), s0[i])
    return out
