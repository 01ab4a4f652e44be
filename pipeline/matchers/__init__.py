"""Matchers behind one interface: ``load_matcher(name, **options)``.

``topicfm``: TopicFM-fast / TopicFM+ (weights from a checkpoint path); ``sift``: OpenCV SIFT or
RootSIFT with mutual nearest neighbours and the ratio test.
"""

from __future__ import annotations

from typing import Any

from pipeline.matchers.base import Matcher

MATCHERS = ("topicfm", "sift")


def load_matcher(name: str, **options: Any) -> Matcher:
    """Build the matcher called ``name`` with keyword options (see each matcher's ``default_conf``)."""
    if name == "sift":
        from pipeline.matchers.sift import SiftMatcher

        return SiftMatcher(**options)
    if name == "topicfm":
        from pipeline.matchers.topicfm import TopicFMMatcher

        return TopicFMMatcher(**options)
    raise ValueError(f"unknown matcher {name!r}; choose one of {', '.join(MATCHERS)}")


__all__ = ["MATCHERS", "Matcher", "load_matcher"]
