"""Synthetic scene with exact ground truth, written in the Kaggle IMC2023 layout.

``python -m pipeline synth --out DIR`` renders N views of a textured, piecewise-planar scene
and writes::

    DIR/train/<dataset>/<scene>/images/0000.png ...   rendered views (PNG, lossless)
    DIR/train/<dataset>/<scene>/scene.json            planes + cameras, for load_scene()
    DIR/train/train_labels.csv                        dataset,scene,image_path,rotation_matrix,translation_vector
    DIR/train/train_thresholds.csv                    dataset,scene,thresholds,rotation_thresholds_deg,...
    DIR/train/calibration.csv                         dataset,scene,image_path,calibration_matrix,width,height

Rows of other (dataset, scene) pairs already in those CSVs are kept, so several scenes can share one DIR.

The scene: a textured ground plane, a central octagonal tower (3 m tall, which hides the far side
of the scene, so opposite views share almost nothing), a few small boxes around it, and a ring of
inward-facing perimeter walls as background. Every surface is a rectangle with its own
non-repeating procedural texture (multi-scale noise, blobs, stripes, glyphs).

Cameras look at the tower from a ring of radius about 6 m, 10 degrees apart along an arc for
fewer than 36 images (consecutive views overlap strongly) and evenly spread on the full ring
from 36 images on (so far-apart views do not overlap and pair retrieval matters).

Conventions (the same as IMC2023 and COLMAP's ``cam_from_world``):

* world -> camera: ``x_cam = R @ x_world + t`` (metres, world z axis up); camera centre ``-R.T @ t``.
* pixels: ``(u, v, 1) ~ K @ x_cam`` gives coordinates in which integer values are pixel
  *centres* (OpenCV convention; COLMAP's keypoints are these plus 0.5). K has the principal
  point at the image centre ``((W - 1) / 2, (H - 1) / 2)`` in this convention.
* rendering is exact per pixel centre: each rectangle's texture is mapped with its
  plane-induced homography (``cv2.warpPerspective``) and occlusion is resolved with a
  per-pixel inverse-depth buffer computed analytically from the ray/plane intersection.

Everything is drawn from ``numpy.random.default_rng`` streams keyed by the seed, so the same
arguments give byte-identical files.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.atomic import atomic_path, write_csv_atomic, write_text_atomic

logger = logging.getLogger(__name__)

LABEL_COLUMNS = ["dataset", "scene", "image_path", "rotation_matrix", "translation_vector"]
THRESHOLD_COLUMNS = [
    "dataset", "scene", "thresholds", "rotation_thresholds_deg", "translation_thresholds_m", "rig_radius_m",
]
CALIBRATION_COLUMNS = ["dataset", "scene", "image_path", "calibration_matrix", "width", "height"]

ARC_STEP_DEG = 10.0  # azimuth step between consecutive cameras while the arc is shorter than a ring
RING_RADIUS_M = 6.0
TOWER_RADIUS_M = 1.8
TOWER_HEIGHT_M = 3.0
WALL_RADIUS_M = 11.0
WALL_HEIGHT_M = 4.0
GROUND_HALF_M = 12.0
TEXEL_M = 0.012  # texture resolution of the near surfaces; the perimeter walls use twice that


@dataclass(frozen=True)
class Plane:
    """A textured rectangle ``origin + s * u + r * v`` for 0 <= s <= extent[0], 0 <= r <= extent[1].

    ``u`` and ``v`` are orthonormal; the visible side is the one ``normal = u x v`` points to.
    """

    name: str
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    extent: tuple[float, float]
    texel_m: float

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the visible side."""
        return np.cross(self.u, self.v)

    def texture_shape(self) -> tuple[int, int]:
        """(columns, rows) of texels; texel centre (a, b) lies at s = a * extent[0] / (columns - 1)."""
        return (max(2, round(self.extent[0] / self.texel_m)) + 1, max(2, round(self.extent[1] / self.texel_m)) + 1)


