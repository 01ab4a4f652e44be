"""IMC2025 end to end: every dataset folder is reconstructed as one scene, its SfM models become clusters.

Per dataset, in ``WORK/<dataset>/``:

* ``all/``: the per-scene stages of :func:`pipeline.reconstruct.reconstruct_scene` on every image of the
  folder, with ``mapping.multiple_models`` true, ``mapping.min_model_size`` = ``imc2025.min_model_size``
  and ``pairs.retrieval.connect`` false (each image still gets ``min_pairs_per_image`` partners);
* with ``imc2025.split_components``, ``all/`` stops after verification and each connected component
  of the verified graph (pairs with at least ``mapping.min_num_matches`` inliers, and at least
  ``max(min_cluster_size, min_model_size)`` images) is reconstructed on its own in ``component<k>/``
  (its matching starts from the dataset's matches file, so shared pairs are not matched again).

The models are clustered (:mod:`pipeline.imc2025.cluster`) and the submission is rewritten after
every dataset; a rerun reuses every cached stage. A dataset the run does not finish (stopped early,
failed) keeps the clustered rows an earlier submission at ``out`` had for it, unless ``fresh``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from pipeline.atomic import write_text_atomic
from pipeline.config import deep_merge
from pipeline.evaluate import evaluate
from pipeline.failures import fatal_io_error
from pipeline.geometry import Pose
from pipeline.images import IMAGE_EXTENSIONS, read_survey
from pipeline.imc2025.cluster import OUTLIERS, Clustering, cluster_models, graph_components
from pipeline.imc2025.layout import DatasetInput, Imc2025Layout, detect_imc2025
from pipeline.imc2025.submission import Assigned, read_previous_imc2025, write_imc2025_submission
from pipeline.io.verified_h5 import read_inlier_counts
from pipeline.locks import run_lock
from pipeline.mapping import load_models, poses_by_name
from pipeline.matchers.provider import MatcherProvider
from pipeline.paths import check_removable, check_roots, inside, protected, remove_tree
from pipeline.reconstruct import reconstruct_scene, start_run
from pipeline.summary import STAGES, SceneResult

logger = logging.getLogger(__name__)


@dataclass
class DatasetResult:
    """What happened to one dataset: the scene runs (``all``, components), the clusters, problems."""

    dataset: str
    images: int
    scenes: list[SceneResult] = field(default_factory=list)
    components: int | None = None  # connected components of the verified graph (split_components only)
    error: str | None = None
    time: float = 0.0
    kept_previous: int = 0  # clustered rows kept from an earlier submission (dataset not finished)
    clustering: Clustering | None = field(default=None, repr=False)  # None: not finished

    @property
    def problems(self) -> list[str]:
        """Every problem its scene runs reported, once each."""
        return list(dict.fromkeys(p for s in self.scenes for p in s.problems))

    def degraded(self) -> str | None:
        """Why this dataset's rows are not a clustering of it (None when they are)."""
        if self.error:
            return f"{self.dataset}: failed ({self.error})"
        if self.clustering is None:
            return f"{self.dataset}: not clustered ({'; '.join(self.problems[:2]) or 'stopped early'})"
        return None

    def to_json(self) -> dict:
        """A JSON-serialisable summary (without poses)."""
        c = self.clustering
        return {"dataset": self.dataset, "images": self.images, "components": self.components, "error": self.error,
                "time": round(self.time, 3), "kept_previous": self.kept_previous, "problems": self.problems,
                "clusters": c.sizes() if c else None, "outliers": len(c.outliers) if c else None,
                "scenes": [s.to_json() for s in self.scenes]}


@dataclass
class Imc2025Summary:
    """Everything an IMC2025 run did: the layout, the matcher (and any fallback), per-dataset results."""

    layout: str
    split: str
    matcher: str
    matcher_fallback: str | None
    submission: str
    datasets: list[DatasetResult]
    total_time: float = 0.0

    def degraded(self) -> list[str]:
        """One line per dataset whose rows are not this run's clustering of it."""
        return [line for d in self.datasets if (line := d.degraded())]

    def to_json(self) -> dict:
        """A JSON-serialisable form for ``summary.json``."""
        return {"layout": self.layout, "split": self.split, "matcher": self.matcher,
                "matcher_fallback": self.matcher_fallback, "submission": self.submission,
                "total_time": round(self.total_time, 3), "datasets": [d.to_json() for d in self.datasets]}

    def table(self) -> str:
        """The per-dataset summary as a Markdown table."""
        lines = ["| dataset | images | pairs | verified | components | clusters (sizes) | outliers | time | notes |",
                 "|---|---:|---:|---:|---:|---|---:|---:|---|"]
        for d in self.datasets:
            whole = d.scenes[0] if d.scenes else SceneResult(d.dataset)
            c = d.clustering
            sizes = f"{len(c.clusters)} ({', '.join(map(str, c.sizes()))})" if c else "-"
            note = d.error or ("; ".join(d.problems[:2]) if d.problems else "")
            lines.append(f"| {d.dataset} | {d.images} | {whole.pairs} | {whole.pairs_verified} | "
                         f"{'-' if d.components is None else d.components} | {sizes} | "
                         f"{len(c.outliers) if c else '-'} | {d.time:.1f}s | {note} |")
        return "\n".join(lines)


