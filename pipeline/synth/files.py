"""Files of the synthetic scene: IMC2023 layout (PNG images, labels, thresholds, calibration, scene.json)."""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.io.atomic import atomic_path, write_csv_atomic, write_text_atomic
from pipeline.synth.geometry import Plane, SynthScene, design_scene
from pipeline.synth.render import TEXTURE_STYLES, render_views
from pipeline.synth.street import design_street
from pipeline.synth.turntable import design_turntable

logger = logging.getLogger(__name__)

LABEL_COLUMNS = ["dataset", "scene", "image_path", "rotation_matrix", "translation_vector"]
THRESHOLD_COLUMNS = [
    "dataset", "scene", "thresholds", "rotation_thresholds_deg", "translation_thresholds_m", "rig_radius_m",
]
CALIBRATION_COLUMNS = ["dataset", "scene", "image_path", "calibration_matrix", "width", "height"]
CENTRE_THRESHOLD_FACTORS = (0.0025, 0.005, 0.01, 0.02, 0.05, 0.1)  # camera-centre thresholds / rig radius


def fmt_float(value: float) -> str:
    """Shortest round-tripping text of a float, with integers written without '.0'."""
    text = repr(float(value))
    return text.removesuffix(".0")


def cells(values: np.ndarray) -> str:
    """A matrix or vector as one CSV cell: its values in row-major order, ``;``-separated."""
    return ";".join(fmt_float(x) for x in np.asarray(values).ravel())


def fmt_g(value: float) -> str:
    """Six significant digits, the style of the IMC2023 thresholds file."""
    return f"{value:.6g}"


def centre_thresholds(radius: float) -> str:
    """The ';'-separated camera-centre thresholds (metres) of a scene whose rig radius is ``radius``."""
    return ";".join(fmt_g(radius * f) for f in CENTRE_THRESHOLD_FACTORS)


def merge_csv(path: Path, columns: list[str], rows: list[list[str]], dataset: str, scene: str | None = None) -> None:
    """Replace this scene's rows (every row of the dataset when ``scene`` is None) of a CSV atomically.

    Other scenes' rows are kept; rows are sorted by dataset and scene, stable within a scene.
    """
    di, si = columns.index("dataset"), columns.index("scene")
    kept: list[list[str]] = []
    if path.exists():
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header != columns:
                raise ValueError(f"{path}: unexpected header {header}, expected {columns}")
            kept = [row for row in reader if row and not (row[di] == dataset and scene in (None, row[si]))]
    merged = sorted(kept + rows, key=lambda row: (row[di], row[si]))  # stable: keeps image order within a scene
    write_csv_atomic(path, columns, merged)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Encode RGB as PNG and write it atomically."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    with atomic_path(path, suffix=path.suffix) as tmp:
        tmp.write_bytes(data.tobytes())


def remove_stale_images(folder: Path, names: list[str]) -> None:
    """Delete the PNG files of ``folder`` that are not in ``names`` (left over from an earlier, larger run)."""
    for stale in sorted({p.name for p in folder.glob("*.png")} - set(names)):
        (folder / stale).unlink()
        logger.info("removed stale image %s", folder / stale)


def check_options(n_images: int, size: tuple[int, int], texture: str) -> None:
    """Raise ValueError for a view count, image size or texture style make_scene cannot render."""
    if n_images < 2:
        raise ValueError(f"need at least 2 images, got {n_images}")
    width, height = size
    if width < 16 or height < 16:
        raise ValueError(f"image size {size} is too small")
    if texture not in TEXTURE_STYLES:
        raise ValueError(f"texture must be one of {sorted(TEXTURE_STYLES)}, got {texture!r}")