@dataclass
class SynthScene:
    """A rendered synthetic scene: where its files are and its exact ground truth.

    ``names`` are image file names (``0000.png``); ``K``, ``R``, ``t`` and ``image_paths`` are keyed
    by them, ``image_paths`` values are absolute, ``labels_image_path`` values are relative to
    ``root / "train"`` as in train_labels.csv.
    """

    root: Path
    dataset: str
    scene: str
    size: tuple[int, int]
    seed: int
    names: list[str]
    K: dict[str, np.ndarray]
    R: dict[str, np.ndarray]
    t: dict[str, np.ndarray]
    planes: list[Plane]

    @property
    def scene_dir(self) -> Path:
        """``root/train/<dataset>/<scene>``."""
        return self.root / "train" / self.dataset / self.scene

    @property
    def image_dir(self) -> Path:
        """Folder holding the rendered images."""
        return self.scene_dir / "images"

    @property
    def image_paths(self) -> dict[str, Path]:
        """Absolute path of every image, by name."""
        return {name: self.image_dir / name for name in self.names}

    @property
    def labels_image_path(self) -> dict[str, str]:
        """The ``image_path`` column of train_labels.csv, by name."""
        return {name: f"{self.dataset}/{self.scene}/images/{name}" for name in self.names}

    @property
    def labels_csv(self) -> Path:
        """``root/train/train_labels.csv``."""
        return self.root / "train" / "train_labels.csv"

    @property
    def thresholds_csv(self) -> Path:
        """``root/train/train_thresholds.csv``."""
        return self.root / "train" / "train_thresholds.csv"

    @property
    def calibration_csv(self) -> Path:
        """``root/train/calibration.csv`` (intrinsics, for evaluation only)."""
        return self.root / "train" / "calibration.csv"

    @property
    def scene_json(self) -> Path:
        """The stored scene definition read by :func:`load_scene`."""
        return self.scene_dir / "scene.json"

    def centre(self, name: str) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R[name].T @ self.t[name]

    @property
    def rig_radius(self) -> float:
        """Mean distance of the camera centres from their centroid (as in the IMC2023 thresholds file)."""
        centres = np.array([self.centre(n) for n in self.names])
        return float(np.linalg.norm(centres - centres.mean(axis=0), axis=1).mean())


# ----------------------------------------------------------------------------------------------
# Scene geometry


def _vertical_face(name: str, p0: np.ndarray, p1: np.ndarray, height: float, texel_m: float) -> Plane:
    """Vertical rectangle standing on the ground segment p0 -> p1; visible from the side ``(p1 - p0) x z``."""
    edge = np.array([p1[0] - p0[0], p1[1] - p0[1], 0.0])
    width = float(np.linalg.norm(edge))
    u = edge / width
    v = np.array([0.0, 0.0, 1.0])  # normal u x v = edge x z
    origin = np.array([p0[0], p0[1], 0.0])
    return Plane(name, origin, u, v, (width, height), texel_m)


def _polygon(radius: float, sides: int, phase: float) -> list[np.ndarray]:
    """Counter-clockwise regular polygon vertices in the ground plane."""
    angles = phase + 2 * math.pi * np.arange(sides) / sides
    return list(radius * np.column_stack([np.cos(angles), np.sin(angles)]))


