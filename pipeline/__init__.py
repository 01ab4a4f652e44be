"""Kaggle-style Structure-from-Motion pipeline built around the TopicFM matcher.

Data flow (one function per arrow, each stage cached on disk):
images -> pairs.txt -> matches.h5 -> keypoints.h5 -> verified.h5 -> database.db -> sparse/<k>/ -> submission.csv
"""

__version__ = "0.1.0"

# The package does not depend on one OpenCV distribution (see pyproject.toml): where none is installed, the
# command line says so in one line (pipeline.infra.invocation.OPENCV_HINT), and a module that needs it fails
# on ``import cv2``.
