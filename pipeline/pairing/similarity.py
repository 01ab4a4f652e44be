"""Pairs from image similarities: top-k per image, thresholds, and (optionally) a connected pair graph.

The similarities come in blocks of ``BLOCK`` rows (of a matrix given, or computed from global descriptors as
needed), so a scene of N images needs ``BLOCK x N`` numbers at a time, never the N x N matrix, and gives at most
``max(top_k + max_extra, min_pairs_per_image)`` pairs per image plus at most N - 1 to join the components.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from pipeline.io.pairs_file import Pair, normalise_pairs
from pipeline.sfm.disjoint_sets import DisjointSets

BLOCK = 1024  # rows of similarities held at a time
Rows = Callable[[int, int], np.ndarray]  # rows i0:i1 of the (N, N) similarity matrix


def _masked(rows: Rows, i0: int, i1: int) -> np.ndarray:
    """Rows i0:i1 as float64, each image's similarity to itself -inf."""
    block = np.asarray(rows(i0, i1), np.float64).copy()
    block[np.arange(i1 - i0), np.arange(i0, i1)] = -np.inf
    return block


def _ranked(rows: Rows, n: int, keep: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Per block: its first row, each row's ``keep`` most similar others (ties: lower index first), their values."""
    for i0 in range(0, n, BLOCK):
        i1 = min(n, i0 + BLOCK)
        block = _masked(rows, i0, i1)
        order = np.argsort(-block, axis=1, kind="stable")[:, :keep]
        yield i0, order, np.take_along_axis(block, order, axis=1)


def connect_components(rows: Rows, n: int, edges: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """Edges ``(i, j)``, i < j, to add so the graph is connected: the maximum spanning forest joining the
    components of ``edges`` (most similar cross-component pair first, ties by index: Boruvka's rounds, each
    component taking its best outgoing pair, with the similarities read in blocks of rows)."""
    sets = DisjointSets(range(n))
    for i, j in edges:
        sets.union(i, j)
    added: set[tuple[int, int]] = set()
    while True:
        component = np.array([sets.find(i) for i in range(n)])
        if len(np.unique(component)) <= 1:
            return added
        best: dict[int, tuple[float, int, int]] = {}  # component -> (-similarity, i, j) of its best outgoing pair
        for i0 in range(0, n, BLOCK):
            i1 = min(n, i0 + BLOCK)
            block = _masked(rows, i0, i1)
            block[component[i0:i1, None] == component[None, :]] = -np.inf
            js = block.argmax(axis=1)  # the first maximum: the lowest index
            for r, j in enumerate(js.tolist()):
                value = block[r, j]
                if value == -np.inf:
                    continue
                i = i0 + r
                key = (-float(value), min(i, j), max(i, j))
                c = int(component[i])
                if c not in best or key < best[c]:
                    best[c] = key
        if not best:  # no similarity joins what is left (cannot happen with finite similarities)
            return added
        for _, i, j in sorted(best.values()):
            if sets.union(i, j):
                added.add((i, j))


def pairs_from_rows(
    names: list[str], rows: Rows, top_k: int, min_similarity: float = -np.inf, max_extra: int = 0,
    min_pairs_per_image: int = 0, connect: bool = True,
) -> list[Pair]:
    """Pairs from the (N, N) similarity given by blocks of rows (see :func:`pairs_from_similarity`)."""
    n = len(names)
    keep = max(0, min(n - 1, max(top_k + max_extra, min_pairs_per_image)))
    edges: set[tuple[int, int]] = set()
    for i0, order, values in _ranked(rows, n, keep):
        for r in range(len(order)):
            i = i0 + r
            above = int((values[r] >= min_similarity).sum())  # the ranking is descending: a prefix is above
            chosen = set(order[r, : min(above, top_k + max_extra)].tolist()) | set(order[r, :min_pairs_per_image].tolist())
            edges |= {(min(i, j), max(i, j)) for j in chosen}
    if connect:
        edges |= connect_components(rows, n, edges)
    return normalise_pairs([(names[i], names[j]) for i, j in edges])


def pairs_from_similarity(
    names: list[str], sim: np.ndarray, top_k: int, min_similarity: float = -np.inf, max_extra: int = 0,
    min_pairs_per_image: int = 0, connect: bool = True,
) -> list[Pair]:
    """Pairs from an (N, N) image similarity: per image its ``top_k`` most similar partners at or above
    ``min_similarity``, up to ``max_extra`` more above it, at least ``min_pairs_per_image``; then, with
    ``connect``, components joined by their most similar pair (off for folders mixing several scenes)."""
    n = len(names)
    if sim.shape != (n, n):
        raise ValueError(f"similarity matrix has shape {sim.shape}, expected ({n}, {n})")
    return pairs_from_rows(names, lambda i0, i1: sim[i0:i1], top_k, min_similarity, max_extra, min_pairs_per_image,
                           connect)


def pairs_from_descriptors(
    names: list[str], descriptors: np.ndarray, top_k: int, min_similarity: float = -np.inf, max_extra: int = 0,
    min_pairs_per_image: int = 0, connect: bool = True,
) -> list[Pair]:
    """:func:`pairs_from_similarity` of the cosine similarities of L2-normalised global ``descriptors`` (N, D),
    computed a block of rows at a time."""
    if len(descriptors) != len(names):
        raise ValueError(f"{len(descriptors)} descriptors for {len(names)} images")
    return pairs_from_rows(names, lambda i0, i1: descriptors[i0:i1] @ descriptors.T, top_k, min_similarity, max_extra,
                           min_pairs_per_image, connect)
