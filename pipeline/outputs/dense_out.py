"""``reconstruct --dense-out DIR``: the hand-off to dense reconstruction.

For one scene, ``DIR`` receives what COLMAP's ``image_undistorter`` writes for its largest model
(``pycolmap.undistort_images``, output type COLMAP): ``images/`` (undistorted, pinhole), ``sparse/``
(the model with those pinhole cameras), ``stereo/`` (the patch-match configuration) and COLMAP's two
``run-colmap-*.sh`` scripts. It is the workspace both next steps read::

    colmap patch_match_stereo --workspace_path DIR
    colmap stereo_fusion --workspace_path DIR --output_path DIR/fused.ply
    InterfaceCOLMAP -i DIR -o scene.mvs          # OpenMVS, then DensifyPointCloud scene.mvs

Several scenes go to ``DIR/<dataset>/<scene>/``. Each scene's workspace is built in a hidden folder and
moved into place only when complete (COLMAP runs in a child process, :mod:`pipeline.infra.isolation`);
``DIR`` is checked before any work as ``--model-out`` is (:func:`pipeline.outputs.model_out.check_model_out`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pycolmap

from pipeline.infra.isolation import run_isolated
from pipeline.infra.paths import claim, inside, remove_tree
from pipeline.io.models import largest_first, load_models

logger = logging.getLogger(__name__)

KIND = "dense"  # the marker's kind (pipeline.infra.paths.claim)
STAGING_PREFIX = ".dense-partial-"


def _undistort(model: str, image_dir: str, out: str) -> None:
    """COLMAP's image undistorter on one model (in the child process)."""
    pycolmap.undistort_images(out, model, image_dir, output_type="COLMAP", num_threads=1)


def write_dense(sparse: Path, image_dir: Path, out: Path, title: str, protect: list[Path] = (),
                timeout: float | None = None) -> Path | None:
    """Write the dense workspace of the largest model of ``sparse`` into ``out`` (see the module docstring);
    None, leaving ``out`` as it was, when the scene has no model."""
    models = largest_first(load_models(sparse))
    if not models:
        logger.warning("%s: no model was reconstructed; %s is left as it was", title, out)
        return None
    out.mkdir(parents=True, exist_ok=True)
    staging = inside(out, f"{STAGING_PREFIX}{os.getpid()}", what="the dense staging folder")
    remove_tree(staging, out, protect)
    staging.mkdir()
    model = staging / ".model"
    model.mkdir()
    models[0].write_binary(str(model))
    workspace = staging / "workspace"
    run_isolated(_undistort, (str(model), str(image_dir), str(workspace)), f"undistorting the images of {title}", timeout,
                 disk=out)
    for entry in sorted(workspace.iterdir()):  # each replaced whole
        target = out / entry.name
        if os.path.lexists(target):
            remove_tree(target, out, protect)
        os.replace(entry, target)
    remove_tree(staging, out, protect)
    logger.info("%s: dense workspace in %s (%d undistorted images): colmap patch_match_stereo --workspace_path %s",
                title, out, models[0].num_reg_images(), out)
    return out


def write_dense_all(units: list[tuple[str, Path, Path, int]], dense_out: Path, protect: list[Path] = (),
                    timeout: float | None = None) -> dict[str, Path | None]:
    """``units``: (key, sparse folder, image folder, images) per scene, as for ``--model-out``; one scene writes
    into ``dense_out`` itself, several into ``dense_out/<key>``."""
    written: dict[str, Path | None] = {}
    if units:
        claim(dense_out, KIND)
    for key, sparse, image_dir, _ in units:
        target = dense_out if len(units) == 1 else inside(dense_out, *key.split("/"), what=f"the dense folder of {key}")
        written[key] = write_dense(sparse, image_dir, target, key, protect, timeout)
    return written
