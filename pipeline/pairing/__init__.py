"""Which image pairs of a scene to match: the strategies the pairs stage (:mod:`pipeline.stages.pairs`) and the
``pairs`` command combine.

Strategies (``pairs.strategies`` in ``configs/default.yaml``) are combined by union; below
``pairs.exhaustive_below`` images every pair is kept:

* ``exhaustive``: every pair;
* ``retrieval``: top-k most similar images by a global VLAD descriptor (:mod:`pipeline.pairing.retrieval`),
  plus a similarity threshold, a minimum number of partners per image and a connected pair graph;
* ``prematch``: pairs with enough MAGSAC inliers from fast low-resolution SIFT (:mod:`pipeline.pairing.prematch`);
* ``topics``: top-k per image by TopicFM topic covisibility (:mod:`pipeline.pairing.topics`; skipped
  with a warning when no TopicFM weights are configured);
* ``file``: the pairs listed in ``pairs.file`` (``name0 name1`` per line, e.g. hloc's ``pairs.txt``;
  ``{dataset}`` and ``{scene}`` in the path are replaced by the scene's dataset and name). Pairs naming an image the scene does not
  hold are dropped with a warning. ``file`` alone means exactly those pairs: ``exhaustive_below``
  does not apply to it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.config import ConfigError, defaults, validate_section
from pipeline.io.digest import file_sha1
from pipeline.io.pairs_file import Pair, exhaustive_pairs, normalise_pairs, read_pairs
from pipeline.pairing.prematch import prematch_pairs
from pipeline.pairing.retrieval import retrieval_pairs
from pipeline.pairing.similarity import pairs_from_similarity
from pipeline.pairing.topics import topic_pairs, topicfm_available

logger = logging.getLogger(__name__)

__all__ = ["listed_pairs", "pairs_file", "pairs_from_similarity", "pairs_signature", "select_pairs"]


def pairs_file(conf: dict, scene: tuple[str, str] | None = None) -> Path:
    """The pairs list strategy ``file`` reads: ``pairs.file`` with ``{dataset}`` / ``{scene}`` replaced by
    ``scene`` = (dataset, scene); a ConfigError when it is unset or missing."""
    raw = conf.get("file")
    if not raw:
        raise ConfigError("pairs.strategies holds 'file' but pairs.file is not set (a 'name0 name1' list)")
    dataset, name = scene or ("", "")
    path = Path(str(raw).replace("{dataset}", dataset).replace("{scene}", name))
    if not path.is_file():
        raise ConfigError(f"pairs.file={raw!r}: {path} is not a file")
    return path


def pairs_signature(conf: dict, topicfm_conf: dict, scene: tuple[str, str] | None = None) -> dict:
    """What the pairs depend on besides the images (the cache key): the ``pairs`` section, plus
    TopicFM's settings when ``topics`` is used and the list's content when ``file`` is."""
    if "topics" not in conf["strategies"] and "file" not in conf["strategies"]:
        return conf
    key: dict = {"pairs": conf}
    if "topics" in conf["strategies"]:
        # Whether the strategy can run at all is part of the key: adding the weights later must rerun it.
        key.update(topicfm=topicfm_conf, topicfm_available=topicfm_available(topicfm_conf))
    if "file" in conf["strategies"]:
        key["file_sha1"] = file_sha1(pairs_file(conf, scene))
    return key


def listed_pairs(path: Path, names: list[str]) -> list[Pair]:
    """The pairs of ``path`` whose two images are both in ``names`` (the others are dropped with a warning)."""
    try:
        listed = read_pairs(path)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"pairs.file {path}: cannot read the pairs list: {exc}") from None
    known = set(names)
    kept = [p for p in listed if p[0] in known and p[1] in known]
    if len(kept) < len(listed):
        missing = next(n for p in listed for n in p if n not in known)
        logger.warning("%s: %d of %d pairs name an image this scene does not hold (e.g. %r): dropped",
                       path, len(listed) - len(kept), len(listed), missing)
    if not kept:
        raise ConfigError(f"pairs.file {path}: none of its {len(listed)} pairs joins two images of the scene")
    return normalise_pairs(kept)


def select_pairs(image_dir: Path, names: list[str], conf: dict, topicfm_conf: dict | None = None,
                 scene: tuple[str, str] | None = None) -> tuple[list[Pair], dict[str, int]]:
    """Apply the configured strategies (``conf`` = the ``pairs`` section) to a scene; return the pairs
    and how many each strategy kept. ``topicfm_conf`` (``matcher.topicfm``, default: the default
    config's) is read by ``topics`` only, ``scene`` (dataset, scene: what ``{dataset}`` / ``{scene}`` in
    ``pairs.file`` stand for) by ``file`` only."""
    validate_section("pairs", conf)
    topicfm_conf = defaults("matcher.topicfm") if topicfm_conf is None else topicfm_conf
    names = sorted(names)
    strategies = list(conf["strategies"])
    if strategies == ["file"]:
        pairs = listed_pairs(pairs_file(conf, scene), names)
        logger.info("%d images -> %d pairs (file)", len(names), len(pairs))
        return pairs, {"file": len(pairs)}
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
        elif strategy == "file":
            kept = listed_pairs(pairs_file(conf, scene), names)
        else:
            kept = topic_pairs(image_dir, names, conf["topics"], topicfm_conf)
        if kept is not None:
            counts[strategy] = len(kept)
            found |= set(kept)
    if not counts:
        logger.warning("every pair strategy in %s was skipped: falling back to retrieval", strategies)
        return select_pairs(image_dir, names, {**conf, "strategies": ["retrieval"]}, topicfm_conf, scene)
    pairs = normalise_pairs(found)
    logger.info("%d images -> %d pairs (%s)", len(names), len(pairs), ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return pairs, counts
