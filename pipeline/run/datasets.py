"""One IMC2025 dataset: its folder reconstructed as one scene (or one per component), its models become clusters.

Per dataset, in ``WORK/<dataset>/``, with the IMC2025 profile (``configs/profiles/imc2025.yaml``) laid
over the config:

* ``all/``: the per-scene stages of :func:`pipeline.run.scene.reconstruct_scene` on every image of the
  folder, with ``mapping.multiple_models`` true and ``pairs.retrieval.connect`` false (each image still
  gets ``min_pairs_per_image`` partners);
* with ``imc2025.split_components``, ``all/`` stops after verification and each connected component
  of the verified graph (pairs with at least ``mapping.min_num_matches`` inliers, and at least
  ``max(min_cluster_size, min_model_size)`` images) is reconstructed on its own in ``component<k>/``
  (its matching starts from the dataset's matches file, so shared pairs are not matched again).

The models are clustered (:mod:`pipeline.imc2025.cluster`); a merged model is one cluster, models that
cannot be aligned stay separate clusters. The run loop over datasets, the submission and the time
budget are :mod:`pipeline.run.runner`'s.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import overlay_profile
from pipeline.imc2025.cluster import Clustering, cluster_models, graph_components
from pipeline.imc2025.layout import DatasetInput
from pipeline.io.models import load_models, poses_by_name
from pipeline.io.survey import read_survey
from pipeline.io.verified_h5 import read_inlier_counts
from pipeline.run.results import SceneResult
from pipeline.run.scene import reconstruct_scene
from pipeline.sfm.geometry import Pose
from pipeline.stages import BY_NAME, STAGES, TABLE, Context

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

    TABLE_HEAD = ("| dataset | images | pairs | verified | components | clusters (sizes) | outliers | time | notes |\n"
                  "|---|---:|---:|---:|---:|---|---:|---:|---|")

    @property
    def key(self) -> str:
        """The dataset's name (the unit key of a run)."""
        return self.dataset

    @property
    def partial(self) -> bool:
        """Whether a scene run of the dataset could not do all its work (time ran out, pairs failed)."""
        return any(s.partial for s in self.scenes)

    @property
    def finished(self) -> bool:
        """Whether the dataset was clustered: its rows are then this run's."""
        return self.clustering is not None and self.error is None

    def one_line(self) -> str:
        """The log line of the dataset: its clusters and outliers."""
        c = self.clustering
        if c is None:
            return "not clustered" + (f" ({self.error})" if self.error else "")
        return (f"{self.images} image(s) -> {len(c.clusters)} cluster(s) ({', '.join(map(str, c.sizes())) or 'none'}), "
                f"{len(c.outliers)} outlier(s) ({self.time:.1f}s)")

    def table_row(self) -> str:
        """The dataset's row of the summary table."""
        whole = self.scenes[0] if self.scenes else SceneResult(self.dataset)
        c = self.clustering
        sizes = f"{len(c.clusters)} ({', '.join(map(str, c.sizes()))})" if c else "-"
        note = self.error or ("; ".join(self.problems[:2]) if self.problems else "")
        return (f"| {self.dataset} | {self.images} | {whole.pairs} | {whole.pairs_verified} | "
                f"{'-' if self.components is None else self.components} | {sizes} | "
                f"{len(c.outliers) if c else '-'} | {self.time:.1f}s | {note} |")

    def degraded(self) -> str | None:
        """Why this dataset's rows are not a clustering of it (None when they are)."""
        if self.error:
            return f"{self.dataset}: failed ({self.error})"
        if self.clustering is None:
            return f"{self.dataset}: not clustered ({'; '.join(self.problems[:2]) or 'stopped early'})"
        if self.partial:
            return f"{self.dataset}: clustered, but a stage did not finish (time ran out or pairs failed); rerun the " \
                   "same command to do the rest"
        return None

    def to_json(self) -> dict:
        """A JSON-serialisable summary (without poses)."""
        c = self.clustering
        return {"dataset": self.dataset, "images": self.images, "components": self.components, "error": self.error,
                "time": round(self.time, 3), "kept_previous": self.kept_previous, "problems": self.problems,
                "clusters": c.sizes() if c else None, "outliers": len(c.outliers) if c else None,
                "scenes": [s.to_json() for s in self.scenes]}