def _scene_to_json(scene: SynthScene) -> str:
    """Scene definition (geometry and cameras, no textures) as JSON text."""
    cameras = []
    for n in scene.names:
        camera = {"name": n, "K": scene.K[n].tolist(), "R": scene.R[n].tolist(), "t": scene.t[n].tolist()}
        if n in scene.sizes:
            camera["size"] = list(scene.sizes[n])
        if n in scene.rotation_deg:
            camera["rotation_deg"] = scene.rotation_deg[n]
        cameras.append(camera)
    doc = {
        "format": "pipeline.synth/1",
        "dataset": scene.dataset,
        "scene": scene.scene,
        "seed": scene.seed,
        "size": list(scene.size),
        "planes": [
            {"name": p.name, "origin": p.origin.tolist(), "u": p.u.tolist(), "v": p.v.tolist(),
             "extent": list(p.extent), "texel_m": p.texel_m, **({"style": p.style} if p.style else {}),
             **({"specular": p.specular} if p.specular else {})}
            for p in scene.planes
        ],
        "cameras": cameras,
    }
    return json.dumps(doc, indent=1) + "\n"


def load_scene(out_dir: str | Path, dataset: str | None = None, scene: str | None = None) -> SynthScene:
    """Read the ``scene.json`` written by :func:`make_scene` under ``out_dir`` (the --out folder).

    With ``dataset``/``scene`` left out, ``out_dir`` must hold exactly one synthetic scene.
    """
    root = Path(out_dir)
    pattern = f"{dataset or '*'}/{scene or '*'}/scene.json"
    found = sorted((root / "train").glob(pattern))
    if len(found) != 1:
        raise FileNotFoundError(f"{root}/train/{pattern}: expected one synthetic scene, found {len(found)}")
    doc = json.loads(found[0].read_text(encoding="utf-8"))
    planes = [
        Plane(p["name"], np.array(p["origin"]), np.array(p["u"]), np.array(p["v"]), tuple(p["extent"]), p["texel_m"],
              p.get("style", ""), float(p.get("specular", 0.0)))
        for p in doc["planes"]
    ]
    cams = doc["cameras"]
    return SynthScene(
        root=root,
        dataset=doc["dataset"],
        scene=doc["scene"],
        size=(int(doc["size"][0]), int(doc["size"][1])),
        seed=int(doc["seed"]),
        names=[c["name"] for c in cams],
        K={c["name"]: np.array(c["K"]) for c in cams},
        R={c["name"]: np.array(c["R"]) for c in cams},
        t={c["name"]: np.array(c["t"]) for c in cams},
        planes=planes,
        sizes={c["name"]: (int(c["size"][0]), int(c["size"][1])) for c in cams if "size" in c},
        rotation_deg={c["name"]: int(c["rotation_deg"]) for c in cams if "rotation_deg" in c},
    )