def verified_components(whole_work: Path, conf: dict) -> tuple[list[list[str]], list[list[str]]]:
    """Connected components of a dataset's verified graph (``whole_work``: its ``all`` work folder, run
    up to verification), largest first, and those big enough to be mapped on their own."""
    names = sorted(read_survey(whole_work / "images.json"))
    edges = read_inlier_counts(whole_work / "verified.h5")
    components = graph_components(names, edges, int(conf["mapping"]["min_num_matches"]))
    smallest = max(int(conf["imc2025"]["min_cluster_size"]), int(conf["imc2025"]["min_model_size"]))
    return components, [c for c in components if len(c) >= smallest]


def dataset_config(config: dict) -> dict:
    """The config of an IMC2025 dataset: several models kept (at least ``imc2025.min_model_size`` images each),
    retrieval pairs not forced into one connected graph."""
    return deep_merge(config, {"pairs": {"retrieval": {"connect": False}},
                               "mapping": {"multiple_models": True,
                                           "min_model_size": int(config["imc2025"]["min_model_size"])}})


def _reaches(stop_after: str | None, stage: str) -> bool:
    """Whether a run stopped after ``stop_after`` (None: not stopped) runs ``stage``."""
    return stop_after is None or STAGES.index(stop_after) >= STAGES.index(stage)


def _models(result: SceneResult, work: Path) -> list[dict[str, Pose]]:
    """Registered poses of every model a scene run produced (none when it did not map)."""
    if "mapping" not in result.status:
        return []
    return [poses_by_name(m) for m in load_models(work / "sparse").values()]


def _seed_matches(whole: SceneResult, whole_work: Path, work: Path) -> None:
    """Start a component's matching from the dataset's matches file: the pairs both have are not matched again
    (the matching stage resumes a file of the same matcher settings, pair by pair)."""
    name = whole.files.get("matches")
    if name is None:
        return
    source, target = whole_work / name, work / name
    if source.is_file() and not target.exists() and not target.with_name(target.name + ".partial").exists():
        work.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)


def reconstruct_dataset(data: DatasetInput, work: Path, config: dict, matchers: MatcherProvider,
                        stop_after: str | None = None) -> DatasetResult:
    """Reconstruct one dataset folder in ``work`` and cluster its images (see the module docstring)."""
    t0 = time.perf_counter()
    conf = dataset_config(config)
    result = DatasetResult(data.dataset, len(data.names))
    split = bool(conf["imc2025"]["split_components"]) and _reaches(stop_after, "database")
    whole_work = work / "all"
    whole = reconstruct_scene(data.scene(), whole_work, conf, matchers, "verification" if split else stop_after)
    result.scenes.append(whole)
    models = _models(whole, whole_work)
    if split and "verification" in whole.status:
        components, big = verified_components(whole_work, conf)
        result.components = len(components)
        smallest = max(int(conf["imc2025"]["min_cluster_size"]), int(conf["imc2025"]["min_model_size"]))
        logger.info("%s: %d connected component(s) of the verified graph, %d with at least %d images: %s",
                    data.dataset, len(components), len(big), smallest, ", ".join(str(len(c)) for c in big) or "none")
        for k, names in enumerate(big):
            scene_work = work / f"component{k}"
            _seed_matches(whole, whole_work, scene_work)
            res = reconstruct_scene(data.scene(f"component{k}", names), scene_work, conf, matchers, stop_after)
            result.scenes.append(res)
            models += _models(res, scene_work)
    if _reaches(stop_after, "mapping"):
        result.clustering = cluster_models(data.names, models, int(conf["imc2025"]["min_cluster_size"]))
    result.time = time.perf_counter() - t0
    return result


def _merge(assigned: Assigned, data: DatasetInput, result: DatasetResult) -> None:
    """Replace a dataset's rows by its clusters when it was finished; otherwise keep the earlier rows (and say so)."""
    keys = {(data.dataset, r.name) for r in data.rows}
    if result.clustering is None:
        result.kept_previous = sum(k in assigned for k in keys)
        if result.kept_previous:
            logger.warning("dataset %s was not finished: keeping its %d clustered row(s) from the earlier submission",
                           data.dataset, result.kept_previous)
        return
    for k in keys:
        assigned.pop(k, None)
    for name, label in result.clustering.labels().items():
        if label != OUTLIERS:
            assigned[(data.dataset, name)] = (label, result.clustering.poses.get(name))


