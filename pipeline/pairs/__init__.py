"""Stage 1: choose which image pairs of a scene to match, and write them as ``pairs.txt``.

Strategies (``pairs.strategies`` in ``configs/default.yaml``) are combined by union; below
``pairs.exhaustive_below`` images every pair is kept:

* ``exhaustive``: every pair;
* ``retrieval``: top-k most similar images by a global VLAD descriptor (:mod:`pipeline.pairs.retrieval`),
  plus a similarity threshold, a minimum number of partners per image and a connected pair graph;
* ``prematch``: pairs with enough MAGSAC inliers from fast low-resolution SIFT (:mod:`pipeline.pairs.prematch`);
* ``topics``: top-k per image by TopicFM topic covisibility (:mod:`pipeline.pairs.topics`; skipped
  with a warning when no TopicFM weights are configured).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.config import ConfigError, defaults, load_config, validate_section
from pipeline.images import list_images
from pipeline.io.pairs_file import Pair, exhaustive_pairs, normalise_pairs, write_pairs
from pipeline.pairs.prematch import prematch_pairs
from pipeline.pairs.retrieval import retrieval_pairs
from pipeline.pairs.similarity import pairs_from_similarity
from pipeline.pairs.topics import topic_pairs, topicfm_available

logger = logging.getLogger(__name__)

__all__ = ["cli", "pairs_from_similarity", "pairs_signature", "run", "select_pairs"]


def pairs_signature(conf: dict, topicfm_conf: dict) -> dict:
    """What the pairs depend on besides the images (the cache key): the ``pairs`` section, plus
    TopicFM's settings when ``topics`` is used."""
    if "topics" in conf["strategies"]:
        # Whether the strategy can run at all is part of the key: adding the weights later must rerun it.
        return {"pairs": conf, "topicfm": topicfm_conf, "topicfm_available": topicfm_available(topicfm_conf)}
    return conf


def select_pairs(image_dir: Path, names: list[str], conf: dict,
                 topicfm_conf: dict | None = None) -> tuple[list[Pair], dict[str, int]]:
    """Apply the configured strategies (``conf`` = the ``pairs`` section) to a scene; return the pairs
    and how many each strategy kept. ``topicfm_conf`` (``matcher.topicfm``, default: the default
    config's) is read by ``topics`` only."""
    validate_section("pairs", conf)
    topicfm_conf = defaults("matcher.topicfm") if topicfm_conf is None else topicfm_conf
    names = sorted(names)
    strategies = list(conf["strategies"])
    if len(names) < int(conf["exhaustive_below"]) or "exhaustive" in strategies:
        pairs = exhaustive_pairs(names)
        logger.info("%d images -> %d pairs (exhaustive)", len(names), len(pairs))
        return pairs, {"exhaustive": len(pairs)}
    found: set[Pair] = set()
    counts: dict[str, int] = {}
    for strategy in strategies:
        if strategy == "retrieval":
            kept: list[Pair] | None = retrieval_pairs(image_dir, names, conf["retrieval"])
        elif strategy == "prematch":
            kept = prematch_pairs(image_dir, names, conf["prematch"])
        else:
            kept = topic_pairs(image_dir, names, conf["topics"], topicfm_conf)
        if kept is not None:
            counts[strategy] = len(kept)
            found |= set(kept)
    if not counts:
        logger.warning("every pair strategy in %s was skipped: falling back to retrieval", strategies)
        return select_pairs(image_dir, names, {**conf, "strategies": ["retrieval"]}, topicfm_conf)
    pairs = normalise_pairs(found)
    logger.info("%d images -> %d pairs (%s)", len(names), len(pairs), ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return pairs, counts


def run(conf: dict, topicfm_conf: dict, image_dir: Path, names: list[str], out: Path) -> dict[str, int]:
    """Stage 1 as a step of the pipeline: select the pairs of ``names`` and write them to ``out``;
    return how many each strategy kept."""
    pairs, counts = select_pairs(image_dir, names, conf, topicfm_conf)
    write_pairs(out, pairs)
    return counts


def cli(argv: list[str]) -> int:
    """``python -m pipeline pairs --images DIR --out pairs.txt [--config ...] [--set ...]``."""
    parser = argparse.ArgumentParser(prog="python -m pipeline pairs", description="Select image pairs of one scene.")
    parser.add_argument("--images", required=True, type=Path, help="folder of images")
    parser.add_argument("--out", required=True, type=Path, help="pairs file to write")
    parser.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    if not args.images.is_dir():
        parser.error(f"{args.images}: not a folder of images")
    try:
        config = load_config(args.config, args.overrides)
    except ConfigError as exc:
        logger.error("%s", exc)
        return 2
    names = [p.name for p in list_images(args.images)]
    if len(names) < 2:
        parser.error(f"{args.images}: {len(names)} image(s); at least 2 are needed to make pairs")
    counts = run(config["pairs"], config["matcher"]["topicfm"], args.images, names, args.out)
    logger.info("wrote %s (%s)", args.out, ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return 0