def _box(name: str, centre: np.ndarray, half: tuple[float, float], height: float, yaw: float) -> list[Plane]:
    """Four side faces and the top of a box standing on the ground."""
    c, s = math.cos(yaw), math.sin(yaw)
    ax, ay = np.array([c, s]), np.array([-s, c])
    corners = [centre + sx * half[0] * ax + sy * half[1] * ay for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    faces = [_vertical_face(f"{name}-side{k}", corners[k], corners[(k + 1) % 4], height, TEXEL_M) for k in range(4)]
    top_u = np.array([ax[0], ax[1], 0.0])
    top_v = np.array([ay[0], ay[1], 0.0])
    origin = np.array([corners[0][0], corners[0][1], height])
    faces.append(Plane(f"{name}-top", origin, top_u, top_v, (2 * half[0], 2 * half[1]), TEXEL_M))
    return faces


def _build_planes(rng: np.random.Generator) -> list[Plane]:
    """Ground, central octagonal tower, small boxes and perimeter walls (all visible sides only)."""
    planes = [
        Plane(
            "ground",
            np.array([-GROUND_HALF_M, -GROUND_HALF_M, 0.0]),
            np.array([1.0, 0.0, 0.0]),
            np.array([0.0, 1.0, 0.0]),
            (2 * GROUND_HALF_M, 2 * GROUND_HALF_M),
            TEXEL_M,
        )
    ]
    # The tower is taller than every camera, so its top is never visible and is left out.
    tower = _polygon(TOWER_RADIUS_M, 8, float(rng.uniform(0, math.pi / 4)))
    planes += [
        _vertical_face(f"tower{k}", tower[k], tower[(k + 1) % 8], TOWER_HEIGHT_M, TEXEL_M / 2) for k in range(8)
    ]
    boxes: list[tuple[np.ndarray, float]] = []
    while len(boxes) < 6:
        half = (float(rng.uniform(0.15, 0.35)), float(rng.uniform(0.15, 0.35)))
        height = float(rng.uniform(0.25, 0.8))
        angle = float(rng.uniform(0, 2 * math.pi))
        radius = float(rng.uniform(2.5, 3.8))
        centre = radius * np.array([math.cos(angle), math.sin(angle)])
        reach = math.hypot(*half)
        if all(np.linalg.norm(centre - c) > reach + r + 0.2 for c, r in boxes):
            boxes.append((centre, reach))
            planes += _box(f"box{len(boxes) - 1}", centre, half, height, float(rng.uniform(0, math.pi)))
    walls = _polygon(WALL_RADIUS_M, 16, float(rng.uniform(0, math.pi / 8)))
    # Clockwise edges, so the walls face the centre.
    planes += [
        _vertical_face(f"wall{k}", walls[(k + 1) % 16], walls[k], WALL_HEIGHT_M, 2 * TEXEL_M) for k in range(16)
    ]
    return planes


def _look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, t) of a camera at ``centre`` looking at ``target`` (image y axis down)."""
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    c, s = math.cos(roll), math.sin(roll)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    return R, -R @ centre


def _build_cameras(
    rng: np.random.Generator, n_images: int, size: tuple[int, int]
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Shared intrinsics K and per-image (R, t) along the arc or ring described in the module docstring."""
    width, height = size
    focal = float(rng.uniform(1.05, 1.25)) * max(width, height)
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    full_ring = n_images * ARC_STEP_DEG >= 360.0
    step = 360.0 / n_images if full_ring else ARC_STEP_DEG
    start = float(rng.uniform(0, 360))
    poses = []
    for i in range(n_images):
        offset = i * step if full_ring else (i - (n_images - 1) / 2) * step
        azimuth = math.radians(start + offset + rng.uniform(-0.15, 0.15) * step)
        radius = RING_RADIUS_M + rng.uniform(-0.3, 0.3)
        z = 1.5 + 0.45 * math.sin(0.7 * i) + rng.uniform(-0.1, 0.1)
        centre = np.array([radius * math.cos(azimuth), radius * math.sin(azimuth), z])
        target = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.2 + rng.uniform(-0.15, 0.15)])
        poses.append(_look_at(centre, target, math.radians(rng.uniform(-3, 3))))
    return K, poses


# ----------------------------------------------------------------------------------------------
# Textures and rendering

NOISE_OCTAVES = ((3, 0.30), (7, 0.42), (16, 0.48), (40, 0.42), (100, 0.30))  # (cell size in texels, amplitude)
MARK_AREA = 150  # texels per random mark
MARK_MAX = 10  # largest mark radius in texels


