"""``python -m pipeline triangulate``: a model from known poses (COLMAP's ``point_triangulator``).

The photos go through the stages up to the database (pairs, matches, verification: cached as for
``reconstruct``); then every image with a given pose keeps it exactly and points are triangulated from
the verified matches, the intrinsics refined with the poses fixed (:mod:`pipeline.sfm.known_poses`). The
model is written as ``reconstruct --model-out`` writes one. Poses come as an IMC-format CSV (an ``image``
or ``image_path`` column, matched by file name, and ``rotation_matrix``, ``translation_vector``:
world-to-camera, ``;``-joined) or as COLMAP's ``images.txt``.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path, PurePosixPath

import numpy as np

from pipeline.config import load_config
from pipeline.infra.failures import InputError
from pipeline.infra.invocation import program
from pipeline.io.limits import MAX_TABLE_BYTES, read_text
from pipeline.metrics.tables import IMAGE_COLUMNS, TableError, parse_numbers, read_table, require
from pipeline.outputs.model_out import check_model_out, write_models
from pipeline.run.runner import plan_run, run
from pipeline.sfm.geometry import Pose
from pipeline.sfm.known_poses import triangulate_known_poses

logger = logging.getLogger(__name__)


def read_known_poses(path: Path) -> dict[str, Pose]:
    """World-to-camera poses by image file name from an IMC-format CSV or COLMAP's ``images.txt``; TableError naming
    the file and line when one cannot be read."""
    if path.suffix.lower() == ".txt":
        return _read_images_txt(path)
    frame, name, lines = read_table(path, "poses file")
    column = next((c for c in IMAGE_COLUMNS if c in frame.columns), None)
    if column is None:
        raise TableError(f"{name}: missing an image column (one of {', '.join(map(repr, IMAGE_COLUMNS))})")
    require(frame, name, ("rotation_matrix", "translation_vector"))
    poses: dict[str, Pose] = {}
    for image, rot, trans, line in zip(frame[column], frame["rotation_matrix"], frame["translation_vector"], lines):
        R = parse_numbers(rot, 9, name, int(line), "rotation_matrix").reshape(3, 3)
        t = parse_numbers(trans, 3, name, int(line), "translation_vector")
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            continue  # an unknown pose (nan): the image is left out
        poses[PurePosixPath(str(image).replace("\\", "/")).name] = (R, t)
    return poses


def _read_images_txt(path: Path) -> dict[str, Pose]:
    """COLMAP's images.txt: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` lines, each followed by its points."""
    import pycolmap

    poses: dict[str, Pose] = {}
    lines = [(n, s) for n, s in enumerate(read_text(path, MAX_TABLE_BYTES, "images.txt").splitlines(), 1)
             if not s.startswith("#")]  # two lines per image; the second (its points) may be empty
    for n, line in lines[::2]:
        if not line.strip():
            continue
        fields = line.split(maxsplit=9)
        if len(fields) != 10:
            raise TableError(f"{path}, line {n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in fields[1:8])
        except ValueError:
            raise TableError(f"{path}, line {n}: the quaternion and translation must be numbers") from None
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()  # pycolmap's order is x, y, z, w
        poses[PurePosixPath(fields[9].strip()).name] = (np.asarray(R), np.array([tx, ty, tz]))
    return poses


def build_parser() -> argparse.ArgumentParser:
    """The ``triangulate`` command's options."""
    p = argparse.ArgumentParser(prog=f"{program()} triangulate",
                                description="A model from known poses: points triangulated, the poses kept. Example: "
                                            "triangulate photos/ --poses poses.csv --model-out model/")
    p.add_argument("photos", type=Path, help="the folder of images")
    p.add_argument("--poses", required=True, type=Path, help="IMC-format CSV or COLMAP images.txt with the poses")
    p.add_argument("--model-out", required=True, type=Path, metavar="MODEL", help="where the model is written")
    p.add_argument("--work", type=Path, default=Path("work"), help="work folder for cached stage outputs (default ./work)")
    p.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--model-overwrite", action="store_true", help="let MODEL be a folder this project did not write")
    return p


def cli(argv: list[str]) -> int:
    """Triangulate; 0 when every image had a pose, 3 when some were left out (named in the log)."""
    args = build_parser().parse_args(argv)
    poses = read_known_poses(args.poses)
    config = load_config(args.config, args.overrides)
    plan = plan_run(args.photos, args.work)
    if len(plan.units) != 1 or plan.kind == "imc2025":
        raise InputError(f"{args.photos}: triangulate takes one folder of images (found {plan.describe})")
    (unit,) = plan.units
    check_model_out(args.model_out, args.photos, args.work, None, [unit.key], [unit.folder], args.model_overwrite)
    known = [n for n in unit.names if n in poses]
    if len(known) < 2:
        raise InputError(f"{args.poses}: poses for {len(known)} of the {len(unit.names)} images of {args.photos} "
                         "(matched by file name); at least 2 are needed")
    run(args.photos, args.work / "submission.csv", config, args.work, stop_after="database")
    result = triangulate_known_poses(unit.folder / "database.db", unit.image_dir, poses, unit.folder / "triangulated" / "0",
                                     min_num_matches=int(config["mapping"]["min_num_matches"]),
                                     timeout=config["run"]["colmap_timeout_s"])
    for name in result["without_pose"]:
        logger.warning("%s: no pose in %s; left out of the model", name, args.poses)
    write_models([(unit.key, unit.folder / "triangulated", unit.image_dir, len(unit.names))], args.model_out,
                 gps_conf={"align": False})  # the poses given are the frame
    print(f"{result['images']} images at their given poses, {result['points']} points triangulated: {args.model_out}")
    return 0 if not result["without_pose"] else 3
