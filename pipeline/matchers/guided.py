"""Guided matching: descriptors matched again among the keypoints a fundamental matrix allows.

After a first, unguided matching and a MAGSAC fundamental matrix F, each keypoint of image 0 looks for its
match only among the keypoints of image 1 within ``max_px`` of its epipolar line (and that keypoint's line in
image 0 passes within ``max_px`` of it), with the ratio test against the second best of those candidates and,
optionally, the mutual check. Fewer competitors pass the ratio test of a correct match that repetitive or
faint texture made ambiguous over the whole image (COLMAP's ``guided_matching``).
"""

from __future__ import annotations

import numpy as np

BLOCK = 1024  # rows of image 0 per block: the (BLOCK, N1) distance and similarity blocks bound the memory


def epipolar_distances(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d1, d0), each (len(x0), len(x1)): the distance of every x1 to the epipolar line of every x0 in image 1,
    and of every x0 to the line of every x1 in image 0 (pixels)."""
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    lines1 = h0 @ F.T  # l1 = F x0
    lines0 = h1 @ F  # l0 = F^T x1
    algebraic = lines1 @ h1.T  # x1^T F x0, the same for both directions
    d1 = np.abs(algebraic) / np.maximum(np.linalg.norm(lines1[:, :2], axis=1, keepdims=True), 1e-12)
    d0 = np.abs(algebraic) / np.maximum(np.linalg.norm(lines0[:, :2], axis=1), 1e-12)[None, :]
    return d1, d0


def guided_matches(desc0: np.ndarray, desc1: np.ndarray, x0: np.ndarray, x1: np.ndarray, F: np.ndarray, max_px: float,
                   ratio: float, mutual: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (i0, i1) and confidences (``1 - distance ratio``, 1 where a keypoint had a single candidate) of
    the guided matches of unit-normalised descriptors at keypoints ``x0`` / ``x1`` (see the module docstring);
    sorted by i0."""
    n0, n1 = len(desc0), len(desc1)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    if n0 == 0 or n1 == 0:
        return empty
    best1 = np.full(n0, -1, np.int64)
    best_sim = np.full(n0, -np.inf, np.float32)
    second_sim = np.full(n0, -np.inf, np.float32)
    column_best = np.full(n1, -np.inf, np.float32)  # for the mutual check: each image-1 keypoint's best allowed row
    column_arg = np.full(n1, -1, np.int64)
    d1t = np.ascontiguousarray(desc1.T, dtype=np.float32)
    for start in range(0, n0, BLOCK):
        stop = min(n0, start + BLOCK)
        d1, d0 = epipolar_distances(F, x0[start:stop].astype(np.float64), x1.astype(np.float64))
        sim = desc0[start:stop].astype(np.float32) @ d1t
        sim[(d1 > max_px) | (d0 > max_px)] = -np.inf
        top = np.argpartition(-sim, 1, axis=1)[:, :2] if n1 > 1 else np.zeros((stop - start, 1), np.int64)
        rows = np.arange(stop - start)
        first = sim[rows[:, None], top]
        order = np.argsort(-first, axis=1)
        top = np.take_along_axis(top, order, axis=1)
        first = np.take_along_axis(first, order, axis=1)
        best1[start:stop] = top[:, 0]
        best_sim[start:stop] = first[:, 0]
        if first.shape[1] > 1:
            second_sim[start:stop] = first[:, 1]
        arg = np.argmax(sim, axis=0)
        value = sim[arg, np.arange(n1)]
        better = value > column_best
        column_best[better] = value[better]
        column_arg[better] = arg[better] + start
    found = np.isfinite(best_sim)
    # Ratio of L2 distances between unit vectors, from the similarities: |a - b| = sqrt(2 - 2 a.b).
    dist1 = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * best_sim))
    dist2 = np.where(np.isfinite(second_sim), np.sqrt(np.maximum(0.0, 2.0 - 2.0 * second_sim)), np.inf)
    keep = found & (dist1 < ratio * dist2)
    i0 = np.nonzero(keep)[0]
    i1 = best1[i0]
    if mutual:
        ok = column_arg[i1] == i0
        i0, i1 = i0[ok], i1[ok]
    confidence = np.where(np.isfinite(dist2[i0]), 1.0 - dist1[i0] / np.maximum(dist2[i0], 1e-12), 1.0)
    return i0.astype(np.int64), i1.astype(np.int64), confidence.astype(np.float32)