def make_scene(
    out_dir: str | Path,
    n_images: int = 12,
    seed: int = 0,
    size: tuple[int, int] = (640, 480),
    dataset: str = "synthetic",
    scene: str = "box-scene",
    *,
    texture: str = "normal",
    rotate_views: Sequence[int] | Mapping[int, int] | float | None = None,
    cameras: int = 1,
    wide_baseline: bool | float = False,
    gap_deg: float = 0.0,
    principal_offset: tuple[float, float] = (0.0, 0.0),
    focal_scale: float = 1.0,
    layout: str = "arc",
    look: str | None = None,
) -> SynthScene:
    """Render the synthetic scene into ``out_dir`` in IMC2023 layout and return its ground truth.

    Harder variants (the defaults give the standard scene): ``texture="low"`` nearly textureless
    surfaces; ``rotate_views`` views rolled by 90/180/270 degrees about the optical axis (a fraction
    of the views, a list of indices or a mapping index -> degrees; image and pose rotate together);
    ``cameras`` intrinsics groups (view i in group i % cameras, focal 1x down to 0.7x);
    ``wide_baseline`` arc step 25 degrees (or the number of degrees given) instead of 10;
    ``gap_deg`` that many more degrees between the two halves of the arc (a weak link);
    ``principal_offset`` (dx, dy) principal point off the centre by dx * width, dy * height pixels;
    ``focal_scale`` focal length times this (above 1: narrower field of view).
    ``layout="turntable"``: a low-texture object on a dark background seen from a ring, the lamp turning
    with the camera (:mod:`pipeline.synth.turntable`; with ``texture``, ``rotate_views`` and ``focal_scale``);
    ``look="hard"`` renders it as real captures of small plaster objects look (a darker object, a sheen on
    every face, cast shadows, a soft lens and JPEG: :mod:`pipeline.synth.render`).
    ``layout="street"``: a camera walking past a long row of building fronts, each view overlapping only its
    neighbours (:mod:`pipeline.synth.street`: the shape of large captures; no other option).
    """
    check_options(n_images, size, texture)
    key = (seed,)
    if layout == "turntable":
        if cameras != 1 or wide_baseline or gap_deg or tuple(principal_offset) != (0.0, 0.0):
            raise ValueError("the turntable layout takes texture, rotate_views and focal_scale only")
        planes, views = design_turntable(key, n_images, size, rotate_views=rotate_views, focal_scale=focal_scale)
        look = look or "turntable"
        if look not in ("turntable", "hard"):
            raise ValueError(f"a turntable's look is 'turntable' or 'hard', got {look!r}")
    elif layout == "arc":
        planes, views = design_scene(key, n_images, size, rotate_views=rotate_views, cameras=cameras,
                                     wide_baseline=wide_baseline, gap_deg=gap_deg, principal_offset=principal_offset,
                                     focal_scale=focal_scale)
        if look not in (None, "daylight"):
            raise ValueError(f"the arc layout has the daylight look only, got {look!r}")
        look = "daylight"
    elif layout == "street":
        if (cameras != 1 or wide_baseline or gap_deg or tuple(principal_offset) != (0.0, 0.0) or focal_scale != 1.0
                or rotate_views or texture != "normal" or look not in (None, "daylight")):
            raise ValueError("the street layout takes no other option")
        planes, views = design_street(key, n_images, size)
        look = "daylight"
    else:
        raise ValueError(f"layout must be 'arc', 'turntable' or 'street', got {layout!r}")
    names = [f"{i:04d}.png" for i in range(n_images)]
    result = SynthScene.from_views(Path(out_dir), dataset, scene, (size[0], size[1]), seed, names, planes, views)
    result.image_dir.mkdir(parents=True, exist_ok=True)
    for name, image in zip(names, render_views(key, planes, views, texture, look)):
        write_png(result.image_dir / name, image)
    remove_stale_images(result.image_dir, names)
    write_text_atomic(result.scene_json, _scene_to_json(result))
    _write_csvs(result)
    logger.info("synth: wrote %d images (%dx%d) to %s; labels %s, thresholds %s, calibration %s, scene %s",
                n_images, size[0], size[1], result.image_dir, result.labels_csv, result.thresholds_csv,
                result.calibration_csv, result.scene_json)
    return result


def _write_csvs(scene: SynthScene) -> None:
    """Write (merge) train_labels.csv, train_thresholds.csv and calibration.csv for this scene."""
    rel = scene.labels_image_path
    labels = [
        [scene.dataset, scene.scene, rel[n], cells(scene.R[n]), cells(scene.t[n])]
        for n in scene.names
    ]
    calibration = [
        [scene.dataset, scene.scene, rel[n], cells(scene.K[n]),
         str(scene.image_size(n)[0]), str(scene.image_size(n)[1])]
        for n in scene.names
    ]
    radius = scene.rig_radius
    thresholds = [[
        scene.dataset, scene.scene,
        centre_thresholds(radius),
        ";".join(str(d) for d in range(1, 11)),
        ";".join(fmt_g(x) for x in np.geomspace(0.01 * radius, 0.2 * radius, 10)),
        fmt_g(radius),
    ]]
    merge_csv(scene.labels_csv, LABEL_COLUMNS, labels, scene.dataset, scene.scene)
    merge_csv(scene.thresholds_csv, THRESHOLD_COLUMNS, thresholds, scene.dataset, scene.scene)
    merge_csv(scene.calibration_csv, CALIBRATION_COLUMNS, calibration, scene.dataset, scene.scene)
