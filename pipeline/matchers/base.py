"""The interface every matcher implements: two images in, corresponding keypoints out."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Matcher(Protocol):
    """A two-view matcher.

    ``match(image0, image1)`` takes numpy arrays (HxW uint8 gray or HxWx3 uint8 RGB, any size) and
    returns a dict of numpy arrays: ``keypoints0`` and ``keypoints1`` (float32, (N, 2), pixel (x, y)
    in the ORIGINAL images, pixel centres at integer coordinates) and ``confidence`` (float32, (N,)).
    Matchers may add more entries (TopicFM adds ``topics0``/``topics1``).
    """

    name: str

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Match two images; see the class docstring for the returned arrays."""
        ...

    def signature(self) -> dict:
        """Settings that change the output; a cached result is reused only when they are equal."""
        ...
