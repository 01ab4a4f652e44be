"""``python -m pipeline evaluate``: score an IMC submission against labels with the IMC2023/2024/2025 metric.

Labels and submission rows are matched per (dataset, scene) by ``pipeline.metrics.tables.image_key``
(IMC2025: per dataset, as the submission's scene is a cluster label). The mean is the
leaderboard's: over the scenes of a dataset, then over datasets (IMC2025: per-dataset scores
in [0, 1]; the leaderboard shows 100 times their mean).
"""

from __future__ import annotations

import logging

import numpy as np

from pipeline.metrics import imc2023, imc2024, imc2025
from pipeline.metrics.rotations import ROTATION_TOLERANCE, camera_centres, pose_problems
from pipeline.metrics.tables import (
    PoseTable,
    SceneThresholds,
    TableError,
    TableSource,
    image_key,
    read_poses,
    read_thresholds,
)

LOG = logging.getLogger(__name__)
METRICS = ("imc2023", "imc2024", "imc2025")
FIRST_FEW = 3
"""How many images a warning names before '... and N more'."""


def _index(table: PoseTable, rows: np.ndarray, keys: list[str]) -> dict[str, int]:
    """Map image key -> row, refusing an image listed twice."""
    out: dict[str, int] = {}
    for row, key in zip(rows, keys):
        if key in out:
            raise TableError(f"{table.name}, line {table.line[row]}: image '{table.image[row]}' is listed twice "
                             f"(first on line {table.line[out[key]]})")
        out[key] = int(row)
    return out


def _scene_thresholds(thresholds: dict[tuple[str, str], SceneThresholds], name: str, dataset: str, scene: str,
                      field: str) -> SceneThresholds:
    """The thresholds of one scene, refusing a scene without them or without the metric's column."""
    found = thresholds.get((dataset, scene))
    if found is None:
        raise TableError(f"{name}: no thresholds for scene {dataset}/{scene}")
    if getattr(found, field) is None:
        column = "thresholds" if field == "centre_m" else "rotation_thresholds_deg/translation_thresholds_m"
        raise TableError(f"{name}: column {column!r} is needed for this metric (scene {dataset}/{scene})")
    return found


def _first_few(names: list[str], limit: int = FIRST_FEW) -> str:
    """The first ``limit`` entries, comma-separated, and how many more there are."""
    more = len(names) - limit
    return ", ".join(names[:limit]) + (f" and {more} more" if more > 0 else "")


class _Missing:
    """GT images absent from the submission, gathered over scenes for one warning line per file."""

    def __init__(self) -> None:
        self.images: list[str] = []

    def add(self, gt: PoseTable, rows: np.ndarray) -> None:
        """Record the GT rows ``rows`` as missing."""
        self.images += [f"'{gt.image[r]}' ({gt.dataset[r]}/{gt.scene[r]})" for r in rows]

    def warn(self, sub: PoseTable) -> None:
        """Log one warning line naming the first few missing images (nothing when none is missing)."""
        if self.images:
            LOG.warning("%s: %d GT image(s) missing from the submission, scored as unregistered (--allow-missing): %s",
                        sub.name, len(self.images), _first_few(self.images))


