"""Pairs from an image-similarity matrix: top-k per image, thresholds, and (optionally) a connected pair graph."""

from __future__ import annotations

import numpy as np

from pipeline.io.pairs_file import Pair, normalise_pairs


def _find(parent: list[int], i: int) -> int:
    """Root of ``i`` in a union-find forest (with path halving)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def connect_components(sim: np.ndarray, edges: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """Edges ``(i, j)``, i < j, to add so the graph is connected: repeatedly the most similar cross-component pair."""
    n = len(sim)
    parent = list(range(n))
    components = n
    for i, j in edges:
        ri, rj = _find(parent, i), _find(parent, j)
        if ri != rj:
            parent[ri], components = rj, components - 1
    added: set[tuple[int, int]] = set()
    if components <= 1:
        return added
    iu, ju = np.triu_indices(n, 1)
    for k in np.lexsort((ju, iu, -sim[iu, ju])):  # most similar first; ties by index
        i, j = int(iu[k]), int(ju[k])
        ri, rj = _find(parent, i), _find(parent, j)
        if ri != rj:
            parent[ri], components = rj, components - 1
            added.add((i, j))
            if components == 1:
                break
    return added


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
    masked = sim.astype(np.float64).copy()
    np.fill_diagonal(masked, -np.inf)
    order = np.argsort(-masked, axis=1, kind="stable")[:, : n - 1]  # ties -> lower index
    edges: set[tuple[int, int]] = set()
    for i in range(n):
        ranked = order[i]
        above = ranked[masked[i, ranked] >= min_similarity]
        chosen = set(above[:top_k].tolist()) | set(above[top_k : top_k + max_extra].tolist())
        chosen |= set(ranked[:min_pairs_per_image].tolist())
        edges |= {(min(i, j), max(i, j)) for j in chosen}
    if connect:
        edges |= connect_components(masked, edges)
    return normalise_pairs([(names[i], names[j]) for i, j in edges])
