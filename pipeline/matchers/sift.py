"""SIFT / RootSIFT features (OpenCV's, or COLMAP's with affine shapes and domain-size pooling) with
mutual-nearest-neighbour and ratio-test matching, optionally guided by a fundamental matrix."""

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
    angles: np.ndarray | None = None  # float32 (N,) dominant orientations, degrees as OpenCV gives them (OpenCV only)
    scale: float = 1.0  # original / working size (at least 1): pixel tolerances at the working size scale by it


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
        colmap_only = [k for k in ("affine_shape", "domain_size_pooling") if self.conf[k]]
        if colmap_only and self.conf["backend"] != "colmap":
            raise ValueError(f"matcher.sift.{colmap_only[0]} needs matcher.sift.backend: colmap (OpenCV's SIFT has no such option)")
        self._sift = cv2.SIFT_create(
            nfeatures=int(self.conf["max_keypoints"]), contrastThreshold=float(self.conf["contrast_threshold"])
        )
        self._colmap: Any = None  # COLMAP's extractor, built on first use (backend colmap)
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
        if self.conf["backend"] == "colmap":
            xy, desc, angles = self._extract_colmap(gray)
        else:
            xy, desc, angles = self._extract_opencv(gray)
        if len(xy) == 0:
            return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
        # Either SIFT can return the same location twice (two orientations); keep the first of each.
        _, first = np.unique(np.round(xy, 3), axis=0, return_index=True)
        first.sort()
        xy, desc = xy[first], desc[first].astype(np.float32)
        angles = angles[first] if angles is not None else None
        xy[:, 0] = (xy[:, 0] + 0.5) * sx - 0.5
        xy[:, 1] = (xy[:, 1] + 0.5) * sy - 0.5
        if self.conf["root_sift"] and self.conf["backend"] == "opencv":  # COLMAP's come L1-root normalised
            desc /= np.abs(desc).sum(axis=1, keepdims=True) + 1e-8
            desc = np.sqrt(desc)
        return SiftFeatures(xy.astype(np.float32), desc, angles, max(1.0, sx, sy))

    def _extract_opencv(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """OpenCV's keypoints (pixel centres at integers), raw descriptors and orientations of a working-size image."""
        if self.conf["upright"]:  # one upright keypoint per location (COLMAP's SiftExtractionOptions.upright)
            found = {(round(k.pt[0], 3), round(k.pt[1], 3)): k for k in reversed(self._sift.detect(gray, None))}
            kps = [cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave) for k in found.values()]
            kps, desc = self._sift.compute(gray, kps) if kps else ((), None)
        else:
            kps, desc = self._sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32), None
        xy = np.array([kp.pt for kp in kps], dtype=np.float64)
        return xy, desc, np.array([kp.angle for kp in kps], dtype=np.float32)

    def _extract_colmap(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, None]:
        """COLMAP's SIFT (pycolmap) on a working-size image: keypoints moved to pixel centres at integers,
        descriptors L1-root (``root_sift``) or L2 normalised as floats."""
        import pycolmap  # only for this backend

        if self._colmap is None:
            options = pycolmap.FeatureExtractionOptions()
            # the image comes at its working size already (resize_longest): COLMAP must not shrink it again
            options.max_image_size = 1 << 16
            options.num_threads = 1
            sift = options.sift
            sift.max_num_features = int(self.conf["max_keypoints"])
            sift.peak_threshold = float(self.conf["contrast_threshold"]) / 3.0  # OpenCV divides by its 3 layers inside
            sift.upright = bool(self.conf["upright"])
            sift.estimate_affine_shape = bool(self.conf["affine_shape"])
            sift.domain_size_pooling = bool(self.conf["domain_size_pooling"])
            sift.normalization = (pycolmap.Normalization.L1_ROOT if self.conf["root_sift"]
                                  else pycolmap.Normalization.L2)
            self._colmap = pycolmap.FeatureExtractor.create(options, device=pycolmap.Device.cpu)
        keypoints, descriptors = self._colmap.extract_from_float32_array(
            np.ascontiguousarray(gray, dtype=np.float32) / 255.0)
        xy = np.array([(k.x, k.y) for k in keypoints], dtype=np.float64).reshape(-1, 2) - 0.5  # origin: a corner
        desc = np.asarray(descriptors.data, dtype=np.float32).reshape(-1, 128)  # bytes (unit vectors x 512)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-12)
        return xy, desc, None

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
        if self.conf["guided"] and len(i0) >= 8:
            i0, i1, conf = self._guided(f0, f1, i0, i1, conf)
        out = {"keypoints0": f0.keypoints[i0], "keypoints1": f1.keypoints[i1], "confidence": conf}
        if with_indices:  # which keypoints matched (e.g. to read their orientations)
            out.update(indices0=i0, indices1=i1)
        return out

    def _guided(self, f0: SiftFeatures, f1: SiftFeatures, i0: np.ndarray, i1: np.ndarray, conf: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The guided matches (:mod:`pipeline.matchers.guided`) under a MAGSAC F of the matches (i0, i1); those
        matches themselves when F has fewer than 8 inliers."""
        from pipeline.matchers.guided import guided_matches
        from pipeline.sfm.geometry import estimate_fundamental

        tolerance = float(self.conf["guided_px"]) * max(f0.scale, f1.scale)
        F, mask = estimate_fundamental(f0.keypoints[i0], f1.keypoints[i1], tolerance, 0.9999, 10000)
        if F is None or mask.sum() < 8:
            return i0, i1, conf
        return guided_matches(f0.descriptors, f1.descriptors, f0.keypoints, f1.keypoints, F, tolerance,
                              float(self.conf["ratio"]), bool(self.conf["mutual"]))

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Match two images (numpy uint8 gray or RGB); keypoints are in original pixels."""
        return self.match_features(self.extract(image0), self.extract(image1))