def _aligned_poses(gt: PoseTable, sub: PoseTable, gt_rows: np.ndarray, sub_rows: np.ndarray, dataset: str,
                   scene: str | None, usable: np.ndarray, missing: _Missing | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Submission poses aligned with the GT rows (NaN where unregistered) and their submission rows (-1: missing).

    A GT image missing from the submission is an error when ``missing`` is None, else recorded
    there and unregistered; a submission pose outside ``usable`` (see ``pose_problems``) is unregistered.
    """
    gt_keys = [image_key(gt.image[r], dataset, scene) for r in gt_rows]
    _index(gt, gt_rows, gt_keys)
    found = _index(sub, sub_rows, [image_key(sub.image[r], dataset, scene) for r in sub_rows])
    rows = np.array([found.get(k, -1) for k in gt_keys], dtype=np.int64)
    present = rows >= 0
    if not present.all():
        if missing is None:
            first = gt_rows[np.argmin(present)]
            where = f"{dataset}/{scene}" if scene is not None else f"dataset {dataset}"
            raise TableError(f"{sub.name}: image '{gt.image[first]}' of {dataset}/{gt.scene[first]} "
                             f"({gt.name}, line {gt.line[first]}) is missing from the submission "
                             f"({int((~present).sum())} of the {len(rows)} GT images of {where} are missing; "
                             f"--allow-missing scores missing images as unregistered)")
        missing.add(gt, gt_rows[~present])
    registered = present.copy()
    registered[present] = usable[rows[present]]
    R = np.full((len(rows), 3, 3), np.nan)
    t = np.full((len(rows), 3), np.nan)
    R[registered], t[registered] = sub.R[rows[registered]], sub.t[rows[registered]]
    extra = len(found) - int(present.sum())
    if extra:
        LOG.warning("%s: %d image(s) of %s are not in the labels and are ignored", sub.name, extra,
                    f"{dataset}/{scene}" if scene else dataset)
    return R, t, rows


def _usable_poses(sub: PoseTable, metric: str) -> np.ndarray:
    """Mask of the submission rows whose pose can be scored; one warning line for the others.

    Non-finite poses (IMC2025's official way to write an unregistered image) and matrices that
    are not rotations (``pose_problems``) are scored as unregistered.
    """
    non_finite, not_rotation = pose_problems(sub.R, sub.t)
    bad = np.flatnonzero(non_finite | not_rotation)
    if len(bad):
        parts = []
        if non_finite.any():
            parts.append(f"{int(non_finite.sum())} " + ("unregistered (non-finite) pose(s)" if metric == "imc2025"
                                                        else "pose(s) with a non-finite value"))
        if not_rotation.any():
            parts.append(f"{int(not_rotation.sum())} rotation matrix(es) that are not rotations "
                         f"(||R R^T - I|| > {ROTATION_TOLERANCE:g} or det(R) < 0)")
        names = [f"'{sub.image[r]}' (line {sub.line[r]}{', non-finite' if non_finite[r] else ', not a rotation'})"
                 for r in bad]
        LOG.warning("%s: %s, scored as unregistered: %s", sub.name, " and ".join(parts), _first_few(names))
    return ~(non_finite | not_rotation)


def _warn_unlabelled(gt: PoseTable, sub: PoseTable, metric: str) -> None:
    """One warning for the submission's scenes (IMC2025: datasets) that have no labels: they are not scored,
    by every metric alike (images of a labelled scene that are not in its labels are warned per scene)."""
    if metric == "imc2025":
        extra = sorted(set(sub.dataset.tolist()) - set(gt.dataset.tolist()))
        what = "dataset(s)"
    else:
        extra = sorted(f"{d}/{s}" for d, s in set(zip(sub.dataset.tolist(), sub.scene.tolist()))
                       - set(zip(gt.dataset.tolist(), gt.scene.tolist())))
        what = "scene(s)"
    if extra:
        LOG.warning("%s: %d %s not in the labels %s, not scored: %s", sub.name, len(extra), what, gt.name,
                    _first_few(extra))


def _check_labels(gt: PoseTable, metric: str) -> None:
    """Refuse a GT pose that is not finite or not a rotation (IMC2025: except images labelled ``outliers``)."""
    non_finite, not_rotation = pose_problems(gt.R, gt.t)
    bad = non_finite | not_rotation
    if metric == "imc2025":
        bad &= gt.scene != imc2025.OUTLIERS
    if bad.any():
        row = int(np.argmax(bad))
        problem = ("has a non-finite value" if non_finite[row] else
                   f"is not a rotation (||R R^T - I|| > {ROTATION_TOLERANCE:g} or det(R) < 0)")
        raise TableError(f"{gt.name}, line {gt.line[row]}: the GT pose of image '{gt.image[row]}' {problem} "
                         f"({int(bad.sum())} such GT pose(s))")


def _scene_groups(table: PoseTable) -> dict[tuple[str, str], np.ndarray]:
    """Rows of each (dataset, scene), in file order."""
    groups: dict[tuple[str, str], list[int]] = {}
    for row, key in enumerate(zip(table.dataset, table.scene)):
        groups.setdefault(key, []).append(row)
    return {k: np.asarray(v) for k, v in groups.items()}


def _dataset_means(scenes: dict[str, float]) -> dict[str, float]:
    """Mean score of each dataset over its ``"dataset/scene"`` entries."""
    per: dict[str, list[float]] = {}
    for key, value in scenes.items():
        per.setdefault(key.split("/", 1)[0], []).append(value)
    return {d: float(np.mean(v)) for d, v in per.items()}


def _evaluate_per_scene(gt: PoseTable, sub: PoseTable, thresholds: dict[tuple[str, str], SceneThresholds],
                        th_name: str, metric: str, usable: np.ndarray, missing: _Missing | None) -> dict[str, float]:
    """IMC2023 / IMC2024 score of every labelled scene, keyed ``"dataset/scene"``."""
    sub_groups = _scene_groups(sub)
    scenes: dict[str, float] = {}
    for (dataset, scene), gt_rows in _scene_groups(gt).items():
        sub_rows = sub_groups.get((dataset, scene), np.zeros(0, dtype=np.int64))
        if metric == "imc2023":
            th = _scene_thresholds(thresholds, th_name, dataset, scene, "rotation_deg")
            R, t, _ = _aligned_poses(gt, sub, gt_rows, sub_rows, dataset, scene, usable, missing)
            value = imc2023.score_scene(gt.R[gt_rows], gt.t[gt_rows], R, t, th.rotation_deg, th.translation_m)
        else:
            th = _scene_thresholds(thresholds, th_name, dataset, scene, "centre_m")
            order = np.argsort([gt.image[r] for r in gt_rows], kind="stable")  # the official sorts by image path
            gt_rows = gt_rows[order]
            R, t, _ = _aligned_poses(gt, sub, gt_rows, sub_rows, dataset, scene, usable, missing)
            value = imc2024.score_scene(gt.R[gt_rows], gt.t[gt_rows], R, t, th.centre_m)
        scenes[f"{dataset}/{scene}"] = value
        LOG.info("%s %s/%s: %.4f", metric, dataset, scene, value)
    return scenes


def _evaluate_clusters(gt: PoseTable, sub: PoseTable, thresholds: dict[tuple[str, str], SceneThresholds],
                       th_name: str, usable: np.ndarray, missing: _Missing | None) -> dict:
    """IMC2025 score of every labelled dataset: its mAA (official, size kept), clusterness, per-GT-scene mAA."""
    counts = {len(v.centre_m) for v in thresholds.values() if v.centre_m is not None}
    if len(counts) > 1:
        raise TableError(f"{th_name}: the number of 'thresholds' varies per scene ({sorted(counts)})")
    if counts and min(counts) <= imc2025.SKIP_TOP_THRESHOLDS:
        raise TableError(f"{th_name}: imc2025 needs more than {imc2025.SKIP_TOP_THRESHOLDS} 'thresholds' per scene "
                         f"(the first {imc2025.SKIP_TOP_THRESHOLDS} are skipped), got {min(counts)}")
    datasets, scenes, clusterness, maa, maa_kept = {}, {}, {}, {}, {}
    for dataset in dict.fromkeys(gt.dataset.tolist()):
        gt_rows = np.flatnonzero(gt.dataset == dataset)
        sub_rows = np.flatnonzero(sub.dataset == dataset)
        if len(sub_rows) == 0 and missing is None:
            raise TableError(f"{sub.name}: dataset '{dataset}' is missing from the submission "
                             f"({len(gt_rows)} GT image(s); --allow-missing scores missing images as unregistered)")
        R, t, rows = _aligned_poses(gt, sub, gt_rows, sub_rows, dataset, None, usable, missing)
        clusters = np.where(rows >= 0, sub.scene[np.maximum(rows, 0)] if len(sub) else "", imc2025.OUTLIERS)
        gt_scenes = gt.scene[gt_rows]
        th = {s: _scene_thresholds(thresholds, th_name, dataset, s, "centre_m").centre_m
              for s in dict.fromkeys(gt_scenes.tolist()) if s != imc2025.OUTLIERS}
        order = list(dict.fromkeys(sub.scene[sub_rows].tolist()))
        if (rows < 0).any() and imc2025.OUTLIERS not in order:
            order.append(imc2025.OUTLIERS)
        result = imc2025.score_dataset(gt_scenes, camera_centres(gt.R[gt_rows], gt.t[gt_rows]), clusters,
                                       camera_centres(R, t), th, cluster_order=order)
        datasets[dataset], clusterness[dataset] = result.score, result.clusterness
        maa[dataset], maa_kept[dataset] = result.maa, result.maa_kept
        scenes.update({f"{dataset}/{s}": v for s, v in result.scene_maa.items()})
        LOG.info("imc2025 %s: score %.4f (mAA %.4f, mAA size kept %.4f, clusterness %.4f)", dataset, result.score,
                 result.maa, result.maa_kept, result.clusterness)
    return {"datasets": datasets, "scenes": scenes, "clusterness": clusterness, "maa": maa, "maa_kept": maa_kept}


def evaluate(labels: TableSource, thresholds: TableSource, submission: TableSource, metric: str = "imc2023",
             allow_missing: bool = False) -> dict:
    """Score ``submission`` against ``labels`` (paths or DataFrames); returns the JSON-able result.

    Keys: ``metric``, ``mean`` (over datasets of the mean over their scenes), ``datasets``,
    ``scenes`` (``"dataset/scene"``); imc2025 adds per-dataset ``clusterness``, ``maa`` (official)
    and ``maa_kept`` (every GT scene's size kept in the mAA denominator, see
    ``pipeline.metrics.imc2025``), and its ``scenes`` are the per-GT-scene mAA of the associated
    cluster. A GT image missing from the submission raises ``TableError`` unless ``allow_missing``
    (then it is unregistered, with one warning per file); a submission pose that is non-finite or
    not a rotation is unregistered (one warning per file). Raises ``TableError`` on unusable input.
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of {', '.join(METRICS)}")
    gt = read_poses(labels, "labels")
    sub = read_poses(submission, "submission")
    th, th_name = read_thresholds(thresholds)
    if len(gt) == 0:
        raise TableError(f"{gt.name}: no labelled images")
    _check_labels(gt, metric)
    usable = _usable_poses(sub, metric)
    _warn_unlabelled(gt, sub, metric)
    missing = _Missing() if allow_missing else None
    if metric == "imc2025":
        result = _evaluate_clusters(gt, sub, th, th_name, usable, missing)
    else:
        scenes = _evaluate_per_scene(gt, sub, th, th_name, metric, usable, missing)
        result = {"datasets": _dataset_means(scenes), "scenes": scenes}
    if missing is not None:
        missing.warn(sub)
    return {"metric": metric, "mean": float(np.mean(list(result["datasets"].values()))), **result}


def format_table(result: dict) -> str:
    """Markdown table of the per-scene scores, the per-dataset means and the overall mean."""
    lines = [f"| dataset | scene | {result['metric']} |", "|---|---|---:|"]
    for key, value in result["scenes"].items():
        dataset, scene = key.split("/", 1)
        lines.append(f"| {dataset} | {scene} | {value:.4f} |")
    for dataset, value in result["datasets"].items():
        extra = ""
        if "clusterness" in result:
            extra = (f" (mAA {result['maa'][dataset]:.4f}, mAA (size kept) {result['maa_kept'][dataset]:.4f}, "
                     f"clusterness {result['clusterness'][dataset]:.4f})")
        lines.append(f"| {dataset} | **mean**{extra} | {value:.4f} |")
    lines.append(f"| **all** | **mean over datasets** | **{result['mean']:.4f}** |")
    return "\n".join(lines)
