"""``reconstruct --model-out MODEL``: a scene's COLMAP models as a user takes them away.

For one scene, ``MODEL`` receives:

* ``sparse/<k>/``: every model of the scene, largest first (``sparse/0`` is the one the submission
  uses), each in COLMAP's binary files and, beside them, its text files;
* ``points.ply``: the points of ``sparse/0``, coloured from the images;
* ``view.png`` (a 3D picture of the cameras and points, needs no browser) and ``view.html`` (the same,
  turnable with the mouse: one self-contained file, :mod:`pipeline.outputs.viewer_html`);
* ``summary.json`` and ``summary.txt``: per model, registered images, points, mean reprojection error,
  mean track length and observations per image;
* ``source.json``: the scene's work folder and image folder (``python -m pipeline localize`` reads them);
* ``gps.json`` (``gps.align``): whether the models were put in metres east-north-up by their images' EXIF GPS
  (:mod:`pipeline.sfm.gps_align`), why not, the frame's origin and each image's residual in metres.

A scene that gave no model leaves its folder as an earlier run left it.

Several scenes (or IMC2025 datasets, whose models are clusters) go to ``MODEL/<dataset>/<scene>/``.
Everything is built in a hidden folder inside ``MODEL`` and moved into place only when complete; a
rerun replaces the files it writes and nothing else. ``MODEL`` is checked before any work
(:func:`check_model_out`): a folder that holds files this project did not write (no marker,
:func:`pipeline.infra.paths.check_claim`) is refused unless replacing them is asked for. Image names with a
line break or another control character are kept as they are in the binary model and written
percent-encoded in the text one, whose lines they would break.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap

from pipeline.infra.paths import MARKER, UnsafePathError, check_claim, claim, inside, is_within, remove_tree
from pipeline.io.atomic import write_text_atomic
from pipeline.io.gps import read_gps
from pipeline.io.limits import read_json
from pipeline.io.models import largest_first, load_models
from pipeline.outputs.viewer_html import write_viewer
from pipeline.outputs.visualize import model_geometry, plot_model_3d
from pipeline.sfm.gps_align import align_to_gps

logger = logging.getLogger(__name__)

WRITTEN = ("sparse", "points.ply", "view.png", "view.html", "summary.json", "summary.txt", "source.json", "gps.json")
KIND = "model"  # the marker's kind (pipeline.infra.paths.claim)
STAGING_PREFIX = ".model-partial-"


@dataclass
class ModelStats:
    """What one model holds."""

    index: int  # k of sparse/<k> (0: the largest)
    registered: int
    images: int  # images of the scene
    points: int
    mean_reprojection_error_px: float
    mean_track_length: float
    mean_observations_per_image: float

    def line(self) -> str:
        """One line for the console."""
        return (f"sparse/{self.index}: {self.registered}/{self.images} images registered, {self.points} points, "
                f"reprojection error {self.mean_reprojection_error_px:.3f} px, track length {self.mean_track_length:.2f}, "
                f"{self.mean_observations_per_image:.0f} observations per image")


def model_stats(index: int, rec: pycolmap.Reconstruction, images: int) -> ModelStats:
    """The statistics of one model (``images``: how many the scene has)."""
    empty = rec.num_points3D() == 0
    return ModelStats(index, rec.num_reg_images(), images, rec.num_points3D(),
                      0.0 if empty else round(float(rec.compute_mean_reprojection_error()), 4),
                      0.0 if empty else round(float(rec.compute_mean_track_length()), 3),
                      0.0 if empty else round(float(rec.compute_mean_observations_per_reg_image()), 1))


def check_model_out(model_out: Path, data: Path, work: Path, out: Path | None = None, unit_keys: list[str] = (),
                    unit_folders: list[Path] = (), overwrite: bool = False, what: str = "--model-out",
                    kind: str = KIND) -> None:
    """UnsafePathError, before any work, when ``--model-out`` cannot take the models: it lies inside the
    input (its files would be read as photos on the next run), holds the work folder or the input, lies in
    a unit's work folder, is a file, is or holds (where a model file goes) the submission ``out``, holds files
    this project did not write (unless ``overwrite``), or a dataset of ``unit_keys`` (``dataset/scene`` or
    the IMC2025 dataset) would be written where a model file goes (a dataset named ``summary.txt``). ``what`` and
    ``kind``: the option and the marker's kind (``--dense-out`` is checked the same way)."""
    if is_within(model_out, data):
        raise UnsafePathError(f"{what} {model_out}: lies inside the input folder {data}; choose a folder outside it")
    if is_within(work, model_out) or is_within(data, model_out):
        raise UnsafePathError(f"{what} {model_out}: holds the work folder or the input; choose a folder of its own")
    for folder in unit_folders:
        if is_within(model_out, folder) or is_within(folder, model_out):
            raise UnsafePathError(f"{what} {model_out}: overlaps the work folder {folder} of a scene; choose a folder "
                                  "outside it")
    check_claim(model_out, kind, what, overwrite)
    firsts = {k.split("/")[0] for k in unit_keys} if len(unit_keys) > 1 or any("/" not in k for k in unit_keys) else set()
    clash = sorted(firsts & {*WRITTEN, MARKER, ".lock"})
    if clash:
        raise UnsafePathError(f"{what} {model_out}: the dataset {clash[0]!r} would be written where a model file goes; "
                              "write the models of this input elsewhere, one scene at a time (--scenes)")
    if out is not None:
        if is_within(model_out, out):
            raise UnsafePathError(f"{what} {model_out}: is the submission --out {out}; give them different paths")
        if is_within(out, model_out):
            first = Path(out).resolve().relative_to(Path(model_out).resolve()).parts[0]
            if first in {*WRITTEN, MARKER} | firsts:
                raise UnsafePathError(f"{what} {model_out}: the submission --out {out} lies where a model file goes")