def run_imc2025(data: str | Path, out: str | Path, config: dict, work: str | Path = "work",
                datasets: list[str] | None = None, split: str | None = None, stop_after: str | None = None,
                fresh: bool = False) -> Imc2025Summary:
    """Cluster and reconstruct every dataset of the IMC2025 folder ``data`` and write the submission ``out``.

    ``datasets`` keeps only these datasets; ``fresh`` ignores an earlier submission at ``out`` and clears
    each dataset's cached stages first.
    """
    t0 = time.perf_counter()
    work, out, data = Path(work), Path(out), Path(data)
    with contextlib.ExitStack() as held:
        held.enter_context(run_lock(work))
        layout: Imc2025Layout = detect_imc2025(data, split, datasets)
        logger.info("found %s", layout.describe())
        check_roots(data, work, out, IMAGE_EXTENSIONS)
        folders = {d.dataset: inside(work, d.dataset, what=f"the work folder of dataset {d.dataset}")
                   for d in layout.datasets}
        guarded = protected(data, work, [d.image_dir for d in layout.datasets])
        for folder in folders.values() if fresh else ():
            check_removable(folder, work, guarded)
        held.enter_context(run_lock(work, out))  # the submission's lock, once --out is known to be safe
        matchers = start_run(config, work)
        # Kept until each dataset is redone (with fresh too): a killed rerun never leaves fewer rows than before.
        assigned: Assigned = read_previous_imc2025(out, layout.rows)
        if assigned:
            logger.info("%s: keeping its %d clustered row(s) until their datasets are redone", out, len(assigned))
        write_imc2025_submission(out, layout.rows, assigned)
        results = []
        for data_in in tqdm(layout.datasets, desc="datasets", unit="dataset", leave=False):
            logger.info("dataset %s: %d image(s)", data_in.dataset, len(data_in.names))
            dataset_work = folders[data_in.dataset]
            if fresh:
                remove_tree(dataset_work, work, protect=guarded)
            try:
                res = reconstruct_dataset(data_in, dataset_work, config, matchers, stop_after)
            except Exception as exc:  # one broken dataset must not cost the others their rows
                if fatal_io_error(exc):
                    raise
                logger.error("dataset %s failed: %s", data_in.dataset, exc)
                logger.debug("%s", traceback.format_exc())
                res = DatasetResult(data_in.dataset, len(data_in.names), error=f"{type(exc).__name__}: {exc}")
            _merge(assigned, data_in, res)
            results.append(res)
            write_imc2025_submission(out, layout.rows, assigned)
            if res.clustering is not None:
                logger.info("dataset %s: %d image(s) -> %d cluster(s) (%s), %d outlier(s) (%.1fs)", res.dataset,
                            res.images, len(res.clustering.clusters), ", ".join(map(str, res.clustering.sizes())) or "none",
                            len(res.clustering.outliers), res.time)
        summary = Imc2025Summary(layout.describe(), layout.split, matchers.name, matchers.fallback, str(out), results,
                                 time.perf_counter() - t0)
        write_text_atomic(work / "summary.json", json.dumps(summary.to_json(), indent=1, sort_keys=True))
    return summary


def report(summary: Imc2025Summary, data: str | Path) -> str:
    """The printed summary: the per-dataset table and, on labelled train data, the IMC2025 score per dataset."""
    lines = [summary.table()]
    if summary.matcher_fallback:
        lines.append(f"\nNOTE: {summary.matcher_fallback}")
    folder = Path(data) / "train"
    labels, thresholds = folder / "train_labels.csv", folder / "train_thresholds.csv"
    finished = [d.dataset for d in summary.datasets if d.clustering is not None]
    if summary.split == "train" and finished and labels.is_file() and thresholds.is_file():
        try:
            scores = evaluate(labels, thresholds, summary.submission, metric="imc2025", allow_missing=True)
        except ValueError as exc:  # labels that do not fit the data: report, but the run itself succeeded
            logger.warning("could not score against the train labels: %s", exc)
        else:
            lines += ["", "| dataset | IMC2025 score | mAA | clusterness |", "|---|---:|---:|---:|"]
            lines += [f"| {d} | {scores['datasets'][d]:.4f} | {scores['maa'][d]:.4f} | {scores['clusterness'][d]:.4f} |"
                      for d in finished if d in scores["datasets"]]
    lines.append(f"\nsubmission: {summary.submission} ({summary.total_time:.1f}s)")
    return "\n".join(lines)
