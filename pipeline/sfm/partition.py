"""Overlapping parts of a large scene's pair graph, for mapping each part alone (:mod:`pipeline.sfm.partitioned`).

Images are nodes, verified pairs edges weighted by their inlier counts. A set of images larger than ``max_images``
is cut in two by the sign of the Fiedler vector of its normalised graph Laplacian, split at the median so the two
halves are equal (spectral bisection: the cut that severs the least inlier weight for balanced halves, the same
goal as COLMAP's normalised-cut scene clustering); a set that is not connected is first split into its
components, whatever its size (a bisection can leave a half in pieces: the leaves of a hub image). Pieces of fewer
than ``MIN_PART`` images join the piece they share the most inliers with, so that no linked image is left out of
every part (the part may then hold more than ``max_images``). Each final part then takes in the ``overlap``
outside images joined to it by the most inliers, so that neighbouring parts share registered images to be put in
one frame by. Everything is ordered by image index and the eigenvector's sign fixed, so the parts depend on the
graph only. The graph is held as a dense matrix (8 bytes per image pair: 72 MB at 3,000 images).
"""

from __future__ import annotations

import numpy as np

from pipeline.sfm.disjoint_sets import DisjointSets

MIN_PART = 3  # a piece of fewer images joins its best-linked neighbour (a model needs at least three images)


def _components(nodes: np.ndarray, weights: np.ndarray) -> list[np.ndarray]:
    """The connected components of the subgraph on ``nodes`` (dense weights of those nodes), largest first."""
    sets = DisjointSets(range(len(nodes)))
    for i, j in zip(*np.nonzero(np.triu(weights, 1))):
        sets.union(int(i), int(j))
    groups: dict[int, list[int]] = {}
    for i in range(len(nodes)):
        groups.setdefault(sets.find(i), []).append(i)
    return sorted((nodes[np.array(g)] for g in groups.values()), key=lambda g: (-len(g), int(g[0])))


def _bisect(nodes: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two equal halves of a connected node set by its Fiedler vector."""
    degree = weights.sum(axis=1)
    scale = 1.0 / np.sqrt(np.maximum(degree, 1e-12))
    laplacian = np.eye(len(nodes)) - scale[:, None] * weights * scale[None, :]
    _, vectors = np.linalg.eigh(laplacian)
    fiedler = vectors[:, 1] * scale
    if fiedler[0] > 0:  # the sign of an eigenvector is arbitrary: the first node always goes to the first half
        fiedler = -fiedler
    order = np.lexsort((nodes, fiedler))
    half = len(nodes) // 2
    return np.sort(nodes[order[:half]]), np.sort(nodes[order[half:]])


def _split(nodes: np.ndarray, graph: np.ndarray, max_images: int) -> list[np.ndarray]:
    """``nodes`` cut into connected sets of at most ``max_images`` (recursive bisection of each component)."""
    weights = graph[np.ix_(nodes, nodes)]
    components = _components(nodes, weights)
    if len(components) > 1:
        return [part for c in components for part in _split(c, graph, max_images)]
    if len(nodes) <= max_images:
        return [nodes]
    a, b = _bisect(nodes, weights)
    return _split(a, graph, max_images) + _split(b, graph, max_images)


def _absorb_small(pieces: list[np.ndarray], graph: np.ndarray) -> list[np.ndarray]:
    """Each piece of fewer than ``MIN_PART`` images (smallest first) merged into the piece it shares the most inlier
    weight with; one linked to no other piece stays as it is."""
    pieces = [np.sort(p) for p in pieces]
    alone: set[int] = set()  # first node of the small pieces with no link to another piece
    while True:
        small = [k for k, p in enumerate(pieces) if len(p) < MIN_PART and int(p[0]) not in alone]
        if not small:
            return pieces
        k = min(small, key=lambda k: (len(pieces[k]), int(pieces[k][0])))
        pull = graph[pieces[k]].sum(axis=0)
        links = [float(pull[piece].sum()) if q != k else 0.0 for q, piece in enumerate(pieces)]
        best = int(np.argmax(links))
        if links[best] <= 0:
            alone.add(int(pieces[k][0]))
            continue
        pieces[best] = np.sort(np.concatenate([pieces[best], pieces[k]]))
        del pieces[k]


def partition(n_images: int, edges: list[tuple[int, int, float]], max_images: int, overlap: int) -> list[list[int]]:
    """Overlapping parts (lists of image indices, each sorted) of the graph of ``n_images`` nodes and weighted
    ``edges`` (i, j, weight); see the module docstring. Every image with an edge is in at least one part; images
    with no edge are in none."""
    if max_images < 2:
        raise ValueError(f"max_images must be at least 2, got {max_images}")
    graph = np.zeros((n_images, n_images), np.float64)
    for i, j, w in edges:
        if i != j and w > 0:
            graph[i, j] += float(w)
            graph[j, i] += float(w)
    linked = np.flatnonzero(graph.sum(axis=1) > 0)
    parts = _absorb_small(_split(linked, graph, max_images), graph)
    out = []
    for part in parts:
        inside = np.zeros(n_images, bool)
        inside[part] = True
        pull = graph[:, inside].sum(axis=1)
        pull[inside] = 0.0
        candidates = np.flatnonzero(pull > 0)
        chosen = candidates[np.lexsort((candidates, -pull[candidates]))[:overlap]]
        out.append(sorted(int(i) for i in np.concatenate([part, chosen])))
    return out
