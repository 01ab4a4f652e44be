"""Picture of the covisible topics of an image pair: each coarse cell tinted by its most probable topic."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from pipeline.io.images import to_gray

logger = logging.getLogger(__name__)


def topic_colours(n_topics: int) -> np.ndarray:
    """Deterministic, well separated RGB colours (n_topics, 3) uint8: golden-ratio hues in HSV."""
    hues = (np.arange(n_topics) * 0.618033988749895) % 1.0
    hsv = np.stack([hues * 179, np.full(n_topics, 220), np.full(n_topics, 255)], axis=1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def covisible_topics(result: dict[str, np.ndarray], max_topics: int) -> list[int]:
    """Topics present in both topic maps, ranked by theta0[k] * theta1[k]; at most ``max_topics``."""
    present = np.intersect1d(np.unique(result["topics0"]), np.unique(result["topics1"]))
    score = result["topic_theta0"][present] * result["topic_theta1"][present]
    return [int(k) for k in present[np.argsort(-score, kind="stable")][:max_topics]]


def _tint(image: np.ndarray, topics: np.ndarray, shown: list[int], colours: np.ndarray, alpha: float) -> np.ndarray:
    """Gray image as RGB with the cells of the ``shown`` topics blended with their colour."""
    gray = to_gray(image)
    h, w = gray.shape
    rgb = np.repeat(gray[..., None], 3, axis=2).astype(np.float32)
    cells = cv2.resize(topics.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    mask = np.isin(cells, shown)
    rgb[mask] = (1 - alpha) * rgb[mask] + alpha * colours[cells[mask]].astype(np.float32)
    return rgb.clip(0, 255).astype(np.uint8)


def save_topic_picture(
    image0: np.ndarray,
    image1: np.ndarray,
    result: dict[str, np.ndarray],
    path: str | Path,
    max_topics: int = 8,
    alpha: float = 0.5,
) -> list[int]:
    """Save image0 | image1 side by side (PNG), cells of the covisible topics tinted; return those topics.

    ``result`` is ``TopicFMMatcher.match(image0, image1, with_topics=True)`` (uses ``topics0``/``topics1``, the
    per-cell argmax topic maps of the network input, stretched over the original images, and
    ``topic_theta0``/``topic_theta1``, the image-level distributions). Only topics present in
    both images are drawn, the ``max_topics`` best by theta0[k] * theta1[k]; the same topic has the
    same colour in both images; other cells stay gray.
    """
    missing = [k for k in ("topics0", "topics1", "topic_theta0", "topic_theta1") if k not in result]
    if missing:
        raise ValueError(
            f"the topic picture needs {', '.join(missing)}: match with TopicFMMatcher.match(image0, image1, "
            "with_topics=True)"
        )
    shown = covisible_topics(result, max_topics)
    colours = topic_colours(len(result["topic_theta0"]))
    left = _tint(image0, result["topics0"], shown, colours, alpha)
    right = _tint(image1, result["topics1"], shown, colours, alpha)
    height = max(left.shape[0], right.shape[0])
    canvas = np.full((height, left.shape[1] + right.shape[1], 3), 255, np.uint8)
    canvas[: left.shape[0], : left.shape[1]] = left
    canvas[: right.shape[0], left.shape[1] :] = right
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write topic picture {path}")
    logger.info("topic picture %s: covisible topics %s", path, shown)
    return shown