def growable_model(model_out: Path, image_dir: Path) -> Path | None:
    """``model_out``'s largest model when a run on the same photo folder wrote it (its ``source.json`` names that
    folder): the model new photos of the folder are added to (``mapping.grow_from``); else None."""
    source = model_out / "source.json"
    sparse = model_out / "sparse" / "0"
    if not source.is_file() or source.is_symlink() or not (sparse / "images.bin").is_file():
        return None
    try:
        said = read_json(source)
    except (OSError, ValueError):
        return None
    if not isinstance(said, dict) or said.get("images") != str(Path(image_dir).resolve()):
        return None
    return sparse


def clean_staging(model_out: Path) -> None:
    """Remove the staging folders a killed run left in ``model_out`` (and in its scene folders)."""
    if not model_out.is_dir():
        return
    for stale in sorted(model_out.glob(f"**/{STAGING_PREFIX}*")):
        if stale.is_dir() and not stale.is_symlink() and is_within(stale, model_out):
            logger.info("removing %s, left by a run that was stopped", stale)
            remove_tree(stale, model_out)


def _text_safe(rec: pycolmap.Reconstruction) -> tuple[pycolmap.Reconstruction, int]:
    """``rec``, or a copy whose image names have their control characters (a line break would end a line of
    images.txt) and ``%`` percent-encoded, and how many names were changed."""
    bad = [im for im in rec.images.values() if any(ord(c) < 32 or c == "\x7f" for c in im.name)]
    if not bad:
        return rec, 0
    copy = pycolmap.Reconstruction(rec)
    for im in bad:
        copy.images[im.image_id].name = "".join(f"%{ord(c):02X}" if ord(c) < 32 or c in "%\x7f" else c for c in im.name)
    return copy, len(bad)


def _gps_aligned(models: dict, image_dir: Path, gps_conf: dict, title: str) -> dict | None:
    """Each model moved into metres east-north-up by its images' EXIF GPS where it can be (``gps`` config,
    :mod:`pipeline.sfm.gps_align`); what was found for ``sparse/0`` (None when alignment is off)."""
    if not gps_conf.get("align"):
        return None
    names = sorted({im.name for rec in models.values() for im in rec.images.values()})
    gps = {n: p for n in names if (p := read_gps(image_dir / n)) is not None}
    if not gps:
        return {"aligned": False, "reason": "no image has EXIF GPS"}
    report = None
    for index, rec in models.items():
        found = align_to_gps(rec, gps, float(gps_conf["max_error_m"]), float(gps_conf["min_share"]))
        if index == 0:
            report = asdict(found)
            logger.info("%s: GPS: %s", title, ("model in metres east-north-up: " if found.aligned else "not aligned: ")
                        + found.reason)
    return report


