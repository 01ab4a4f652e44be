"""Matchers behind one interface: ``load_matcher(name, **options)``.

``topicfm``: TopicFM-fast / TopicFM+ (weights from a checkpoint path); ``sift``: OpenCV SIFT or
RootSIFT with mutual nearest neighbours and the ratio test; ``hloc``: keypoints and matches another
tool wrote in hloc's files. Options and their defaults are the
``matcher.<name>`` section of ``configs/default.yaml``.
"""

from __future__ import annotations

from typing import Any

from pipeline.config import MATCHERS
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.matchers.sift import SiftMatcher


def load_matcher(name: str, **options: Any) -> Matcher:
    """Build the matcher called ``name`` with keyword options (see ``matcher.<name>`` in configs/default.yaml)."""
    if name == "sift":
        return SiftMatcher(**options)
    if name == "topicfm":
        from pipeline.matchers.topicfm import TopicFMMatcher  # imports torch: only when asked for

        return TopicFMMatcher(**options)
    if name == "hloc":
        from pipeline.matchers.hloc import HlocMatcher

        return HlocMatcher(**options)
    raise ValueError(f"unknown matcher {name!r}; choose one of {', '.join(MATCHERS)}")


__all__ = ["MATCHERS", "FeatureMatcher", "Matcher", "load_matcher"]
