"""IMC2025-style dataset of the synthetic scene: one flat folder mixing several scenes and distractor images.

``make_imc2025(DIR)`` writes::

    DIR/train/<dataset>/<16 hex digits>.png   views of n_scenes unrelated scenes plus single-view distractors
    DIR/train/train_labels.csv                dataset,scene,image,rotation_matrix,translation_vector
    DIR/train/train_thresholds.csv            dataset,scene,thresholds
    DIR/sample_submission.csv                 image_id,dataset,scene,image,... (only with sample_submission=True)

Every scene and every distractor has its own layout and textures (rng streams keyed by
``(seed, 2025, 0, k)`` and ``(seed, 2025, 1, j)``), so they share no texture; file names are drawn
from ``(seed, 2025, 2)`` and reveal nothing. Distractors are labelled ``outliers`` with nan poses;
thresholds are the camera-centre ones of :func:`pipeline.synth.files.centre_thresholds`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.metrics.imc2025 import NAN_ROTATION, NAN_TRANSLATION, OUTLIERS, SUBMISSION_COLUMNS
from pipeline.synth.files import (
    cells,
    centre_thresholds,
    check_options,
    merge_csv,
    remove_stale_images,
    write_png,
)
from pipeline.synth.geometry import SynthScene, TrainLabels, design_scene
from pipeline.synth.render import render_views

logger = logging.getLogger(__name__)

IMC2025_LABEL_COLUMNS = ["dataset", "scene", "image", "rotation_matrix", "translation_vector"]
IMC2025_THRESHOLD_COLUMNS = ["dataset", "scene", "thresholds"]
SAMPLE_SUBMISSION_COLUMNS = SUBMISSION_COLUMNS


@dataclass
class SynthDataset(TrainLabels):
    """An IMC2025-style synthetic dataset: its folder, the ground truth of each scene and the distractors."""

    root: Path
    dataset: str
    scenes: dict[str, SynthScene]
    outliers: list[str]

    @property
    def image_dir(self) -> Path:
        """The flat image folder ``root/train/<dataset>``."""
        return self.root / "train" / self.dataset

    @property
    def labels(self) -> dict[str, str]:
        """Scene of every image (``outliers`` for distractors), by file name."""
        out = {name: scene for scene, gt in self.scenes.items() for name in gt.names}
        out.update((name, OUTLIERS) for name in self.outliers)
        return out

    @property
    def sample_submission_csv(self) -> Path:
        """``root/sample_submission.csv`` (written only on request)."""
        return self.root / "sample_submission.csv"


def _neutral_names(rng: np.random.Generator, count: int) -> list[str]:
    """``count`` distinct random file names of 16 hex digits."""
    names: list[str] = []
    while len(names) < count:
        name = rng.bytes(8).hex() + ".png"
        if name not in names:
            names.append(name)
    return names


def make_imc2025(
    out_dir: str | Path,
    n_scenes: int = 3,
    n_distractors: int = 5,
    images_per_scene: int = 8,
    seed: int = 0,
    size: tuple[int, int] = (320, 240),
    dataset: str = "synthetic",
    *,
    sample_submission: bool = False,
    texture: str = "normal",
    rotate_views: Sequence[int] | Mapping[int, int] | float | None = None,
    cameras: int = 1,
    wide_baseline: bool | float = False,
) -> SynthDataset:
    """Render ``n_scenes`` unrelated scenes and ``n_distractors`` single views into one flat IMC2025 dataset.

    ``texture``, ``rotate_views``, ``cameras`` and ``wide_baseline`` apply to every scene as in
    :func:`pipeline.synth.make_scene`. Textures are coarser for small images (same look, less time).
    """
    if n_scenes < 1 or n_distractors < 0:
        raise ValueError(f"need n_scenes >= 1 and n_distractors >= 0, got {n_scenes} and {n_distractors}")
    check_options(images_per_scene, size, texture)
    root = Path(out_dir)
    size = (size[0], size[1])
    texel_scale = max(1.0, 640 / max(size))
    names = _neutral_names(np.random.default_rng([seed, 2025, 2]), n_scenes * images_per_scene + n_distractors)
    image_dir = root / "train" / dataset
    image_dir.mkdir(parents=True, exist_ok=True)

    scenes: dict[str, SynthScene] = {}
    for k in range(n_scenes):
        key = (seed, 2025, 0, k)
        planes, views = design_scene(key, images_per_scene, size, rotate_views=rotate_views, cameras=cameras,
                                     wide_baseline=wide_baseline, texel_scale=texel_scale)
        scene_names = names[k * images_per_scene : (k + 1) * images_per_scene]
        scenes[f"scene{k}"] = SynthScene.from_views(root, dataset, f"scene{k}", size, seed, scene_names, planes,
                                                     views, image_folder=image_dir)
        for name, image in zip(scene_names, render_views(key, planes, views, texture)):
            write_png(image_dir / name, image)
    outliers = names[n_scenes * images_per_scene :]
    for j, name in enumerate(outliers):
        key = (seed, 2025, 1, j)
        planes, views = design_scene(key, 1, size, texel_scale=texel_scale)
        write_png(image_dir / name, next(render_views(key, planes, views, texture)))
    remove_stale_images(image_dir, names)

    labels = [
        [dataset, scene, name, cells(gt.R[name]), cells(gt.t[name])]
        for scene, gt in scenes.items()
        for name in gt.names
    ]
    labels += [[dataset, OUTLIERS, name, NAN_ROTATION, NAN_TRANSLATION] for name in outliers]
    thresholds = [[dataset, scene, centre_thresholds(gt.rig_radius)] for scene, gt in scenes.items()]
    result = SynthDataset(root, dataset, scenes, outliers)
    merge_csv(result.labels_csv, IMC2025_LABEL_COLUMNS, labels, dataset)
    merge_csv(result.thresholds_csv, IMC2025_THRESHOLD_COLUMNS, thresholds, dataset)
    if sample_submission:
        identity, zero = cells(np.eye(3)), ";".join(["0"] * 3)
        rows = [[f"{dataset}_{name}", dataset, "cluster0", name, identity, zero] for name in sorted(names)]
        merge_csv(result.sample_submission_csv, SAMPLE_SUBMISSION_COLUMNS, rows, dataset)
    logger.info("synth: wrote %d scenes x %d views + %d distractors (%dx%d) to %s; labels %s, thresholds %s%s",
                n_scenes, images_per_scene, n_distractors, size[0], size[1], image_dir, result.labels_csv,
                result.thresholds_csv, f", sample submission {result.sample_submission_csv}" if sample_submission
                else "")
    return result
