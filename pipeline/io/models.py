"""COLMAP models as the mapping stages leave them: ``sparse/<k>/`` folders read back, ordered and described."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from pipeline.infra.failures import InputError

Models = dict[int, pycolmap.Reconstruction]


def largest_first(models: Models) -> Models:
    """Models renumbered 0, 1, ... by registered images (most first; ties keep their order)."""
    order = sorted(models, key=lambda k: (-models[k].num_reg_images(), k))
    return {i: models[k] for i, k in enumerate(order)}


class UnreadableModelError(InputError):
    """A model folder under ``sparse/`` that COLMAP cannot read; the message names it."""


def load_models(out_dir: Path) -> dict[int, pycolmap.Reconstruction]:
    """Read the models of ``sparse/`` back from disk (UnreadableModelError naming a folder that is not one)."""
    models = {}
    out_dir = Path(out_dir)
    if out_dir.is_dir():
        for sub in sorted(out_dir.iterdir(), key=lambda p: p.name):
            if sub.is_dir() and sub.name.isdigit():
                try:
                    models[int(sub.name)] = pycolmap.Reconstruction(str(sub))
                except (RuntimeError, ValueError, OSError, MemoryError) as exc:
                    raise UnreadableModelError(f"{sub}: cannot be read as a COLMAP model ({exc}); delete {out_dir} "
                                               "or rerun with --fresh") from None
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


def copy_models(source: Path, target: Path) -> None:
    """``source`` (a folder of models) copied to ``target``, replacing it atomically: files hard-linked where
    the file system allows (they are never written in place), else copied."""
    import os
    import shutil

    partial = target.with_name(target.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)

    def link(src: str, dst: str) -> None:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)

    shutil.copytree(source, partial, copy_function=link)
    if target.exists():
        shutil.rmtree(target)
    partial.rename(target)
