"""How the user started the command line: the name usage lines and help texts show, and what it needs."""

from __future__ import annotations

import os
import sys

OPENCV_HINT = ("OpenCV is not installed (any of opencv-python, opencv-python-headless, opencv-contrib-python >= 4.10 "
               "works): pip install 'topicfm-sfm-pipeline[opencv]'")


def program() -> str:
    """The console script's name (``topicfm-sfm``) when started through it, else ``python -m pipeline``."""
    name = os.path.basename(sys.argv[0] if sys.argv else "")
    return name if name and not name.endswith(".py") and name not in ("-c", "-m") else "python -m pipeline"
