"""Where each competition puts its ground truth, and scoring a submission against it.

* IMC2023: ``DIR/train/train_labels.csv`` and ``DIR/train/train_thresholds.csv`` (per scene rotation and
  translation thresholds); scored with the IMC2023 and IMC2024 metrics;
* IMC2024: ``DIR/train/train_labels.csv`` (``image_name``) and no thresholds file: the thresholds are
  the metric code's (:data:`pipeline.metrics.imc2024.SCENE_THRESHOLDS`); scored with the IMC2024 metric;
* IMC2025: ``DIR/train_labels.csv`` and ``DIR/train_thresholds.csv`` at the competition root (also
  accepted under ``DIR/train/``, where the synthetic datasets put them); scored with the IMC2025 metric.

A run is scored on the scenes (IMC2025: datasets) it ran that the labels hold, and on no other: the
labels are cut to them first (a test folder holding a copy of a train dataset, as a competitor
validates a notebook, is scored; real test data, which the train labels do not name, is not).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pipeline.infra.failures import InputError
from pipeline.io.limits import MAX_TABLE_BYTES, check_text_file
from pipeline.metrics.evaluate import evaluate
from pipeline.metrics.imc2024 import DEFAULT_THRESHOLDS, SCENE_THRESHOLDS
from pipeline.metrics.tables import TableError, read_poses

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Labels:
    """The label file of a run, its thresholds (a file, or a table built from the metric code) and the metrics."""

    labels: Path
    thresholds: Path | pd.DataFrame
    metrics: tuple[str, ...]


def find_labels(data: str | Path, kind: str) -> Labels | None:
    """The labels of a run on ``data`` of layout ``kind`` (imc2023 | imc2024 | imc2025 | folder), or None."""
    data = Path(data)
    train = data / "train"
    if kind == "imc2025":
        for folder in (data, train):
            if (folder / "train_labels.csv").is_file() and (folder / "train_thresholds.csv").is_file():
                return Labels(folder / "train_labels.csv", folder / "train_thresholds.csv", ("imc2025",))
        return None
    labels = train / "train_labels.csv"
    if not labels.is_file():
        return None
    if (train / "train_thresholds.csv").is_file():
        return Labels(labels, train / "train_thresholds.csv", ("imc2023", "imc2024"))
    if kind == "imc2024":
        return Labels(labels, imc2024_thresholds(labels), ("imc2024",))
    return None


def imc2024_thresholds(labels: Path) -> pd.DataFrame:
    """A thresholds table for every scene of an IMC2024 label file, from the metric code's values."""
    table = read_poses(labels, "labels")
    rows = sorted(set(zip(table.dataset.tolist(), table.scene.tolist())))
    unknown = sorted(s for _, s in rows if s not in SCENE_THRESHOLDS)
    if unknown:
        logger.info("IMC2024 thresholds: %s not in the metric's list, given its default %s", ", ".join(unknown),
                    list(DEFAULT_THRESHOLDS))
    return pd.DataFrame([{"dataset": d, "scene": s, "thresholds": ";".join(
        str(v) for v in SCENE_THRESHOLDS.get(s, DEFAULT_THRESHOLDS))} for d, s in rows])


def _only(table: pd.DataFrame, keys: set[str], by_dataset: bool) -> pd.DataFrame:
    key = table["dataset"] if by_dataset else table["dataset"] + "/" + table["scene"]
    return table[key.isin(keys)]


def score(found: Labels, submission: str | Path, keys: list[str], by_dataset: bool = False) -> dict[str, dict] | None:
    """Every metric's result for ``submission`` on the scenes ``keys`` (``dataset/scene``; IMC2025, with
    ``by_dataset``: datasets) that the labels hold (missing images count as unregistered); None when they
    hold none of them, or (with a warning) when the labels do not fit the data."""
    try:
        for table in (found.labels, found.thresholds):
            if not isinstance(table, pd.DataFrame):
                check_text_file(table, MAX_TABLE_BYTES, "labels file")
        labels = _only(pd.read_csv(found.labels, dtype=str, keep_default_na=False, encoding="utf-8-sig"), set(keys),
                       by_dataset)
        thresholds = found.thresholds if isinstance(found.thresholds, pd.DataFrame) else pd.read_csv(
            found.thresholds, dtype=str, keep_default_na=False, encoding="utf-8-sig")
        if labels.empty:
            return None
        thresholds = _only(thresholds, set(keys), by_dataset)
        return {m: evaluate(labels, thresholds, submission, metric=m, allow_missing=True) for m in found.metrics}
    except (TableError, InputError, ValueError, OSError, KeyError) as exc:
        logger.warning("could not score against the labels %s: %s", found.labels, exc)
        return None
