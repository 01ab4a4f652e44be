"""OpenCV SIFT / RootSIFT features with mutual-nearest-neighbour and ratio-test matching."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline.config import defaults, validate_section
from pipeline.infra import hardware
from pipeline.io.images import to_gray

# Options and their defaults: the ``matcher.sift`` section of configs/default.yaml (documented there).
default_conf: dict[str, Any] = defaults("matcher.sift")


@dataclass
class SiftFeatures:
    """Keypoints (x, y in original pixels, pixel centres at integers) and descriptors of one image."""

    keypoints: np.ndarray  # float32 (N, 2)
    descriptors: np.ndarray  # float32 (N, 128)
    angles: np.ndarray | None = None  # float32 (N,) dominant orientations, degrees as OpenCV gives them


def resize_longest(image: np.ndarray, max_size: int | None) -> tuple[np.ndarray, float, float]:
    """Downscale so the longest side is at most ``max_size``; return the image and x/y scale factors.

    The factors map a resized pixel centre back with ``x_orig = (x + 0.5) * sx - 0.5``.
    """
    h, w = image.shape[:2]
    if not max_size or max(h, w) <= max_size:
        return image, 1.0, 1.0
    scale = max_size / float(max(h, w))
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return resized, w / nw, h / nh


class SiftMatcher:
    """SIFT (optionally RootSIFT) matcher; ``extract`` + ``match_features`` let callers cache features."""

    name = "sift"
    shares_keypoints = True  # the same detections serve every pair: merging needs no grid

    def __init__(self, **conf: Any) -> None:
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"unknown SIFT options {sorted(unknown)}; known: {sorted(default_conf)}")
        self.conf = validate_section("matcher.sift", {**default_conf, **conf})  # types, ranges, choices: the schema's
        # Descriptors along each keypoint's own orientation, or (upright) along the image's x axis.
        self.rotation_invariant = not bool(self.conf["upright"])
        self._sift = cv2.SIFT_create(
            nfeatures=int(self.conf["max_keypoints"]), contrastThreshold=float(self.conf["contrast_threshold"])
        )
        self.device = hardware.resolve_device(str(self.conf["device"]), "matcher.sift.device")
        # Which candidate search finds the matches: never changes them, only the time they take.
        self.search, why = hardware.sift_search(str(self.conf["precision"]), self.device)
        hardware.log_once("SIFT matching", self.search, why)

    def signature(self) -> dict:
        """Settings that change the matches (used as the cache key of the matches file). ``precision`` and
        ``device`` only choose how the same matches are found, so they are not part of it."""
        return {"name": self.name, **{k: v for k, v in self.conf.items() if k not in ("precision", "device")}}

    def extract(self, image: np.ndarray) -> SiftFeatures:
        """Detect keypoints and compute (Root)SIFT descriptors, in original-image coordinates (on the
        contrast-equalised image when ``clahe`` is set)."""
        gray, sx, sy = resize_longest(to_gray(image), self.conf["max_size"])
        if float(self.conf["clahe"]) > 0:
            gray = cv2.createCLAHE(clipLimit=float(self.conf["clahe"]), tileGridSize=(8, 8)).apply(gray)
        if self.conf["upright"]:  # one upright keypoint per location (COLMAP's SiftExtractionOptions.upright)
            found = {(round(k.pt[0], 3), round(k.pt[1], 3)): k for k in reversed(self._sift.detect(gray, None))}
            kps = [cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave) for k in found.values()]
            kps, desc = self._sift.compute(gray, kps) if kps else ((), None)
        else:
            kps, desc = self._sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
        xy = np.array([kp.pt for kp in kps], dtype=np.float64)
        angles = np.array([kp.angle for kp in kps], dtype=np.float32)
        # cv2 can return the same location twice (two orientations); keep the first of each.
        _, first = np.unique(np.round(xy, 3), axis=0, return_index=True)
        first.sort()
        xy, desc, angles = xy[first], desc[first].astype(np.float32), angles[first]
        xy[:, 0] = (xy[:, 0] + 0.5) * sx - 0.5
        xy[:, 1] = (xy[:, 1] + 0.5) * sy - 0.5
        if self.conf["root_sift"]:
            desc /= np.abs(desc).sum(axis=1, keepdims=True) + 1e-8
            desc = np.sqrt(desc)
        return SiftFeatures(xy.astype(np.float32), desc, angles)

    def match_features(self, f0: SiftFeatures, f1: SiftFeatures, with_indices: bool = False) -> dict[str, np.ndarray]:
        """Match two feature sets: ratio test on L2 distances, optionally mutual nearest neighbours.

        Descriptors are unit-normalised, so distances come from dot products. The matches are those
        of the plain float32 computation (full similarity matrix, ``topk(2)`` per row, ``argmax`` per
        column), found by the search this hardware runs fastest
        (:func:`pipeline.matchers.nn_matching.match_descriptors`).
        """
        from pipeline.matchers.nn_matching import match_descriptors  # imports torch: only when matching

        if len(f0.keypoints) < 2 or len(f1.keypoints) < 2:
            i0 = i1 = np.zeros(0, np.int64)
            conf = np.zeros((0,), np.float32)
        else:
            i0, i1, conf = match_descriptors(f0.descriptors, f1.descriptors, float(self.conf["ratio"]),
                                             bool(self.conf["mutual"]), search=self.search)
        out = {"keypoints0": f0.keypoints[i0], "keypoints1": f1.keypoints[i1], "confidence": conf}
        if with_indices:  # which keypoints matched (e.g. to read their orientations)
            out.update(indices0=i0, indices1=i1)
        return out

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Match two images (numpy uint8 gray or RGB); keypoints are in original pixels."""
        return self.match_features(self.extract(image0), self.extract(image1))
