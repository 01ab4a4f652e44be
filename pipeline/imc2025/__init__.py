"""IMC2025: flat dataset folders mixing several scenes and outlier images, clustered by reconstruction.

:mod:`~pipeline.imc2025.layout` reads ``DIR/{train,test}/<dataset>/*`` (and ``sample_submission.csv``),
:mod:`~pipeline.imc2025.cluster` turns a dataset's models into clusters and outliers (the reconstruction of a
dataset, as one scene with several models or one scene per connected component of the verified pair graph,
is :mod:`pipeline.run.datasets`'s), :mod:`~pipeline.imc2025.submission` writes the IMC2025 CSV and
:mod:`~pipeline.imc2025.picture` draws the match graph coloured by cluster.
"""

from __future__ import annotations

from pipeline.imc2025.cluster import OUTLIERS, Clustering, cluster_models, graph_components
from pipeline.imc2025.layout import IMC2025_COLUMNS, DatasetInput, Imc2025Layout, Imc2025Row, detect_imc2025
from pipeline.imc2025.submission import write_imc2025_submission

__all__ = [
    "IMC2025_COLUMNS", "OUTLIERS", "Clustering", "DatasetInput", "Imc2025Layout", "Imc2025Row",
    "cluster_models", "detect_imc2025", "graph_components", "write_imc2025_submission",
]
