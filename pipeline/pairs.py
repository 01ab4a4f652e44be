"""Stage 1: choose which image pairs of a scene to match, and write them as a pairs file.

The pairs file has one ``name0 name1`` per line (hloc's format), names sorted within a pair and
pairs sorted, so it is deterministic. Strategies (``pairs.strategies`` in ``configs/default.yaml``)
are combined by union; below ``pairs.exhaustive_below`` images every pair is kept:

* ``exhaustive``: every pair;
* ``retrieval``: top-k most similar images by a global VLAD descriptor (:mod:`pipeline.retrieval`),
  plus a similarity threshold, a minimum number of partners per image and a connected pair graph;
* ``prematch``: pairs with enough MAGSAC inliers from fast low-resolution SIFT (:mod:`pipeline.prematch`);
* ``topics``: top-k per image by TopicFM topic covisibility ``sum_k theta_A[k] * theta_B[k]``
  (skipped with a warning when no TopicFM weights are configured).
"""

from __future__ import annotations

import argparse
import itertools
import logging
from pathlib import Path

import numpy as np

from pipeline.atomic import write_text_atomic

logger = logging.getLogger(__name__)

Pair = tuple[str, str]

STRATEGIES = ("exhaustive", "retrieval", "prematch", "topics")
SELECTION_KEYS = {"top_k", "min_similarity", "max_extra", "min_pairs_per_image"}


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """Every unordered pair of ``names``."""
    return [(a, b) for a, b in itertools.combinations(sorted(names), 2)]


def normalise_pairs(pairs: set[Pair] | list[Pair]) -> list[Pair]:
    """Sort names within each pair, drop self-pairs and duplicates, and sort the list."""
    return sorted({tuple(sorted(p)) for p in pairs if p[0] != p[1]})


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
    min_pairs_per_image: int = 0,
) -> list[Pair]:
    """Pairs from an (N, N) image similarity: per image its ``top_k`` most similar partners at or above
    ``min_similarity``, up to ``max_extra`` more above it, at least ``min_pairs_per_image``; then connected."""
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
    edges |= connect_components(masked, edges)
    return normalise_pairs([(names[i], names[j]) for i, j in edges])


def _section(conf: dict, name: str, known: set[str]) -> dict:
    """The ``pairs.<name>`` section; an unknown key is an error naming it."""
    section = dict(conf.get(name) or {})
    unknown = sorted(set(section) - known)
    if unknown:
        raise ValueError(f"unknown pairs.{name} keys {unknown}; known: {sorted(known)}")
    return section


def retrieval_pairs(image_dir: Path, names: list[str], conf: dict) -> list[Pair]:
    """Pairs by global VLAD similarity (``pairs.retrieval``), connected, every image with partners."""
    from pipeline import retrieval

    descriptors = retrieval.global_descriptors(image_dir, names, conf)
    return pairs_from_similarity(
        names, descriptors @ descriptors.T, top_k=int(conf.get("top_k", 20)),
        min_similarity=float(conf.get("min_similarity", -np.inf)), max_extra=int(conf.get("max_extra", 0)),
        min_pairs_per_image=int(conf.get("min_pairs_per_image", 5)),
    )


def topic_pairs(image_dir: Path, names: list[str], conf: dict, matcher_conf: dict | None) -> list[Pair] | None:
    """Top-k pairs per image by TopicFM topic covisibility; None (with a warning) without TopicFM weights."""
    tconf = dict((matcher_conf or {}).get("topicfm") or {})
    weights = tconf.get("weights")
    has_weights = bool(weights) and Path(str(weights)).is_file()
    if not has_weights and not tconf.get("random_init"):
        logger.warning(
            "pairs strategy 'topics' skipped: no TopicFM weights at %r (matcher.topicfm.weights)", weights
        )
        return None
    if not has_weights:
        tconf["weights"] = None
    from pipeline.images import read_image
    from pipeline.matchers import load_matcher

    matcher = load_matcher("topicfm", **tconf)
    theta = np.stack([np.asarray(matcher.image_topics(read_image(Path(image_dir) / n)), np.float64) for n in names])
    return pairs_from_similarity(names, theta @ theta.T, top_k=int(conf.get("top_k", 10)))


