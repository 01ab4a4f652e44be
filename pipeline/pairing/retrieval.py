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

from pipeline.infra.progress import progress
from pipeline.io.images import read_image
from pipeline.io.pairs_file import Pair
from pipeline.matchers.sift import SiftMatcher
from pipeline.pairing.similarity import BLOCK, pairs_from_descriptors

logger = logging.getLogger(__name__)

KMEANS_ITERS = 20
KMEANS_SAMPLES = 20000  # descriptors sampled (evenly over the images) to learn the vocabulary
VOCABULARY_IMAGES = 200  # images those descriptors come from, at most (spread evenly over a larger scene)
SEED = 0


def local_descriptors_at(paths: list[Path], max_size: int, max_keypoints: int) -> list[np.ndarray]:
    """RootSIFT descriptors (float32 (n, 128), unit L2 norm) of the image files ``paths``, at ``max_size``."""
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
    found = vlad_descriptors(database, conf)
    if found is None:
        return [list(range(min(k, len(database)))) for _ in queries]
    db, centres = found
    query = np.stack([vlad(d, centres) for d in local_descriptors_at(queries, size, count)])
    sim = query @ db.T
    return [list(np.argsort(-row, kind="stable")[:k]) for row in sim]


def vlad_descriptors(paths: list[Path], conf: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """VLAD descriptors (N, k * 128) of the image files ``paths`` and the vocabulary learned on them (``conf``:
    ``pairs.retrieval``); None when the images sampled for the vocabulary have no feature at all.

    The local descriptors of at most ``VOCABULARY_IMAGES`` images are held at once (those the vocabulary is learned
    on, :func:`vocabulary_images`); every other image's are pooled into its VLAD vector as soon as they are
    extracted, so memory does not grow with the number of images.
    """
    size, count = int(conf["max_size"]), int(conf["max_keypoints"])
    sample = vocabulary_images(len(paths))
    local = dict(zip(sample, local_descriptors_at([paths[i] for i in sample], size, count)))
    centres = vocabulary([local[i] for i in sample], int(conf["vocabulary_size"]))
    if centres is None:
        return None
    out = np.zeros((len(paths), centres.size), np.float32)
    for i, path in enumerate(progress(paths, desc="retrieval", unit="image") if len(paths) > len(sample) else paths):
        desc = local.pop(i) if i in local else local_descriptors_at([path], size, count)[0]
        if len(desc) == 0:
            logger.warning("%s: no SIFT features for retrieval; its descriptor is zero (similarity 0 to every image)", path)
        out[i] = vlad(desc, centres)
    return out, centres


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


def vocabulary_images(n: int) -> list[int]:
    """Indices of the images whose descriptors learn the vocabulary: all of them up to ``VOCABULARY_IMAGES``, else
    that many spread evenly over the scene (so memory does not grow with the scene)."""
    if n <= VOCABULARY_IMAGES:
        return list(range(n))
    return sorted({int(i) for i in np.linspace(0, n - 1, VOCABULARY_IMAGES).round()})


def global_descriptors(image_dir: Path, names: list[str], conf: dict) -> np.ndarray:
    """VLAD descriptor (N, k * 128) of every image, vocabulary learned on these images, after query expansion
    (``conf``: ``pairs.retrieval``; :func:`vlad_descriptors`)."""
    found = vlad_descriptors([Path(image_dir) / name for name in names], conf)
    if found is None:
        sampled = len(vocabulary_images(len(names)))
        what = f"any of the {len(names)} images" if sampled == len(names) else f"the {sampled} images sampled"
        raise ValueError(f"{image_dir}: no SIFT features in {what}; cannot build a vocabulary")
    return query_expansion(found[0], int(conf["query_expansion"]))


def query_expansion(descriptors: np.ndarray, n: int) -> np.ndarray:
    """Average query expansion: each L2-normalised descriptor plus its ``n`` most similar others, re-normalised.

    ``n`` is capped at a quarter of the other images, so small scenes are not smoothed into identical vectors. The
    similarities are computed ``BLOCK`` rows at a time.
    """
    n = min(n, (len(descriptors) - 1) // 4)
    if n <= 0:
        return descriptors
    expanded = np.zeros_like(descriptors)
    for i0 in range(0, len(descriptors), BLOCK):
        i1 = min(len(descriptors), i0 + BLOCK)
        sim = descriptors[i0:i1] @ descriptors.T
        sim[np.arange(i1 - i0), np.arange(i0, i1)] = np.inf  # the image itself comes first
        order = np.argsort(-sim, axis=1, kind="stable")[:, : n + 1]
        expanded[i0:i1] = descriptors[order].sum(axis=1)
    return expanded / (np.linalg.norm(expanded, axis=1, keepdims=True) + 1e-12)


def retrieval_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs by global VLAD similarity (``conf``: ``pairs.retrieval``), every image with partners, connected
    when ``conf["connect"]``."""
    descriptors = global_descriptors(image_dir, names, conf)
    return pairs_from_descriptors(
        names, descriptors, top_k=int(conf["top_k"]), min_similarity=float(conf["min_similarity"]),
        max_extra=int(conf["max_extra"]), min_pairs_per_image=int(conf["min_pairs_per_image"]),
        connect=bool(conf["connect"]),
    )
