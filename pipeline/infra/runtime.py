"""Process-wide settings of a run: seeds, and pycolmap's log level."""

from __future__ import annotations

import random
import sys

import cv2
import numpy as np
import pycolmap


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy, OpenCV and torch (when loaded) so runs are repeatable."""
    random.seed(seed)
    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def set_colmap_log_level(level: int) -> None:
    """pycolmap's glog level: 0 info, 1 warnings, 2 errors only."""
    pycolmap.logging.minloglevel = int(level)
