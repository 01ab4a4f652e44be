"""Kaggle-style Structure-from-Motion pipeline built around the TopicFM matcher.

Data flow (one function per arrow, each stage cached on disk):
images -> pairs.txt -> matches.h5 -> keypoints.h5 -> verified.h5 -> database.db -> sparse/<k>/ -> submission.csv
"""

import importlib.util as _util

__version__ = "0.1.0"

if _util.find_spec("cv2") is None:  # the package does not depend on one OpenCV distribution (see pyproject.toml)
    raise ImportError("pipeline needs OpenCV (any of opencv-python, opencv-python-headless, opencv-contrib-python "
                      ">= 4.10): pip install 'topicfm-sfm-pipeline[opencv]'")
