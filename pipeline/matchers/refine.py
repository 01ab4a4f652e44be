"""More matches per pair from the same matcher: a second working size, and the pair's covisible crops.

``matcher.second_size``: each pair is also matched with the images at that longest side (up or down), and
the matches of both sizes are united (IMC2025's 4th place: two scales). ``matcher.crops``: from the first
matches, the region the two images share (the box of the matches a MAGSAC fundamental matrix keeps, less
the outer 2% on each side, widened by a margin) is cut from each image, scaled so its longest side is the
matcher's working size (at most ``MAX_CROP_ZOOM`` times), matched again, and the crop's matches, brought
back to full-image pixels, are added (IMC2024's winner and IMC2025's second place re-matched such crops).
A small object in a large frame then gets the matcher's whole resolution.

Either way a pair's keypoints come from several detections, so the keypoints stage merges them on its grid
(``shares_keypoints`` is false). The wrapped matcher's signature, plus these settings, keys the cache.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline.io.images import to_gray
from pipeline.matchers.base import FeatureMatcher, Matcher, Matches
from pipeline.sfm.geometry import estimate_fundamental

MAX_CROP_ZOOM = 2.0  # a crop is enlarged at most this much: beyond, interpolation adds pixels, not detail
CROP_MIN_INLIERS = 12  # first matches a crop needs: fewer do not say where the shared region is
CROP_MARGIN = 0.15  # of the box's size on each side
CROP_MIN_PX = 32  # a box smaller than this (either side) is not worth a second match
CROP_THRESHOLD_PX = 2.0  # MAGSAC's threshold for the crop's box, in working-size pixels


def _resized(image: np.ndarray, longest: int) -> tuple[np.ndarray, float]:
    """``image`` scaled so its longest side is ``longest``; and the factor (new / old)."""
    h, w = image.shape[:2]
    factor = longest / float(max(h, w))
    if abs(factor - 1.0) < 1e-9:
        return image, 1.0
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, size, interpolation=interpolation)
    return resized, size[0] / float(w)  # the factor actually applied along x (sizes are rounded)


def _back(points: np.ndarray, factor: float, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Pixel centres of a scaled (by ``factor``) and offset image back in the original's pixels."""
    out = (np.asarray(points, np.float64) + 0.5) / factor - 0.5
    out[:, 0] += offset[0]
    out[:, 1] += offset[1]
    return out.astype(np.float32)


def shared_box(points: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), exclusive ends, of the region ``points`` cover (2%..98% per axis, widened by
    ``CROP_MARGIN``), clipped to the image; None when it is under ``CROP_MIN_PX`` or the whole image."""
    lo = np.percentile(points, 2, axis=0)
    hi = np.percentile(points, 98, axis=0)
    pad = CROP_MARGIN * (hi - lo)
    x0, y0 = (max(0, int(np.floor(v))) for v in lo - pad)
    x1, y1 = int(min(width, np.ceil(hi[0] + pad[0]) + 1)), int(min(height, np.ceil(hi[1] + pad[1]) + 1))
    if x1 - x0 < CROP_MIN_PX or y1 - y0 < CROP_MIN_PX or (x1 - x0 >= width and y1 - y0 >= height):
        return None
    return x0, y0, x1, y1


def _united(parts: list[Matches]) -> Matches:
    """One match set from several (keypoints in the same original pixels)."""
    return {key: np.concatenate([p[key] for p in parts]).astype(np.float32)
            for key in ("keypoints0", "keypoints1", "confidence")}


@dataclass
class RefineImage:
    """What a feature matcher keeps of one image for refined matching: its features at the working size and
    at ``second_size``, and its gray pixels (for crops)."""

    features: Any
    second: Any | None
    gray: np.ndarray | None


class RefinedMatcher:
    """A matcher (``base``) that also matches at ``second_size`` and/or in the pair's covisible crops (see the
    module docstring); the same interface as ``base``."""

    shares_keypoints = False  # several detections per image and pair: the keypoints stage merges them

    def __init__(self, base: Matcher, second_size: int | None, crops: bool) -> None:
        self.base, self.second_size, self.crops = base, second_size, bool(crops)
        self.name = base.name
        self.rotation_invariant = base.rotation_invariant
        self.conf = dict(getattr(base, "conf", {}))
        self.working_size = self.conf.get("max_size")
        # a feature matcher sees images we scaled ourselves as they are
        self._as_is = _with_max_size(base, None) if isinstance(base, FeatureMatcher) else None

    def signature(self) -> dict:
        """The base matcher's settings and these (the matches file's cache key)."""
        return {**self.base.signature(), "second_size": self.second_size, "crops": self.crops}

    def _dense_at(self, longest: int | None) -> Matcher:
        return _with_max_size(self.base, longest)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match two images at the working size, then at the second size and in the crops; united."""
        first = self.base.match(image0, image1)
        parts = [first]
        if self.second_size:
            parts.append(self._dense_at(self.second_size).match(image0, image1))
        if self.crops:
            crop = self._crop_pair(first, image0, image1)
            if crop is not None:
                (c0, o0), (c1, o1) = crop
                longest = self.working_size or max(*c0.shape[:2], *c1.shape[:2])
                zoomed = min(int(longest), int(MAX_CROP_ZOOM * max(*c0.shape[:2], *c1.shape[:2])))
                m = self._dense_at(zoomed).match(c0, c1)
                parts.append(_shifted(m, o0, o1))
        return _united(parts)

    def _crop_pair(self, first: Matches, image0: np.ndarray, image1: np.ndarray
                   ) -> tuple[tuple[np.ndarray, tuple[int, int]], tuple[np.ndarray, tuple[int, int]]] | None:
        """The two crops of the region the first matches share, with their offsets; None when there is none."""
        k0, k1 = first["keypoints0"], first["keypoints1"]
        if len(k0) < CROP_MIN_INLIERS:
            return None
        scale = max(1.0, max(*image0.shape[:2], *image1.shape[:2]) / float(self.working_size or 1e9))
        F, mask = estimate_fundamental(k0, k1, CROP_THRESHOLD_PX * scale, 0.999, 2000)
        if F is None or mask.sum() < CROP_MIN_INLIERS:
            return None
        boxes = [shared_box(k[mask], im.shape[1], im.shape[0]) for k, im in ((k0, image0), (k1, image1))]
        if boxes[0] is None or boxes[1] is None:
            return None
        return tuple((im[y0:y1, x0:x1], (x0, y0)) for im, (x0, y0, x1, y1) in zip((image0, image1), boxes))  # type: ignore[return-value]


