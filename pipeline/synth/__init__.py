"""Synthetic scene with exact ground truth, written in the Kaggle IMC2023 layout.

``python -m pipeline synth --out DIR`` renders N views of a textured, piecewise-planar scene
and writes::

    DIR/train/<dataset>/<scene>/images/0000.png ...   rendered views (PNG, lossless)
    DIR/train/<dataset>/<scene>/scene.json            planes + cameras, for load_scene()
    DIR/train/train_labels.csv                        dataset,scene,image_path,rotation_matrix,translation_vector
    DIR/train/train_thresholds.csv                    dataset,scene,thresholds,rotation_thresholds_deg,...
    DIR/train/calibration.csv                         dataset,scene,image_path,calibration_matrix,width,height

Rows of other (dataset, scene) pairs already in those CSVs are kept, so several scenes can share one DIR.

The scene: a textured ground plane, a central octagonal tower (3 m tall, which hides the far side
of the scene, so opposite views share almost nothing), a few small boxes around it, and a ring of
inward-facing perimeter walls as background. Every surface is a rectangle with its own
non-repeating procedural texture (multi-scale noise, blobs, stripes, glyphs).

Cameras look at the tower from a ring of radius about 6 m, 10 degrees apart along an arc for
fewer than 36 images (consecutive views overlap strongly) and evenly spread on the full ring
from 36 images on (so far-apart views do not overlap and pair retrieval matters).

Conventions (the same as IMC2023 and COLMAP's ``cam_from_world``):

* world -> camera: ``x_cam = R @ x_world + t`` (metres, world z axis up); camera centre ``-R.T @ t``.
* pixels: ``(u, v, 1) ~ K @ x_cam`` gives coordinates in which integer values are pixel
  *centres* (OpenCV convention; COLMAP's keypoints are these plus 0.5). K has the principal
  point at the image centre ``((W - 1) / 2, (H - 1) / 2)`` in this convention.
* rendering is exact per pixel centre: each rectangle's texture is mapped with its
  plane-induced homography (``cv2.warpPerspective``) and occlusion is resolved with a
  per-pixel inverse-depth buffer computed analytically from the ray/plane intersection.

Everything is drawn from ``numpy.random.default_rng`` streams keyed by the seed, so the same
arguments give byte-identical files.

Harder variants (keyword options of :func:`make_scene`, CLI flags; the defaults give the scene above):
``texture="low"`` (nearly textureless surfaces), ``rotate_views`` (views rolled by 90/180/270 degrees
about the optical axis: the image is ``np.rot90`` of the upright one and the pose rolls with it),
``cameras=N`` (N intrinsics groups, view i in group i % N, focal 1x down to 0.7x), ``wide_baseline``
(arc step 25 degrees instead of 10). :func:`make_imc2025` writes a flat IMC2025 dataset mixing
several unrelated scenes with single-view distractors (``python -m pipeline synth --imc2025``).

Package layout: :mod:`~pipeline.synth.geometry` (planes, layout, cameras), :mod:`~pipeline.synth.render`
(textures, rasteriser), :mod:`~pipeline.synth.files` (make_scene, load_scene and the IMC2023 files),
:mod:`~pipeline.synth.covisibility` (exact depth and covisibility), :mod:`~pipeline.synth.imc2025`
(the IMC2025 dataset writer); its command line is :mod:`pipeline.commands.synth`.
"""

from __future__ import annotations

from pipeline.synth.covisibility import covisible_pairs, render_depth
from pipeline.synth.files import (
    CALIBRATION_COLUMNS,
    LABEL_COLUMNS,
    THRESHOLD_COLUMNS,
    load_scene,
    make_scene,
)
from pipeline.synth.geometry import (
    ARC_STEP_DEG,
    FOCAL_GROUP_MIN,
    GROUND_HALF_M,
    RING_RADIUS_M,
    TEXEL_M,
    TOWER_HEIGHT_M,
    TOWER_RADIUS_M,
    WALL_HEIGHT_M,
    WALL_RADIUS_M,
    WIDE_ARC_STEP_DEG,
    Plane,
    SynthScene,
)
from pipeline.synth.imc2025 import (
    IMC2025_LABEL_COLUMNS,
    IMC2025_THRESHOLD_COLUMNS,
    OUTLIERS,
    SAMPLE_SUBMISSION_COLUMNS,
    SynthDataset,
    make_imc2025,
)
from pipeline.synth.render import TEXTURE_STYLES

__all__ = [
    "ARC_STEP_DEG", "CALIBRATION_COLUMNS", "FOCAL_GROUP_MIN", "GROUND_HALF_M", "IMC2025_LABEL_COLUMNS",
    "IMC2025_THRESHOLD_COLUMNS", "LABEL_COLUMNS", "OUTLIERS", "RING_RADIUS_M", "SAMPLE_SUBMISSION_COLUMNS",
    "TEXEL_M", "TEXTURE_STYLES", "THRESHOLD_COLUMNS", "TOWER_HEIGHT_M", "TOWER_RADIUS_M", "WALL_HEIGHT_M",
    "WALL_RADIUS_M", "WIDE_ARC_STEP_DEG", "Plane", "SynthDataset", "SynthScene", "covisible_pairs",
    "load_scene", "make_imc2025", "make_scene", "render_depth",
]
