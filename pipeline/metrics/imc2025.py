"""IMC 2025: scene clustering plus camera-centre registration, fused into one score.

Reimplements ``score()`` of the organisers' ``metric.py`` for one dataset: every GT scene is
greedily associated with the user cluster that holds most of its images (ties: higher mAA);
clusterness (precision) is ``sum overlap / sum |assigned cluster|``; the mAA (recall) counts
registered cameras over all GT scenes (thresholds after the first ``skip_top_thresholds``);
the dataset score is their harmonic mean. Images in the GT or user scene ``outliers`` are
never scored, and user ``outliers`` never enter the clusterness denominator.

Corner case kept from the original: the mAA denominator sums each GT scene's size as read from
the association table, which is 0 when the scene's best cluster is the user ``outliers`` column
(a scene none of whose images is in a real cluster, with ``outliers`` the first cluster in the
file), while its ``3`` minimal cameras are still subtracted; the official mAA (``maa``) can
then exceed 1. ``maa_kept`` is the same numerator over the denominator with every GT scene's
size kept, always in [0, 1].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.metrics.imc2024 import MIN_CAMERAS, mAA_on_cameras, register_by_horn

OUTLIERS = "outliers"  # the scene label of images that belong to no scene
NAN_ROTATION = ";".join(["nan"] * 9)  # the pose cells of an image given no pose
NAN_TRANSLATION = ";".join(["nan"] * 3)
SUBMISSION_COLUMNS = ["image_id", "dataset", "scene", "image", "rotation_matrix", "translation_vector"]
"""The scene / cluster label of images that belong to no scene."""
SKIP_TOP_THRESHOLDS = 2
"""The official metric ignores the two smallest thresholds."""


@dataclass(frozen=True)
class DatasetScore:
    """Result for one dataset: fused score, its mAA and clusterness parts, per-GT-scene details.

    ``maa`` is the official mAA; ``maa_kept`` the mAA with every GT scene's size kept in the
    denominator (they differ only in the corner case of the module docstring).
    """

    score: float
    maa: float
    clusterness: float
    scene_maa: dict[str, float] = field(default_factory=dict)
    scene_cluster: dict[str, str] = field(default_factory=dict)
    maa_kept: float = float("nan")


def fuse_score(maa: float, clusterness: float, combo_mode: str = "harmonic") -> float:
    """Combine mAA and clusterness: harmonic (official), geometric, arithmetic, or either alone."""
    if combo_mode == "harmonic":
        return 0.0 if maa + clusterness == 0 else 2.0 * maa * clusterness / (maa + clusterness)
    if combo_mode == "geometric":
        return float(np.sqrt(maa * clusterness))
    if combo_mode == "arithmetic":
        return 0.5 * (maa + clusterness)
    if combo_mode == "mAA":
        return maa
    if combo_mode == "clusterness":
        return clusterness
    raise ValueError(f"unknown combo_mode {combo_mode!r}")


def _unique_in_order(labels: Sequence[str]) -> list[str]:
    """Distinct labels in order of first appearance (the original's dict order)."""
    return list(dict.fromkeys(labels))


def score_dataset(
    gt_scenes: Sequence[str],
    gt_centres: np.ndarray,
    user_clusters: Sequence[str],
    user_centres: np.ndarray,
    thresholds: Mapping[str, np.ndarray],
    cluster_order: Sequence[str] | None = None,
    skip_top_thresholds: int = SKIP_TOP_THRESHOLDS,
    combo_mode: str = "harmonic",
) -> DatasetScore:
    """Score one dataset from aligned per-image arrays (GT image i <-> submission row i).

    ``gt_scenes``/``user_clusters`` label each image (``outliers`` allowed), centres are (N, 3)
    (non-finite user centres = unregistered), ``thresholds`` maps each GT scene to its centre
    thresholds (all the same length). ``cluster_order`` is the order the clusters first appear
    in the submission file (default: order of ``user_clusters``); it decides ties like the original.
    """
    gt_scenes = np.asarray(gt_scenes, dtype=object)
    user_clusters = np.asarray(user_clusters, dtype=object)
    gt_centres = np.asarray(gt_centres, dtype=np.float64).reshape(-1, 3)
    user_centres = np.asarray(user_centres, dtype=np.float64).reshape(-1, 3)
    if not len(gt_scenes) == len(user_clusters) == len(gt_centres) == len(user_centres):
        raise ValueError("gt_scenes, gt_centres, user_clusters and user_centres must be aligned")
    scenes = _unique_in_order(gt_scenes.tolist())
    clusters = list(cluster_order) if cluster_order is not None else _unique_in_order(user_clusters.tolist())
    if not clusters:
        raise ValueError("the submission has no images for this dataset")
    n_thresholds = {len(np.asarray(thresholds[s]).reshape(-1)) for s in scenes if s != OUTLIERS}
    if len(n_thresholds) > 1:
        raise ValueError(f"number of thresholds varies per scene: {sorted(n_thresholds)}")

    shape = (len(scenes), len(clusters))
    maa_table, overlap, gt_size, cluster_size = (np.zeros(shape) for _ in range(4))
    errors: dict[tuple[int, int], np.ndarray] = {}
    for i, scene in enumerate(scenes):
        in_scene = gt_scenes == scene
        for j, cluster in enumerate(clusters):
            if scene == OUTLIERS or cluster == OUTLIERS:
                continue
            ths = np.asarray(thresholds[scene], dtype=np.float64).reshape(-1)
            good = in_scene & (user_clusters == cluster)
            err = register_by_horn(user_centres[good], gt_centres[good], ths)
            errors[i, j] = err
            maa_table[i, j] = mAA_on_cameras(err, ths, int(in_scene.sum()), skip_top_thresholds)
            overlap[i, j] = good.sum()
            gt_size[i, j] = in_scene.sum()
            cluster_size[i, j] = np.sum(user_clusters == cluster)

    numerator, n_gt, n_gt_kept, scored_overlap, scored_size = 0.0, 0.0, 0.0, 0.0, 0.0
    scene_maa: dict[str, float] = {}
    scene_cluster: dict[str, str] = {}
    kept = 0
    for i, scene in enumerate(scenes):
        j = int(np.lexsort((-maa_table[i], -overlap[i]))[0])
        if scene == OUTLIERS:
            continue
        kept += 1
        scene_maa[scene] = float(maa_table[i, j])
        scene_cluster[scene] = clusters[j]
        scored_overlap += overlap[i, j]
        scored_size += cluster_size[i, j]
        n_gt += gt_size[i, j]  # 0 when the best cluster is the user outliers column (see the module docstring)
        n_gt_kept += np.sum(gt_scenes == scene)
        if (i, j) in errors:
            ths = np.asarray(thresholds[scene], dtype=np.float64).reshape(-1)
            ok = errors[i, j][:, skip_top_thresholds:] < ths[None, skip_top_thresholds:]
            numerator += np.sum(np.maximum(np.sum(ok, axis=0) - MIN_CAMERAS, 0))
    clusterness = 0.0 if scored_size == 0 else float(scored_overlap / scored_size)
    n_used = (n_thresholds.pop() - skip_top_thresholds) if n_thresholds else 0
    denominator = max(0.0, n_used * (n_gt - kept * MIN_CAMERAS))
    maa = 0.0 if denominator == 0 else float(numerator / denominator)
    denominator_kept = max(0.0, n_used * (n_gt_kept - kept * MIN_CAMERAS))
    maa_kept = 0.0 if denominator_kept == 0 else float(numerator / denominator_kept)
    return DatasetScore(fuse_score(maa, clusterness, combo_mode), maa, clusterness, scene_maa, scene_cluster,
                        maa_kept)
