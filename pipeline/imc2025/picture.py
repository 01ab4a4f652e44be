"""Picture of one IMC2025 dataset: its verified match graph, images coloured by cluster, outliers in grey.

Each cluster's images sit on a small circle of their own (clusters on a grid, largest first), the
outliers on a row below; an edge is a verified pair, its width growing with the inlier count, in the
cluster's colour inside a cluster and dashed grey across clusters or to an outlier.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.imc2025.cluster import OUTLIERS
from pipeline.io.pairs_file import Pair
from pipeline.io.verified_h5 import read_inlier_counts
from pipeline.outputs.visualize import finish_figure, pyplot

if TYPE_CHECKING:
    from matplotlib.axes import Axes


def _positions(labels: Mapping[str, str]) -> dict[str, np.ndarray]:
    """2-D position of every image: clusters on a grid of circles, outliers on a row below them."""
    groups: dict[str, list[str]] = {}
    for name in sorted(labels):
        groups.setdefault(labels[name], []).append(name)
    clusters = sorted((g for g in groups if g != OUTLIERS), key=lambda g: (-len(groups[g]), groups[g][0]))
    columns = max(1, int(np.ceil(np.sqrt(len(clusters)))))
    pos: dict[str, np.ndarray] = {}
    for k, label in enumerate(clusters):
        centre = np.array([k % columns, -(k // columns)], dtype=np.float64) * 3.0
        names = groups[label]
        radius = 0.3 + 0.15 * np.sqrt(len(names))
        for i, name in enumerate(names):
            a = 2 * np.pi * i / len(names)
            pos[name] = centre + radius * np.array([np.cos(a), np.sin(a)])
    below = -3.0 * ((len(clusters) - 1) // columns) - 2.0 if clusters else 0.0
    outliers = groups.get(OUTLIERS, [])
    width = max(3.0 * (columns - 1), 1.0)
    for i, name in enumerate(outliers):
        pos[name] = np.array([width * i / max(1, len(outliers) - 1), below])
    return pos


def draw_cluster_graph(edges: Mapping[Pair, int], labels: Mapping[str, str], path_or_ax: str | Path | Axes,
                       title: str | None = None) -> Path | None:
    """Draw the match graph (``edges``: pair -> inliers) of the images of ``labels`` (name -> cluster or
    ``outliers``). Saves a PNG and returns its path when ``path_or_ax`` is a path, else draws into that Axes."""
    plt = pyplot()
    pos = _positions(labels)
    clusters = sorted({c for c in labels.values() if c != OUTLIERS}, key=lambda c: (len(c), c))
    cmap = plt.get_cmap("tab10" if len(clusters) <= 10 else "tab20")
    colour = {c: cmap(k % cmap.N) for k, c in enumerate(clusters)}
    colour[OUTLIERS] = (0.55, 0.55, 0.55, 1.0)
    fig = None
    if isinstance(path_or_ax, (str, Path)):
        fig, ax = plt.subplots(figsize=(8, 7))
    else:
        ax = path_or_ax
    top = max(edges.values(), default=1)
    for (a, b), inliers in sorted(edges.items()):
        if a not in pos or b not in pos:
            continue
        same = labels[a] == labels[b] != OUTLIERS
        ax.plot([pos[a][0], pos[b][0]], [pos[a][1], pos[b][1]], color=colour[labels[a]] if same else "0.6",
                linestyle="-" if same else "--", alpha=0.6 if same else 0.5,
                linewidth=0.4 + 2.0 * np.log1p(inliers) / np.log1p(top), zorder=1)
    for label in [*clusters, OUTLIERS]:
        names = [n for n in sorted(labels) if labels[n] == label]
        if names:
            xy = np.array([pos[n] for n in names])
            ax.scatter(xy[:, 0], xy[:, 1], s=40, color=colour[label], edgecolors="black", linewidths=0.5, zorder=3,
                       label=f"{label} ({len(names)})")
    ax.set_title(title or f"{len(labels)} images, {len(clusters)} cluster(s), {len(edges)} verified pairs")
    ax.set_aspect("equal")
    ax.set_axis_off()
    if labels:
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    return finish_figure(fig, path_or_ax, plt)


def draw_dataset_graph(dataset_work: str | Path, labels: Mapping[str, str], path: str | Path) -> Path:
    """Draw a dataset's verified graph (``WORK/<dataset>/all/verified.h5``) coloured by ``labels``; return the PNG."""
    verified = Path(dataset_work) / "all" / "verified.h5"
    if not verified.is_file():
        raise FileNotFoundError(f"{verified}: no verified pairs (run the dataset through verification first)")
    edges = read_inlier_counts(verified)
    draw_cluster_graph(edges, labels, path, title=f"{Path(dataset_work).name}: verified pairs by cluster")
    return Path(path)
