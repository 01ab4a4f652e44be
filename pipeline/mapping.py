"""Stage 6: sparse reconstruction with pycolmap (incremental by default, global as an option).

Models are written to ``sparse/<k>/``; the one with the most registered images is the result.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pycolmap

logger = logging.getLogger(__name__)

default_conf = {
    "method": "incremental",
    "min_model_size": 3,
    "multiple_models": True,
    "seed": 0,
    "num_threads": 2,
    "min_num_matches": 15,
    "init_min_num_inliers": 50,
    "abs_pose_min_num_inliers": 20,
    "ba_refine_principal_point": False,
}


def _incremental_options(conf: dict) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=int(conf["seed"]),
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
        ba_refine_principal_point=bool(conf["ba_refine_principal_point"]),
        extract_colors=False,
    )
    opts.mapper.init_min_num_inliers = int(conf["init_min_num_inliers"])
    opts.mapper.abs_pose_min_num_inliers = int(conf["abs_pose_min_num_inliers"])
    opts.mapper.random_seed = int(conf["seed"])
    opts.mapper.num_threads = int(conf["num_threads"])
    return opts


def _global_options(conf: dict) -> pycolmap.GlobalPipelineOptions:
    return pycolmap.GlobalPipelineOptions(
        min_model_size=int(conf["min_model_size"]),
        multiple_models=bool(conf["multiple_models"]),
        random_seed=int(conf["seed"]),
        num_threads=int(conf["num_threads"]),
        min_num_matches=int(conf["min_num_matches"]),
    )


def run_mapping(database: Path, image_dir: Path, out_dir: Path, conf: dict) -> dict[int, pycolmap.Reconstruction]:
    """Map ``database`` into ``out_dir/<k>/`` (replacing it atomically); return the models by index."""
    conf = {**default_conf, **conf}
    partial = out_dir.with_name(out_dir.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    if conf["method"] == "incremental":
        models = pycolmap.incremental_mapping(str(database), str(image_dir), str(partial), _incremental_options(conf))
    elif conf["method"] == "global":
        models = pycolmap.global_mapping(str(database), str(image_dir), str(partial), _global_options(conf))
    else:
        raise ValueError(f"mapping.method must be 'incremental' or 'global', got {conf['method']!r}")
    # Write every model ourselves so sparse/<k>/ always matches the returned dict.
    for k in list(partial.iterdir()):
        shutil.rmtree(k) if k.is_dir() else k.unlink()
    for k, rec in sorted(models.items()):
        (partial / str(k)).mkdir()
        rec.write(str(partial / str(k)))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    partial.rename(out_dir)
    return dict(models)


def load_models(out_dir: Path) -> dict[int, pycolmap.Reconstruction]:
    """Read the models of ``sparse/`` back from disk."""
    models = {}
    if out_dir.is_dir():
        for sub in sorted(out_dir.iterdir(), key=lambda p: p.name):
            if sub.is_dir() and sub.name.isdigit():
                models[int(sub.name)] = pycolmap.Reconstruction(str(sub))
    return models


def best_model(models: dict[int, pycolmap.Reconstruction]) -> int | None:
    """Index of the model with the most registered images (lowest index on ties), or None."""
    if not models:
        return None
    return max(sorted(models), key=lambda k: models[k].num_reg_images())


def poses_by_name(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World-to-camera (R, t) of every registered image of a model, by image name."""
    out = {}
    for _, im in rec.images.items():
        if im.has_pose:
            T = im.cam_from_world()
            out[im.name] = (np.asarray(T.rotation.matrix(), dtype=np.float64), np.asarray(T.translation, dtype=np.float64))
    return out