def _texture(rng: np.random.Generator, columns: int, rows: int) -> np.ndarray:
    """Non-repeating RGB texture: multi-scale noise, blobs, bars, stripes and glyphs (uint8, rows x columns x 3)."""
    image = np.full((rows, columns, 3), 0.5, np.float32) + rng.uniform(-0.15, 0.15, 3).astype(np.float32)
    for cell, amplitude in NOISE_OCTAVES:
        grid = rng.random((rows // cell + 3, columns // cell + 3, 3), dtype=np.float32) - 0.5
        grid = cv2.resize(grid, (grid.shape[1] * cell, grid.shape[0] * cell), interpolation=cv2.INTER_CUBIC)
        image += amplitude * grid[cell : cell + rows, cell : cell + columns]
    canvas = np.clip(image * 255, 0, 255).astype(np.uint8)
    n = max(8, rows * columns // MARK_AREA)
    # Draw every mark's parameters at once (one rng call per parameter, not per mark).
    kinds = rng.integers(0, 5, n).tolist()
    colours = rng.integers(0, 256, (n, 3)).tolist()
    centres = np.column_stack([rng.integers(0, columns, n), rng.integers(0, rows, n)]).tolist()
    sizes = rng.integers(2, MARK_MAX, (n, 2)).tolist()
    offsets = rng.integers(-4 * MARK_MAX, 4 * MARK_MAX, (n, 2)).tolist()
    angles = rng.uniform(0, 180, n).tolist()
    widths = rng.integers(1, 4, n).tolist()
    fonts = rng.integers(0, 8, n).tolist()
    scales = rng.uniform(0.3, 1.0, n).tolist()
    glyphs = rng.integers(33, 127, (n, 4)).tolist()
    lengths = rng.integers(1, 5, n).tolist()
    for i, kind in enumerate(kinds):
        (x, y), (w, h), colour = centres[i], sizes[i], tuple(colours[i])
        if kind == 0:
            cv2.circle(canvas, (x, y), w, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(canvas, (x, y), (x + 2 * w, y + 2 * h), colour, -1)
        elif kind == 2:
            cv2.ellipse(canvas, (x, y), (w, h // 2 + 1), angles[i], 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 3:
            cv2.line(canvas, (x, y), (x + offsets[i][0], y + offsets[i][1]), colour, widths[i], cv2.LINE_AA)
        else:
            text = "".join(chr(c) for c in glyphs[i][: lengths[i]])
            cv2.putText(canvas, text, (x, y), fonts[i], scales[i], colour, min(widths[i], 2), cv2.LINE_AA)
    # Band-limit a little so minified views do not alias.
    return cv2.GaussianBlur(canvas, (0, 0), 0.7)


def _texture_homography(plane: Plane, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homography from texel coordinates (centres at integers) to image pixel coordinates."""
    columns, rows = plane.texture_shape()
    du = plane.u * plane.extent[0] / (columns - 1)
    dv = plane.v * plane.extent[1] / (rows - 1)
    return K @ np.column_stack([R @ du, R @ dv, R @ plane.origin + t])


def _plane_bbox(
    plane: Plane, K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """Pixel box (x0, y0, x1, y1), end-exclusive, that can contain the plane; None when it cannot be seen."""
    centre = -R.T @ t
    if plane.normal @ (centre - plane.origin) <= 1e-9:
        return None  # seen from behind
    corners = [
        plane.origin + a * plane.extent[0] * plane.u + b * plane.extent[1] * plane.v for a in (0, 1) for b in (0, 1)
    ]
    cam = np.array([R @ c + t for c in corners])
    width, height = size
    if np.all(cam[:, 2] <= 1e-6):
        return None
    if np.any(cam[:, 2] <= 1e-6):
        return 0, 0, width, height  # crosses the camera plane: test every pixel
    pix = (K @ cam.T).T
    pix = pix[:, :2] / pix[:, 2:]
    x0, y0 = np.floor(pix.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(pix.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def _rasterise(
    planes: list[Plane],
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size: tuple[int, int],
    textures: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Per-pixel inverse depth (0 = nothing), plane index (-1 = nothing) and, with textures, float RGB."""
    width, height = size
    inv_depth = np.zeros((height, width), np.float64)
    plane_id = np.full((height, width), -1, np.int32)
    colour = np.zeros((height, width, 3), np.float32) if textures is not None else None
    K_inv = np.linalg.inv(K)
    light = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
    for index, plane in enumerate(planes):
        box = _plane_bbox(plane, K, R, t, size)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        us, vs = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
        # Plane in camera coordinates n_c . x = d_c; a pixel ray x = z K^-1 p hits it at 1/z = (K^-T n_c) . p / d_c.
        n_c = R @ plane.normal
        d_c = n_c @ (R @ plane.origin + t)
        g = K_inv.T @ n_c / d_c
        inv_z = g[0] * us + g[1] * vs + g[2]
        H = _texture_homography(plane, K, R, t)
        H_inv = np.linalg.inv(H)
        w = H_inv[2, 0] * us + H_inv[2, 1] * vs + H_inv[2, 2]
        a = (H_inv[0, 0] * us + H_inv[0, 1] * vs + H_inv[0, 2]) / w
        b = (H_inv[1, 0] * us + H_inv[1, 1] * vs + H_inv[1, 2]) / w
        columns, rows = plane.texture_shape()
        window = inv_depth[y0:y1, x0:x1]
        hit = (inv_z > 0) & (inv_z > window) & (a >= 0) & (a <= columns - 1) & (b >= 0) & (b <= rows - 1)
        if not hit.any():
            continue
        window[hit] = inv_z[hit]
        plane_id[y0:y1, x0:x1][hit] = index
        if colour is not None and textures is not None:
            shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            warped = cv2.warpPerspective(textures[index], shift @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE)
            shade = 0.6 + 0.4 * max(0.0, float(plane.normal @ light))
            colour[y0:y1, x0:x1][hit] = warped[hit].astype(np.float32) * shade
    return inv_depth, plane_id, colour


def _photograph(colour: np.ndarray, plane_id: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sky where nothing was hit, then a small brightness change and sensor noise; uint8 RGB."""
    height = colour.shape[0]
    sky = np.linspace(np.array([150, 180, 225]), np.array([205, 220, 240]), height, dtype=np.float32)
    colour = np.where((plane_id < 0)[..., None], sky[:, None, :], colour)
    gain = rng.uniform(0.9, 1.1)
    bias = rng.uniform(-8, 8)
    noisy = colour * gain + bias + rng.normal(0.0, 1.2, colour.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# Files


def _fmt(value: float) -> str:
    """Shortest round-tripping text of a float, with integers written without '.0'."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def _fmt_g(value: float) -> str:
    """Six significant digits, the style of the IMC2023 thresholds file."""
    return f"{value:.6g}"


def _merge_csv(path: Path, columns: list[str], rows: list[list[str]], dataset: str, scene: str) -> None:
    """Replace this scene's rows of a CSV (keeping other scenes' rows, sorted by dataset/scene) atomically."""
    kept: list[list[str]] = []
    if path.exists():
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header != columns:
                raise ValueError(f"{path}: unexpected header {header}, expected {columns}")
            kept = [row for row in reader if row and (row[0], row[1]) != (dataset, scene)]
    merged = sorted(kept + rows, key=lambda row: (row[0], row[1]))  # stable: keeps image order within a scene
    write_csv_atomic(path, columns, merged)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    """Encode RGB as PNG and write it atomically."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    with atomic_path(path, suffix=path.suffix) as tmp:
        tmp.write_bytes(data.tobytes())


def _scene_to_json(scene: SynthScene) -> str:
    """Scene definition (geometry and cameras, no textures) as JSON text."""
    doc = {
        "format": "pipeline.synth/1",
        "dataset": scene.dataset,
        "scene": scene.scene,
        "seed": scene.seed,
        "size": list(scene.size),
        "planes": [
            {"name": p.name, "origin": p.origin.tolist(), "u": p.u.tolist(), "v": p.v.tolist(),
             "extent": list(p.extent), "texel_m": p.texel_m}
            for p in scene.planes
        ],
        "cameras": [
            {"name": n, "K": scene.K[n].tolist(), "R": scene.R[n].tolist(), "t": scene.t[n].tolist()}
            for n in scene.names
        ],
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
        Plane(p["name"], np.array(p["origin"]), np.array(p["u"]), np.array(p["v"]), tuple(p["extent"]), p["texel_m"])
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
    )


def make_scene(
    out_dir: str | Path,
    n_images: int = 12,
    seed: int = 0,
    size: tuple[int, int] = (640, 480),
    dataset: str = "synthetic",
    scene: str = "box-scene",
) -> SynthScene:
    """Render the synthetic scene into ``out_dir`` in IMC2023 layout and return its ground truth."""
    if n_images < 2:
        raise ValueError(f"need at least 2 images, got {n_images}")
    width, height = size
    if width < 16 or height < 16:
        raise ValueError(f"image size {size} is too small")
    geometry_rng = np.random.default_rng([seed, 0])
    planes = _build_planes(geometry_rng)
    K, poses = _build_cameras(geometry_rng, n_images, size)
    names = [f"{i:04d}.png" for i in range(n_images)]
    result = SynthScene(
        root=Path(out_dir), dataset=dataset, scene=scene, size=(width, height), seed=seed, names=names,
        K={n: K.copy() for n in names}, R={n: R for n, (R, _) in zip(names, poses)},
        t={n: t for n, (_, t) in zip(names, poses)}, planes=planes,
    )
    texture_rng = np.random.default_rng([seed, 1])
    textures = [_texture(texture_rng, *plane.texture_shape()) for plane in planes]

    result.image_dir.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        _, plane_id, colour = _rasterise(planes, K, result.R[name], result.t[name], size, textures)
        assert colour is not None
        _write_png(result.image_dir / name, _photograph(colour, plane_id, np.random.default_rng([seed, 2, i])))
    for stale in sorted(set(p.name for p in result.image_dir.glob("*.png")) - set(names)):
        (result.image_dir / stale).unlink()
        logger.info("removed stale image %s", result.image_dir / stale)
    write_text_atomic(result.scene_json, _scene_to_json(result))
    _write_csvs(result)
    logger.info("synth: wrote %d images (%dx%d) to %s; labels %s, thresholds %s, calibration %s, scene %s",
                n_images, width, height, result.image_dir, result.labels_csv, result.thresholds_csv,
                result.calibration_csv, result.scene_json)
    return result


def _write_csvs(scene: SynthScene) -> None:
    """Write (merge) train_labels.csv, train_thresholds.csv and calibration.csv for this scene."""
    rel = scene.labels_image_path
    labels = [
        [scene.dataset, scene.scene, rel[n], ";".join(_fmt(x) for x in scene.R[n].ravel()),
         ";".join(_fmt(x) for x in scene.t[n])]
        for n in scene.names
    ]
    calibration = [
        [scene.dataset, scene.scene, rel[n], ";".join(_fmt(x) for x in scene.K[n].ravel()), str(scene.size[0]),
         str(scene.size[1])]
        for n in scene.names
    ]
    radius = scene.rig_radius
    thresholds = [[
        scene.dataset, scene.scene,
        ";".join(_fmt_g(radius * f) for f in (0.0025, 0.005, 0.01, 0.02, 0.05, 0.1)),
        ";".join(str(d) for d in range(1, 11)),
        ";".join(_fmt_g(x) for x in np.geomspace(0.01 * radius, 0.2 * radius, 10)),
        _fmt_g(radius),
    ]]
    _merge_csv(scene.labels_csv, LABEL_COLUMNS, labels, scene.dataset, scene.scene)
    _merge_csv(scene.thresholds_csv, THRESHOLD_COLUMNS, thresholds, scene.dataset, scene.scene)
    _merge_csv(scene.calibration_csv, CALIBRATION_COLUMNS, calibration, scene.dataset, scene.scene)


# ----------------------------------------------------------------------------------------------
# Ground-truth covisibility


def render_depth(scene: SynthScene, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-pixel depth (z in camera coordinates, inf where nothing) and plane index (-1) of one view."""
    inv_depth, plane_id, _ = _rasterise(scene.planes, scene.K[name], scene.R[name], scene.t[name], scene.size)
    with np.errstate(divide="ignore"):
        return np.where(inv_depth > 0, 1.0 / inv_depth, np.inf), plane_id


def covisible_pairs(scene: SynthScene, min_overlap: float = 0.1, stride: int = 8) -> list[tuple[str, str, float]]:
    """Ground-truth covisible image pairs ``(name_a, name_b, overlap)`` with overlap >= min_overlap, a < b.

    overlap(A -> B) is the fraction of A's pixels (sampled every ``stride`` pixels) whose surface
    point projects inside B and is the surface B sees at that pixel. Visibility is decided by
    plane identity at the nearest pixel of B, which is exact for this piecewise-planar scene (a
    rectangle cannot occlude itself). The pair's overlap is the minimum of both directions.
    Cost: about 1 ms per pair at 640x480 with stride 8 (4800 samples per image).
    """
    width, height = scene.size
    vs, us = np.mgrid[0:height:stride, 0:width:stride]
    pixels = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)]).astype(np.float64)
    total = pixels.shape[1]
    points: dict[str, np.ndarray] = {}
    planes_seen: dict[str, np.ndarray] = {}
    id_buffers: dict[str, np.ndarray] = {}
    for name in scene.names:
        depth, plane_id = render_depth(scene, name)
        id_buffers[name] = plane_id
        sampled = plane_id[vs.ravel(), us.ravel()]
        keep = sampled >= 0
        rays = np.linalg.inv(scene.K[name]) @ pixels[:, keep]
        cam = rays * depth[vs.ravel(), us.ravel()][keep]
        points[name] = scene.R[name].T @ (cam - scene.t[name][:, None])
        planes_seen[name] = sampled[keep]

    def overlap(a: str, b: str) -> float:
        cam = scene.R[b] @ points[a] + scene.t[b][:, None]
        front = cam[2] > 1e-9
        pix = scene.K[b] @ cam[:, front]
        u = np.rint(pix[0] / pix[2]).astype(np.int64)
        v = np.rint(pix[1] / pix[2]).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = id_buffers[b][v[inside], u[inside]] == planes_seen[a][front][inside]
        return float(seen.sum()) / total

    pairs = []
    for i, a in enumerate(scene.names):
        for b in scene.names[i + 1 :]:
            score = min(overlap(a, b), overlap(b, a))
            if score >= min_overlap:
                pairs.append((a, b, score))
    return pairs


# ----------------------------------------------------------------------------------------------
# Command line


def _parse_size(text: str) -> tuple[int, int]:
    """Parse 'WxH' into (W, H)."""
    try:
        width, height = (int(x) for x in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WxH such as 640x480, got {text!r}") from exc
    return width, height


def cli(argv: list[str]) -> int:
    """``python -m pipeline synth``: render the synthetic scene (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline synth",
        description="Render a synthetic piecewise-planar scene with exact ground truth in Kaggle IMC2023 layout.",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder (gets train/...)")
    parser.add_argument("--images", type=int, default=12, help="number of views (default 12; >=36 spans a full ring)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed -> byte-identical files")
    parser.add_argument("--size", type=_parse_size, default=(640, 480), help="image size WxH (default 640x480)")
    parser.add_argument("--dataset", default="synthetic", help="dataset name (default synthetic)")
    parser.add_argument("--scene", default="box-scene", help="scene name (default box-scene)")
    args = parser.parse_args(argv)
    make_scene(args.out, n_images=args.images, seed=args.seed, size=args.size, dataset=args.dataset, scene=args.scene)
    return 0