def pairs_signature(conf: dict, matcher_conf: dict | None) -> dict:
    """What the pairs depend on (the cache key): the pairs config, plus TopicFM's settings when ``topics`` is used."""
    if "topics" in (conf.get("strategies") or []):
        topicfm = dict((matcher_conf or {}).get("topicfm") or {})
        weights = Path(str(topicfm.get("weights") or ""))
        # Whether the strategy can run at all is part of the key: adding the weights later must rerun it.
        topicfm["weights_size"] = weights.stat().st_size if weights.is_file() else None
        return {"pairs": conf, "topicfm": topicfm}
    return conf


def select_pairs(
    image_dir: Path, names: list[str], conf: dict, matcher_conf: dict | None = None
) -> tuple[list[Pair], dict[str, int]]:
    """Apply the configured strategies to a scene; return the pairs and how many each strategy kept.

    ``matcher_conf`` (the ``matcher`` config section) is only read by the ``topics`` strategy.
    """
    from pipeline import prematch, retrieval

    names = sorted(names)
    strategies = list(conf.get("strategies") or ["exhaustive"])
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        raise ValueError(f"unknown pair strategies {unknown} in pairs.strategies; choose from {list(STRATEGIES)}")
    if len(names) < int(conf.get("exhaustive_below", 0)) or "exhaustive" in strategies:
        pairs = exhaustive_pairs(names)
        logger.info("%d images -> %d pairs (exhaustive)", len(names), len(pairs))
        return pairs, {"exhaustive": len(pairs)}
    found: set[Pair] = set()
    counts: dict[str, int] = {}
    for strategy in strategies:
        if strategy == "retrieval":
            kept: list[Pair] | None = retrieval_pairs(
                image_dir, names, _section(conf, "retrieval", SELECTION_KEYS | set(retrieval.default_conf))
            )
        elif strategy == "prematch":
            kept = prematch.prematch_pairs(image_dir, names, _section(conf, "prematch", set(prematch.default_conf)))
        else:
            kept = topic_pairs(image_dir, names, _section(conf, "topics", {"top_k"}), matcher_conf)
        if kept is not None:
            counts[strategy] = len(kept)
            found |= set(kept)
    if not counts:
        logger.warning("every pair strategy in %s was skipped: falling back to retrieval", strategies)
        return select_pairs(image_dir, names, {**conf, "strategies": ["retrieval"]}, matcher_conf)
    pairs = normalise_pairs(found)
    logger.info("%d images -> %d pairs (%s)", len(names), len(pairs), ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return pairs, counts


def write_pairs(path: str | Path, pairs: list[Pair]) -> None:
    """Write a pairs file atomically."""
    write_text_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs))


def read_pairs(path: str | Path) -> list[Pair]:
    """Read a pairs file; a malformed line is an error naming the file and line."""
    pairs = []
    for lineno, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def cli(argv: list[str]) -> int:
    """``python -m pipeline pairs --images DIR --out pairs.txt [--config ...] [--set ...]``."""
    from pipeline.config import load_config
    from pipeline.images import list_images

    parser = argparse.ArgumentParser(prog="python -m pipeline pairs", description="Select image pairs of one scene.")
    parser.add_argument("--images", required=True, type=Path, help="folder of images")
    parser.add_argument("--out", required=True, type=Path, help="pairs file to write")
    parser.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    if not args.images.is_dir():
        parser.error(f"{args.images}: not a folder of images")
    config = load_config(args.config, args.overrides)
    names = [p.name for p in list_images(args.images)]
    if len(names) < 2:
        parser.error(f"{args.images}: {len(names)} image(s); at least 2 are needed to make pairs")
    pairs, _ = select_pairs(args.images, names, config["pairs"], config["matcher"])
    write_pairs(args.out, pairs)
    logger.info("wrote %d pairs to %s", len(pairs), args.out)
    return 0