def write_model(sparse: Path, image_dir: Path, out: Path, images: int, title: str,
                protect: list[Path] = (), gps_conf: dict | None = None) -> list[ModelStats]:
    """Write the models of ``sparse`` (a scene's ``WORK/.../sparse``) into ``out`` as the module docstring
    says; ``images``: how many the scene has; returns the statistics of each model, largest first."""
    models = largest_first(load_models(sparse))
    if not models:  # what an earlier run wrote there stays: a failed rerun never leaves less
        logger.warning("%s: no model was reconstructed; %s is left as it was", title, out)
        return []
    gps_report = _gps_aligned(models, image_dir, gps_conf or {}, title)
    out.mkdir(parents=True, exist_ok=True)
    staging = inside(out, f"{STAGING_PREFIX}{os.getpid()}", what="the model staging folder")
    remove_tree(staging, out, protect)
    staging.mkdir()
    stats = []
    for index, rec in models.items():
        rec.extract_colors_for_all_images(str(image_dir))
        folder = staging / "sparse" / str(index)
        folder.mkdir(parents=True)
        rec.write_binary(str(folder))
        text, renamed = _text_safe(rec)
        if renamed:
            logger.warning("%s: %d image name(s) hold a line break or another control character: written "
                           "percent-encoded in sparse/%d/images.txt (the binary model keeps them as they are)",
                           title, renamed, index)
        text.write_text(str(folder))
        stats.append(model_stats(index, rec, images))
        if index == 0:
            rec.export_PLY(str(staging / "points.ply"))
            geometry = model_geometry(rec)  # drawn twice: computed once
            plot_model_3d(rec, staging / "view.png", title=f"{title}: {rec.num_reg_images()} cameras, "
                                                             f"{rec.num_points3D()} points", geometry=geometry)
            write_viewer(rec, staging / "view.html", title, geometry=geometry)
    (staging / "summary.json").write_text(json.dumps({"scene": title, "models": [asdict(s) for s in stats]}, indent=1))
    if gps_report is not None:
        (staging / "gps.json").write_text(json.dumps(gps_report, indent=1))
    # where the scene's work folder is: python -m pipeline localize finds its config and images from it
    (staging / "source.json").write_text(json.dumps({"work": str(Path(sparse).resolve().parent),
                                                     "images": str(Path(image_dir).resolve())}, indent=1))
    (staging / "summary.txt").write_text("\n".join([title, *(s.line() for s in stats)]) + "\n")
    for name in WRITTEN:  # each file replaced whole; an old model's extra files go with it
        target = out / name
        if (staging / name).exists():
            if target.is_dir() and not target.is_symlink():
                remove_tree(target, out, protect)
            os.replace(staging / name, target)
        elif os.path.lexists(target):
            remove_tree(target, out, protect)
    remove_tree(staging, out, protect)
    return stats


def model_units(results: list, image_dirs: dict[str, Path]) -> list[tuple[str, Path, Path, int]]:
    """The (key, sparse folder, image folder, images) of every scene run among a run's ``results`` that
    made a model; ``image_dirs``: each unit's image folder by unit key (an IMC2025 dataset's scene runs,
    its whole dataset and its components, share the dataset's)."""
    units = []
    for result in results:
        for scene in getattr(result, "scenes", None) or [result]:
            if scene.model_dir:
                units.append((scene.key, Path(scene.model_dir).parent, image_dirs[result.key], scene.images))
    return units


def write_models(units: list[tuple[str, Path, Path, int]], model_out: Path, protect: list[Path] = (),
                 gps_conf: dict | None = None) -> dict[str, list[ModelStats]]:
    """``units``: (key, sparse folder, image folder, images) per scene; one scene writes into ``model_out``
    itself, several into ``model_out/<key>``. Returns the statistics per key; writes ``model_out/summary.txt``
    too when there are several. ``model_out`` gets this project's marker first."""
    found = {}
    if units:
        claim(model_out, KIND)
    for key, sparse, image_dir, images in units:
        target = model_out if len(units) == 1 else inside(model_out, *key.split("/"), what=f"the model folder of {key}")
        found[key] = write_model(sparse, image_dir, target, images, key, protect, gps_conf)
        for s in found[key]:
            logger.info("%s: %s", key, s.line())
    if len(units) > 1:
        lines = [f"{key}: {s.line()}" for key, stats in found.items() for s in stats]
        write_text_atomic(model_out / "summary.txt", "\n".join(lines) + "\n")
    return found