def verified_components(whole_work: Path, conf: dict) -> tuple[list[list[str]], list[list[str]]]:
    """Connected components of a dataset's verified graph (``whole_work``: its ``all`` work folder, run
    up to verification), largest first, and those big enough to be mapped on their own."""
    names = sorted(read_survey(whole_work / "images.json"))
    edges = read_inlier_counts(whole_work / "verified.h5")
    components = graph_components(names, edges, int(conf["mapping"]["min_num_matches"]))
    smallest = max(int(conf["imc2025"]["min_cluster_size"]), int(conf["mapping"]["min_model_size"]))
    return components, [c for c in components if len(c) >= smallest]


def dataset_config(config: dict) -> dict:
    """The config of an IMC2025 dataset: ``config`` with the IMC2025 profile (``configs/profiles/imc2025.yaml``:
    several models kept, retrieval pairs not forced into one connected graph) laid over the keys it leaves
    at their defaults (a key the user set keeps the user's value)."""
    return overlay_profile(config, "imc2025")


def _reaches(stop_after: str | None, stage: str) -> bool:
    """Whether a run stopped after ``stop_after`` (None: not stopped) runs ``stage``."""
    return stop_after is None or STAGES.index(stop_after) >= STAGES.index(stage)


def _models(result: SceneResult, work: Path) -> list[dict[str, Pose]]:
    """Registered poses of every model a scene run produced (none when it did not map)."""
    if TABLE[-1].name not in result.status:
        return []
    return [poses_by_name(m) for m in load_models(work / TABLE[-1].output).values()]


def _seed_matches(whole_work: Path, work: Path) -> None:
    """Start a component's matching from the dataset's matches file: the pairs both have are not matched again
    (the matching stage resumes a file of the same matcher settings, pair by pair)."""
    name = BY_NAME["matches"].output
    source, target = whole_work / name, work / name
    if source.is_file() and not target.exists() and not target.with_name(target.name + ".partial").exists():
        work.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)


def reconstruct_dataset(data: DatasetInput, work: Path, config: dict, context: Context,
                        stop_after: str | None = None) -> DatasetResult:
    """Reconstruct one dataset folder in ``work`` and cluster its images (see the module docstring);
    ``context.deadline`` is the time budget's share of the dataset, shared by every scene run."""
    t0 = time.perf_counter()
    conf = dataset_config(config)
    context = Context(conf, context.matchers, context.deadline, context.work)
    result = DatasetResult(data.dataset, len(data.names))
    split = bool(conf["imc2025"]["split_components"]) and _reaches(stop_after, "database")
    whole_work = work / "all"
    whole = reconstruct_scene(data.scene(), whole_work, conf, context, "verification" if split else stop_after)
    result.scenes.append(whole)
    models = _models(whole, whole_work)
    if split and "verification" in whole.status:
        components, big = verified_components(whole_work, conf)
        result.components = len(components)
        smallest = max(int(conf["imc2025"]["min_cluster_size"]), int(conf["mapping"]["min_model_size"]))
        logger.info("%s: %d connected component(s) of the verified graph, %d with at least %d images: %s",
                    data.dataset, len(components), len(big), smallest, ", ".join(str(len(c)) for c in big) or "none")
        for k, names in enumerate(big):
            scene_work = work / f"component{k}"
            _seed_matches(whole_work, scene_work)
            res = reconstruct_scene(data.scene(f"component{k}", names), scene_work, conf, context, stop_after)
            result.scenes.append(res)
            models += _models(res, scene_work)
    if _reaches(stop_after, STAGES[-1]):
        result.clustering = cluster_models(data.names, models, int(conf["imc2025"]["min_cluster_size"]))
    result.time = time.perf_counter() - t0
    return result
