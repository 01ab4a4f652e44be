"""Global image descriptors for pair retrieval: VLAD over RootSIFT with a vocabulary learned on the scene.

No downloaded weights: each image's RootSIFT descriptors (at low resolution) are pooled into a
VLAD vector against a k-means vocabulary learned on the scene's own descriptors (seeded k-means++
and a fixed number of Lloyd iterations, so the result is deterministic). VLAD is intra-normalised
(per cluster), power-normalised (signed square root) and L2-normalised, so the cosine similarity
of two images is the dot product of their vectors; average query expansion then adds each image's
nearest neighbours' vectors to its own, which helps rings of views that share one background.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.io.images import read_image
from pipeline.io.pairs_file import Pair
from pipeline.matchers.sift import SiftMatcher
from pipeline.pairing.similarity import pairs_from_similarity

logger = logging.getLogger(__name__)

KMEANS_ITERS = 20
KMEANS_SAMPLES = 20000  # descriptors sampled (evenly over the images) to learn the vocabulary
SEED = 0


def local_descriptors(image_dir: Path, names: list[str], max_size: int, max_keypoints: int) -> list[np.ndarray]:
    """RootSIFT descriptors (float32 (n, 128), unit L2 norm) of every image, at ``max_size``."""
    return local_descriptors_at([Path(image_dir) / name for name in names], max_size, max_keypoints)


def local_descriptors_at(paths: list[Path], max_size: int, max_keypoints: int) -> list[np.ndarray]:
    """:func:`local_descriptors` of the image files ``paths``."""
    sift = SiftMatcher(max_size=max_size, max_keypoints=max_keypoints, root_sift=True)
    out = []
    for path in paths:
        desc = sift.extract(read_image(path)).descriptors
        out.append(desc / (np.linalg.norm(desc, axis=1, keepdims=True) + 1e-12))
    return out


def nearest_images(database: list[Path], queries: list[Path], conf: dict, k: int) -> list[list[int]]:
    """For each query image, the indices of the ``k`` database images most similar to it by VLAD (vocabulary
    learned on the database images; ``conf``: ``pairs.retrieval``), most similar first."""
    size, count = int(conf["max_size"]), int(conf["max_keypoints"])
    local = local_descriptors_at(database, size, count)
    centres = vocabulary(local, int(conf["vocabulary_size"]))
    if centres is None:
        return [list(range(min(k, len(database)))) for _ in queries]
    db = np.stack([vlad(d, centres) for d in local])
    query = np.stack([vlad(d, centres) for d in local_descriptors_at(queries, size, count)])
    sim = query @ db.T
    return [list(np.argsort(-row, kind="stable")[:k]) for row in sim]


def _sq_distances(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Squared L2 distances (n, k) between rows of ``x`` and ``centres``."""
    d = (x * x).sum(1)[:, None] - 2.0 * x @ centres.T + (centres * centres).sum(1)[None, :]
    return np.maximum(d, 0.0)


def kmeans(x: np.ndarray, k: int, iters: int = 20, seed: int = 0) -> np.ndarray:
    """Deterministic k-means (k-means++ seeding from ``seed``, ``iters`` Lloyd steps); return (k, d) centres.

    Empty clusters are re-seeded with the point farthest from its centre.
    """
    if len(x) < k:
        raise ValueError(f"k-means needs at least k={k} points, got {len(x)}")
    x = x.astype(np.float32)
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    closest = _sq_distances(x, np.array(centres))[:, 0]
    for _ in range(1, k):
        weights = closest.astype(np.float64)
        total = weights.sum()
        idx = int(rng.choice(len(x), p=weights / total)) if total > 0 else int(rng.integers(len(x)))
        centres.append(x[idx])
        closest = np.minimum(closest, _sq_distances(x, x[idx : idx + 1])[:, 0])
    c = np.array(centres)
    for _ in range(iters):
        d = _sq_distances(x, c)
        assign = d.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = np.eye(k, dtype=np.float32)[assign].T @ x
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            far = np.argsort(-d[np.arange(len(x)), assign], kind="stable")[: len(empty)]
            sums[empty], counts[empty] = x[far], 1
        c = sums / counts[:, None]
    return c


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Intra-, power- and L2-normalised VLAD (k * d,) of one image's descriptors (zeros when it has none)."""
    k, dim = centres.shape
    out = np.zeros((k, dim), np.float64)
    if len(descriptors):
        assign = _sq_distances(descriptors.astype(np.float64), centres.astype(np.float64)).argmin(1)
        out = np.eye(k)[assign].T @ (descriptors - centres[assign]).astype(np.float64)
    out /= np.linalg.norm(out, axis=1, keepdims=True) + 1e-12
    out = np.sign(out) * np.sqrt(np.abs(out))
    flat = out.ravel()
    return (flat / (np.linalg.norm(flat) + 1e-12)).astype(np.float32)


def vocabulary(local: list[np.ndarray], size: int) -> np.ndarray | None:
    """The VLAD vocabulary (k-means centres, at most ``size``) of a seeded sample of ``KMEANS_SAMPLES`` descriptors
    taken evenly over the images; None when there is no descriptor at all."""
    per_image = max(1, KMEANS_SAMPLES // max(1, len(local)))
    rng = np.random.default_rng(SEED)
    sample = np.concatenate(
        [d[np.sort(rng.choice(len(d), per_image, replace=False))] if len(d) > per_image else d for d in local]
    )
    k = min(int(size), len(sample))
    return kmeans(sample, k, KMEANS_ITERS, SEED) if k >= 1 else None


def global_descriptors(image_dir: Path, names: list[str], conf: dict) -> np.ndarray:
    """VLAD descriptor (N, k * 128) of every image, vocabulary learned on these images (``conf``: ``pairs.retrieval``)."""
    local = local_descriptors(Path(image_dir), names, int(conf["max_size"]), int(conf["max_keypoints"]))
    for name, desc in zip(names, local):
        if len(desc) == 0:
            logger.warning("%s: no SIFT features for retrieval; its descriptor is zero (similarity 0 to every image)",
                           Path(image_dir) / name)
    centres = vocabulary(local, int(conf["vocabulary_size"]))
    if centres is None:
        raise ValueError(f"{image_dir}: no SIFT features in any of the {len(names)} images; cannot build a vocabulary")
    return query_expansion(np.stack([vlad(d, centres) for d in local]), int(conf["query_expansion"]))


def query_expansion(descriptors: np.ndarray, n: int) -> np.ndarray:
    """Average query expansion: each L2-normalised descriptor plus its ``n`` most similar others, re-normalised.

    ``n`` is capped at a quarter of the other images, so small scenes are not smoothed into identical vectors.
    """
    n = min(n, (len(descriptors) - 1) // 4)
    if n <= 0:
        return descriptors
    sim = descriptors @ descriptors.T
    np.fill_diagonal(sim, np.inf)  # the image itself comes first
    order = np.argsort(-sim, axis=1, kind="stable")[:, : n + 1]
    expanded = descriptors[order].sum(axis=1)
    return expanded / (np.linalg.norm(expanded, axis=1, keepdims=True) + 1e-12)


def retrieval_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs by global VLAD similarity (``conf``: ``pairs.retrieval``), every image with partners, connected
    when ``conf["connect"]``."""
    descriptors = global_descriptors(image_dir, names, conf)
    return pairs_from_similarity(
        names, descriptors @ descriptors.T, top_k=int(conf["top_k"]), min_similarity=float(conf["min_similarity"]),
        max_extra=int(conf["max_extra"]), min_pairs_per_image=int(conf["min_pairs_per_image"]),
        connect=bool(conf["connect"]),
    )
