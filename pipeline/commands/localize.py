"""``python -m pipeline localize``: poses of new images in a model, the model left unchanged.

Each query is matched (with the model's matcher settings) against its ``--neighbours`` most similar
registered images (VLAD retrieval, :func:`pipeline.pairing.retrieval.nearest_images`); the matches that
land on a model observation give 2D-3D correspondences, and COLMAP's absolute pose gives the query's
pose (:mod:`pipeline.sfm.localize`). A query of a model camera's size uses that camera's intrinsics; any
other gets the focal length of its EXIF (or ``cameras.focal_prior``), refined with the pose.

``POSES.csv``: ``image,rotation_matrix,translation_vector,inliers`` (IMC's world-to-camera R and t, ``;``-joined);
a query that cannot be localized gets an empty pose and 0 inliers.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.config import load_config
from pipeline.infra.failures import InputError
from pipeline.infra.invocation import program
from pipeline.infra.paths import check_output
from pipeline.infra.progress import progress
from pipeline.infra.runtime import seed_everything, set_colmap_log_level
from pipeline.io.atomic import write_csv_atomic
from pipeline.io.images import IMAGE_EXTENSIONS, list_images, read_exif, read_image
from pipeline.io.limits import read_json
from pipeline.io.scene_file import read_scene_file
from pipeline.matchers.pair_matching import ImageCache, match_pair
from pipeline.matchers.provider import MatcherProvider
from pipeline.pairing.retrieval import nearest_images
from pipeline.sfm.localize import Localized, absolute_pose, correspondences, observed_points

logger = logging.getLogger(__name__)

COLUMNS = ["image", "rotation_matrix", "translation_vector", "inliers"]
SOURCE = "source.json"  # what --model-out writes beside the model: the scene's work folder and image folder
MAX_ERROR_PX = 12.0  # RANSAC threshold of the absolute pose (COLMAP's abs_pose_max_error)


def build_parser() -> argparse.ArgumentParser:
    """The ``localize`` command's options."""
    p = argparse.ArgumentParser(prog=f"{program()} localize",
                                description="Poses of new images in a model (written by reconstruct --model-out), "
                                            "the model unchanged. Example: localize --model model/ --out poses.csv new/")
    p.add_argument("queries", nargs="+", type=Path, help="image files or folders of images to localize")
    p.add_argument("--model", required=True, type=Path, help="the folder reconstruct --model-out wrote (its sparse/0)")
    p.add_argument("--out", required=True, type=Path, help="POSES.csv to write")
    p.add_argument("--work", type=Path, default=None,
                   help="the scene's work folder (WORK/<dataset>/<scene>), when MODEL does not say where it is")
    p.add_argument("--neighbours", type=int, default=10, help="model images each query is matched with (default 10)")
    p.add_argument("--config", default=None, help="YAML config (default: the one the scene ran with)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    return p


def _sources(model: Path, work: Path | None) -> tuple[Path, Path, Path]:
    """(the model's sparse folder, the scene's work folder, its image folder); InputError naming what is missing."""
    sparse = model / "sparse" / "0" if (model / "sparse" / "0").is_dir() else model
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        raise InputError(f"--model {model}: no COLMAP model there (expected sparse/0/ as reconstruct --model-out writes)")
    if work is None:
        source = model / SOURCE
        if not source.is_file():
            raise InputError(f"--model {model}: no {SOURCE} says where its scene's work folder is; name it with --work")
        said = read_json(source)
        if not isinstance(said, dict) or not isinstance(said.get("work"), str):
            raise InputError(f"{source}: not the source.json reconstruct --model-out writes; name the work folder with --work")
        work = Path(said["work"])
    scene = read_scene_file(work / "scene.json")
    return sparse, work, scene.image_dir


def _queries(given: list[Path]) -> list[Path]:
    """Every query image: the files given, and the images directly inside the folders given."""
    out: list[Path] = []
    for path in given:
        if path.is_dir():
            out += list_images(path)
        elif path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS:
            out.append(path)
        else:
            raise InputError(f"{path}: not an image file or a folder of images")
    if not out:
        raise InputError(f"no query images in {', '.join(map(str, given))}")
    return out


def _camera(rec: pycolmap.Reconstruction, path: Path, width: int, height: int, focal_prior: float
            ) -> tuple[pycolmap.Camera, bool]:
    """The query's camera, and whether its focal length is refined (see the module docstring)."""
    for camera in sorted(rec.cameras.values(), key=lambda c: c.camera_id):
        if (camera.width, camera.height) == (width, height):
            return camera, False
    focal = read_exif(path, width, height).focal_px or focal_prior * max(width, height)
    camera = pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId.SIMPLE_RADIAL, float(focal), width, height)
    return camera, True


