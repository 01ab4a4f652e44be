"""Pair selection by TopicFM topic covisibility: ``sum_k theta_A[k] * theta_B[k]``, top-k per image."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.io.images import read_image
from pipeline.io.pairs_file import Pair
from pipeline.matchers import load_matcher
from pipeline.matchers.provider import topicfm_source
from pipeline.pairing.similarity import pairs_from_similarity

logger = logging.getLogger(__name__)


def topicfm_available(topicfm_conf: dict) -> bool:
    """True when the ``matcher.topicfm`` settings build a model, by the matcher's own rule (see
    :func:`pipeline.matchers.provider.topicfm_source`)."""
    return topicfm_source(topicfm_conf) is not None


def topic_pairs(image_dir: Path, names: list[str], conf: dict, topicfm_conf: dict) -> list[Pair] | None:
    """Top-k pairs per image by TopicFM topic covisibility; None (with a warning) without TopicFM weights."""
    tconf = dict(topicfm_conf)
    if not topicfm_available(tconf):
        logger.warning("pairs strategy 'topics' skipped: no TopicFM weights at %r (matcher.topicfm.weights)",
                       tconf["weights"])
        return None
    matcher = load_matcher("topicfm", **tconf)
    theta = np.stack([np.asarray(matcher.image_topics(read_image(Path(image_dir) / n)), np.float64) for n in names])
    return pairs_from_similarity(names, theta @ theta.T, top_k=int(conf["top_k"]))
