"""Scene clusters of one IMC2025 dataset: from SfM models, or from the verified pair graph.

Every model is a cluster; an image registered by several models goes to the largest of them (ties:
the model whose smallest image name comes first), and keeps that model's pose. Clusters with fewer
than ``min_cluster_size`` images, and images in no model, are ``outliers``. Clusters are named
``cluster0, cluster1, ...``: largest first, ties by smallest image name, so names are stable.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from pipeline.io.pairs_file import Pair
from pipeline.metrics.imc2025 import OUTLIERS
from pipeline.sfm.disjoint_sets import DisjointSets
from pipeline.sfm.geometry import Pose


@dataclass
class Clustering:
    """Clusters of a dataset (image names, largest first), its outliers, and the pose of each registered image."""

    clusters: list[list[str]]
    outliers: list[str]
    poses: dict[str, Pose]

    def labels(self) -> dict[str, str]:
        """Scene label of every image: ``cluster<k>`` or ``outliers``."""
        out = {n: OUTLIERS for n in self.outliers}
        out.update((n, f"cluster{k}") for k, names in enumerate(self.clusters) for n in names)
        return out

    def sizes(self) -> list[int]:
        """Number of images of each cluster."""
        return [len(c) for c in self.clusters]


def _by_size(groups: Iterable[Iterable[str]]) -> list[list[str]]:
    """Groups as sorted name lists, largest first, ties by smallest name (empty groups dropped)."""
    out = [sorted(g) for g in groups]
    return sorted((g for g in out if g), key=lambda g: (-len(g), g[0]))


def cluster_models(names: Iterable[str], models: list[Mapping[str, Pose]], min_cluster_size: int) -> Clustering:
    """Clusters from SfM models (each a map image name -> registered pose) for the images ``names``."""
    names = sorted(set(names))
    wanted = set(names)
    order = sorted(range(len(models)), key=lambda k: (-len(models[k]), min(models[k], default="")))
    owner: dict[str, int] = {}
    for k in order:
        for name in models[k]:
            if name in wanted:
                owner.setdefault(name, k)
    groups: dict[int, list[str]] = {}
    for name, k in owner.items():
        groups.setdefault(k, []).append(name)
    clusters = [g for g in _by_size(groups.values()) if len(g) >= min_cluster_size]
    clustered = {n for g in clusters for n in g}
    poses = {n: models[owner[n]][n] for n in sorted(clustered)}
    return Clustering(clusters, [n for n in names if n not in clustered], poses)


def graph_components(names: Iterable[str], edges: Mapping[Pair, int], min_weight: int) -> list[list[str]]:
    """Connected components of the graph on ``names`` with the edges of weight >= ``min_weight``,
    largest first (ties by smallest name); isolated images are components of one."""
    names = sorted(set(names))
    sets = DisjointSets(names)
    for (a, b), weight in sorted(edges.items()):
        if weight >= min_weight and a in sets and b in sets:
            sets.union(a, b)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(sets.find(n), []).append(n)
    return _by_size(groups.values())