def localize(rec: pycolmap.Reconstruction, image_dir: Path, queries: list[Path], config: dict, neighbours: int
             ) -> dict[Path, Localized]:
    """Each query's pose in ``rec`` (see the module docstring)."""
    registered = sorted(im.name for im in rec.images.values() if im.has_pose)
    ranked = nearest_images([image_dir / n for n in registered], queries, config["pairs"]["retrieval"],
                            min(neighbours, len(registered)))
    matcher = MatcherProvider(config).get()
    cache = ImageCache(image_dir, matcher, 4 * max(1, neighbours))  # model images (their features) read once
    observed = {}
    results = {}
    for query, order in zip(progress(queries, desc="localize", unit="image"), ranked):
        image = read_image(query)
        height, width = image.shape[:2]
        key = f"query {query}"  # never a model image's name (those are file names)
        q_all, id_all = [], []
        for index in order:
            name = registered[index]
            if name not in observed:
                observed[name] = observed_points(rec, name)
            m = match_pair(matcher, cache, key, name, loads=(lambda image=image: image, None))
            q, ids = correspondences(np.asarray(m["keypoints0"], np.float64), np.asarray(m["keypoints1"], np.float64),
                                     *observed[name])
            q_all.append(q)
            id_all.append(ids)
        q = np.concatenate(q_all) if q_all else np.zeros((0, 2))
        ids = np.concatenate(id_all) if id_all else np.zeros(0, np.int64)
        if len(q):  # one correspondence per (query keypoint, 3D point)
            _, first = np.unique(np.c_[np.round(q, 3), ids], axis=0, return_index=True)
            q, ids = q[np.sort(first)], ids[np.sort(first)]
        xyz = np.array([rec.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)
        camera, refine = _camera(rec, query, width, height, float(config["cameras"]["focal_prior"]))
        results[query] = absolute_pose(q, xyz, camera, refine, MAX_ERROR_PX, int(config["mapping"]["abs_pose_min_num_inliers"]),
                                       int(config["run"]["seed"]))
        cache.items.pop(key, None)  # the query is matched with its neighbours only
        r = results[query]
        logger.info("%s: %s (%d inliers of %d 2D-3D correspondences)", query.name,
                    "localized" if r.R is not None else "NOT localized", r.inliers, r.correspondences)
    return results


def write_poses(out: Path, results: dict[Path, Localized]) -> None:
    """POSES.csv (see the module docstring), one row per query in the order given."""
    rows = []
    for query, r in results.items():
        if r.R is None:
            rows.append([query.name, "", "", 0])
        else:
            rows.append([query.name, ";".join(f"{v:.9g}" for v in np.ravel(r.R)), ";".join(f"{v:.9g}" for v in r.t),
                         r.inliers])
    write_csv_atomic(out, COLUMNS, rows)


def cli(argv: list[str]) -> int:
    """Localize the queries; 0 when every one got a pose, 3 when some did not (their rows are empty)."""
    args = build_parser().parse_args(argv)
    sparse, work, image_dir = _sources(args.model, args.work)
    queries = _queries(args.queries)
    check_output(args.out, "--out", reads=[args.model, work, image_dir, *args.queries])
    config_file = args.config if args.config is not None else (work / "config.yaml" if (work / "config.yaml").is_file()
                                                               else None)
    config = load_config(config_file, args.overrides)
    seed_everything(int(config["run"]["seed"]))
    set_colmap_log_level(int(config["run"]["colmap_log_level"]))
    rec = pycolmap.Reconstruction(str(sparse))
    results = localize(rec, image_dir, queries, config, max(1, args.neighbours))
    write_poses(args.out, results)
    done = sum(r.R is not None for r in results.values())
    print(f"{done}/{len(results)} queries localized in {sparse} ({rec.num_reg_images()} images, unchanged): {args.out}")
    return 0 if done == len(results) else 3