class RefinedFeatureMatcher(RefinedMatcher):
    """:class:`RefinedMatcher` for a feature matcher: per-image features at both sizes cached by the caller
    (``extract``), crops detected per pair."""

    def extract(self, image: np.ndarray) -> RefineImage:
        """The image's features at the working size (and at ``second_size``), and its gray pixels for crops."""
        gray = to_gray(image)
        second = None
        if self.second_size:
            scaled, _ = _resized(gray, int(self.second_size))
            second = (self._as_is.extract(scaled), scaled.shape[1] / float(gray.shape[1]))  # type: ignore[union-attr]
        return RefineImage(self.base.extract(image), second, gray if self.crops else None)  # type: ignore[attr-defined]

    def match_features(self, f0: RefineImage, f1: RefineImage) -> Matches:
        """Match two images' cached features at both sizes and, with crops, their covisible crops; united."""
        first = self.base.match_features(f0.features, f1.features)  # type: ignore[attr-defined]
        parts = [first]
        if f0.second is not None and f1.second is not None:
            (s0, z0), (s1, z1) = f0.second, f1.second
            m = self._as_is.match_features(s0, s1)  # type: ignore[union-attr]
            parts.append({"keypoints0": _back(m["keypoints0"], z0), "keypoints1": _back(m["keypoints1"], z1),
                          "confidence": m["confidence"]})
        if f0.gray is not None and f1.gray is not None:
            crop = self._crop_pair(first, f0.gray, f1.gray)
            if crop is not None:
                (c0, o0), (c1, o1) = crop
                longest = max(*c0.shape[:2], *c1.shape[:2])
                zoom = min(MAX_CROP_ZOOM, float(self.working_size or longest) / longest)
                z0_img, z0 = _resized(c0, max(1, round(max(c0.shape[:2]) * zoom)))
                z1_img, z1 = _resized(c1, max(1, round(max(c1.shape[:2]) * zoom)))
                m = self._as_is.match_features(self._as_is.extract(z0_img), self._as_is.extract(z1_img))  # type: ignore[union-attr]
                parts.append({"keypoints0": _back(m["keypoints0"], z0, o0), "keypoints1": _back(m["keypoints1"], z1, o1),
                              "confidence": m["confidence"]})
        return _united(parts)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match two images (features extracted here)."""
        return self.match_features(self.extract(image0), self.extract(image1))


def _shifted(m: Matches, o0: tuple[int, int], o1: tuple[int, int]) -> Matches:
    """Matches of two crops moved to their full images' pixels (the matcher already undid its own scaling)."""
    out = dict(m)
    out["keypoints0"] = (np.asarray(m["keypoints0"], np.float32) + np.array(o0, np.float32))
    out["keypoints1"] = (np.asarray(m["keypoints1"], np.float32) + np.array(o1, np.float32))
    return out


def _with_max_size(matcher: Matcher, longest: int | None) -> Matcher:
    """A shallow copy of ``matcher`` (the same model or detector) working at longest side ``longest``."""
    twin = copy.copy(matcher)
    twin.conf = {**matcher.conf, "max_size": longest}  # type: ignore[attr-defined]
    return twin


def refined(base: Matcher, second_size: int | None, crops: bool) -> Matcher:
    """``base`` itself when neither option is on, else it wrapped to match more (see the module docstring)."""
    if not second_size and not crops:
        return base
    cls = RefinedFeatureMatcher if isinstance(base, FeatureMatcher) else RefinedMatcher
    return cls(base, second_size, crops)
