"""The interfaces every matcher implements: two images in, corresponding keypoints out.

Every matcher is a :class:`Matcher` (dense ``match``). Detector-based matchers are also a
:class:`FeatureMatcher`: features are extracted once per image (``extract``) and matched per pair
(``match_features``), and the same detections serve every pair (``shares_keypoints``), so merging
needs no grid. Callers test ``isinstance(m, FeatureMatcher)``, never individual attributes.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

Matches = dict[str, np.ndarray]


@runtime_checkable
class Matcher(Protocol):
    """A two-view matcher.

    ``match(image0, image1)`` takes numpy arrays (HxW uint8 gray or HxWx3 uint8 RGB, any size) and
    returns a dict of numpy arrays: ``keypoints0`` and ``keypoints1`` (float32, (N, 2), pixel (x, y)
    in the ORIGINAL images, pixel centres at integer coordinates) and ``confidence`` (float32, (N,)).
    """

    name: str
    rotation_invariant: bool  # False: images turned by 90/180/270 degrees are matched upright (pipeline.stages.orientation)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match two images; see the class docstring for the returned arrays."""
        ...

    def signature(self) -> dict:
        """Settings that change the output; a cached result is reused only when they are equal."""
        ...


@runtime_checkable
class FeatureMatcher(Matcher, Protocol):
    """A detector-based matcher whose per-image features can be cached and shared across pairs."""

    shares_keypoints: bool

    def extract(self, image: np.ndarray) -> Any:
        """Per-image features (keypoints in original pixels plus descriptors)."""
        ...

    def match_features(self, features0: Any, features1: Any) -> Matches:
        """Match two images' features; same output as ``match``."""
        ...
