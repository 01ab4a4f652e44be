"""Scene geometry of the synthetic scene: textured rectangles, the scene layout and the cameras."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ARC_STEP_DEG = 10.0  # azimuth step between consecutive cameras while the arc is shorter than a ring
RING_RADIUS_M = 6.0
TOWER_RADIUS_M = 1.8
TOWER_HEIGHT_M = 3.0
WALL_RADIUS_M = 11.0
WALL_HEIGHT_M = 4.0
GROUND_HALF_M = 12.0
TEXEL_M = 0.012  # texture resolution of the near surfaces; the perimeter walls use twice that
WIDE_ARC_STEP_DEG = 25.0  # arc step of ``wide_baseline=True``
FOCAL_GROUP_MIN = 0.7  # with several intrinsics groups, focal factors run from 1 down to this
ROTATION_CHOICES_DEG = (90, 180, 270)  # in-plane rotations drawn for ``rotate_views``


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
    style: str = ""  # texture style of this surface ("": the scene's)
    specular: float = 0.0  # strength of a view-dependent highlight (glossy surfaces; used by the turntable look)

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the visible side."""
        return np.cross(self.u, self.v)

    def texture_shape(self) -> tuple[int, int]:
        """(columns, rows) of texels; texel centre (a, b) lies at s = a * extent[0] / (columns - 1)."""
        return (max(2, round(self.extent[0] / self.texel_m)) + 1, max(2, round(self.extent[1] / self.texel_m)) + 1)


@dataclass(frozen=True)
class View:
    """One camera of a designed scene: intrinsics, world -> camera pose, image (width, height), in-plane rotation."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]
    rotation_deg: int = 0


class TrainLabels:
    """The label files of a synthetic root (``root/train/train_labels.csv``, ``train_thresholds.csv``)."""

    root: Path

    @property
    def labels_csv(self) -> Path:
        """``root/train/train_labels.csv``."""
        return self.root / "train" / "train_labels.csv"

    @property
    def thresholds_csv(self) -> Path:
        """``root/train/train_thresholds.csv``."""
        return self.root / "train" / "train_thresholds.csv"


@dataclass
class SynthScene(TrainLabels):
    """A rendered synthetic scene: where its files are and its exact ground truth.

    ``names`` are image file names (``0000.png``); ``K``, ``R``, ``t`` and ``image_paths`` are keyed
    by them, ``image_paths`` values are absolute, ``labels_image_path`` values are relative to
    ``root / "train"`` as in train_labels.csv. ``sizes`` holds the (width, height) of the images
    whose size differs from ``size`` (views rotated by 90 or 270 degrees), ``rotation_deg`` the
    in-plane rotation of the rotated views (the image is ``np.rot90(upright, rotation_deg // 90)``).
    ``image_folder`` overrides ``image_dir`` (the flat IMC2025 layout).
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
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    rotation_deg: dict[str, int] = field(default_factory=dict)
    image_folder: Path | None = None

    @classmethod
    def from_views(
        cls, root: Path, dataset: str, scene: str, size: tuple[int, int], seed: int, names: list[str],
        planes: list[Plane], views: list[View], image_folder: Path | None = None,
    ) -> SynthScene:
        """Ground truth of a designed scene whose views are saved as ``names``."""
        return cls(
            root=root, dataset=dataset, scene=scene, size=size, seed=seed, names=names,
            K={n: v.K for n, v in zip(names, views)}, R={n: v.R for n, v in zip(names, views)},
            t={n: v.t for n, v in zip(names, views)}, planes=planes,
            sizes={n: v.size for n, v in zip(names, views) if v.size != size},
            rotation_deg={n: v.rotation_deg for n, v in zip(names, views) if v.rotation_deg},
            image_folder=image_folder,
        )

    def image_size(self, name: str) -> tuple[int, int]:
        """(width, height) of one image."""
        return self.sizes.get(name, self.size)

    @property
    def scene_dir(self) -> Path:
        """``root/train/<dataset>/<scene>``."""
        return self.root / "train" / self.dataset / self.scene

    @property
    def image_dir(self) -> Path:
        """Folder holding the rendered images."""
        return self.image_folder if self.image_folder is not None else self.scene_dir / "images"

    @property
    def image_paths(self) -> dict[str, Path]:
        """Absolute path of every image, by name."""
        return {name: self.image_dir / name for name in self.names}

    @property
    def labels_image_path(self) -> dict[str, str]:
        """The ``image_path`` column of train_labels.csv (the bare name in the flat layout), by name."""
        if self.image_folder is not None:
            return {name: name for name in self.names}
        return {name: f"{self.dataset}/{self.scene}/images/{name}" for name in self.names}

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


def _box(
    name: str, centre: np.ndarray, half: tuple[float, float], height: float, yaw: float, texel_m: float
) -> list[Plane]:
    """Four side faces and the top of a box standing on the ground."""
    c, s = math.cos(yaw), math.sin(yaw)
    ax, ay = np.array([c, s]), np.array([-s, c])
    corners = [centre + sx * half[0] * ax + sy * half[1] * ay for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    faces = [_vertical_face(f"{name}-side{k}", corners[k], corners[(k + 1) % 4], height, texel_m) for k in range(4)]
    top_u = np.array([ax[0], ax[1], 0.0])
    top_v = np.array([ay[0], ay[1], 0.0])
    origin = np.array([corners[0][0], corners[0][1], height])
    faces.append(Plane(f"{name}-top", origin, top_u, top_v, (2 * half[0], 2 * half[1]), texel_m))
    return faces


def build_planes(rng: np.random.Generator, texel_scale: float = 1.0) -> list[Plane]:
    """Ground, central octagonal tower, small boxes and perimeter walls (all visible sides only).

    ``texel_scale`` > 1 makes every texture coarser (cheaper, for small images).
    """
    texel = TEXEL_M * texel_scale
    planes = [
        Plane(
            "ground",
            np.array([-GROUND_HALF_M, -GROUND_HALF_M, 0.0]),
            np.array([1.0, 0.0, 0.0]),
            np.array([0.0, 1.0, 0.0]),
            (2 * GROUND_HALF_M, 2 * GROUND_HALF_M),
            texel,
        )
    ]
    # The tower is taller than every camera, so its top is never visible and is left out.
    tower = _polygon(TOWER_RADIUS_M, 8, float(rng.uniform(0, math.pi / 4)))
    planes += [
        _vertical_face(f"tower{k}", tower[k], tower[(k + 1) % 8], TOWER_HEIGHT_M, texel / 2) for k in range(8)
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
            planes += _box(f"box{len(boxes) - 1}", centre, half, height, float(rng.uniform(0, math.pi)), texel)
    walls = _polygon(WALL_RADIUS_M, 16, float(rng.uniform(0, math.pi / 8)))
    # Clockwise edges, so the walls face the centre.
    planes += [
        _vertical_face(f"wall{k}", walls[(k + 1) % 16], walls[k], WALL_HEIGHT_M, 2 * texel) for k in range(16)
    ]
    return planes


def look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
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


def build_cameras(
    rng: np.random.Generator, n_images: int, size: tuple[int, int], arc_step_deg: float = ARC_STEP_DEG,
    gap_deg: float = 0.0, principal_offset: tuple[float, float] = (0.0, 0.0), focal_scale: float = 1.0,
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Shared intrinsics K and per-image (R, t) along the arc or ring described in the module docstring.

    ``gap_deg``: extra azimuth between the first and the second half of an arc (a weak link).
    ``principal_offset``: principal point moved from the centre by (dx * width, dy * height) pixels;
    ``focal_scale``: focal length multiplied by this (above 1: a narrower field of view).
    """
    width, height = size
    if not focal_scale > 0.0:
        raise ValueError(f"focal_scale must be positive, got {focal_scale}")
    dx, dy = (float(v) for v in principal_offset)
    if not (abs(dx) <= 0.25 and abs(dy) <= 0.25):  # also rejects nan
        raise ValueError(f"principal_offset: shares of the image size within +-0.25, got {principal_offset}")
    focal = float(rng.uniform(1.05, 1.25)) * max(width, height) * float(focal_scale)
    K = np.array([[focal, 0.0, (width - 1) / 2 + dx * width], [0.0, focal, (height - 1) / 2 + dy * height],
                  [0.0, 0.0, 1.0]])
    full_ring = n_images * arc_step_deg >= 360.0
    if gap_deg != 0.0 and not (gap_deg > 0 and not full_ring and n_images * arc_step_deg + gap_deg < 360.0):
        raise ValueError(f"gap_deg={gap_deg}: a gap needs an arc shorter than the full ring "
                         f"({n_images} views x {arc_step_deg} degrees + the gap < 360)")
    step = 360.0 / n_images if full_ring else arc_step_deg
    start = float(rng.uniform(0, 360))
    poses = []
    for i in range(n_images):
        offset = i * step if full_ring else (i - (n_images - 1) / 2) * step
        offset += (gap_deg / 2) * (1 if 2 * i >= n_images else -1)
        azimuth = math.radians(start + offset + rng.uniform(-0.15, 0.15) * step)
        radius = RING_RADIUS_M + rng.uniform(-0.3, 0.3)
        z = 1.5 + 0.45 * math.sin(0.7 * i) + rng.uniform(-0.1, 0.1)
        centre = np.array([radius * math.cos(azimuth), radius * math.sin(azimuth), z])
        target = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.2 + rng.uniform(-0.15, 0.15)])
        poses.append(look_at(centre, target, math.radians(rng.uniform(-3, 3))))
    return K, poses


def arc_step(wide_baseline: bool | float) -> float:
    """Arc step in degrees: 10 by default, 25 for ``wide_baseline=True``, or the number given."""
    if wide_baseline is True:
        return WIDE_ARC_STEP_DEG
    if wide_baseline is False or wide_baseline is None:
        return ARC_STEP_DEG
    step = float(wide_baseline)
    if not 0.0 < step <= 180.0:
        raise ValueError(f"wide_baseline: arc step must be in (0, 180] degrees, got {wide_baseline}")
    return step


def focal_factors(n_cameras: int) -> list[float]:
    """Focal factor of each intrinsics group: 1 for one group, else evenly from 1 down to FOCAL_GROUP_MIN."""
    if n_cameras < 1:
        raise ValueError(f"cameras must be >= 1, got {n_cameras}")
    if n_cameras == 1:
        return [1.0]
    return [float(f) for f in np.linspace(1.0, FOCAL_GROUP_MIN, n_cameras)]


def scale_focal(K: np.ndarray, factor: float) -> np.ndarray:
    """Copy of K with both focal lengths multiplied by ``factor`` (principal point kept)."""
    out = K.copy()
    if factor != 1.0:
        out[0, 0] *= factor
        out[1, 1] *= factor
    return out


def choose_rotations(
    rotate_views: Sequence[int] | Mapping[int, int] | float | None, n_images: int, rng: np.random.Generator
) -> dict[int, int]:
    """In-plane rotation (degrees, counter-clockwise) of each rotated view index.

    ``rotate_views`` is a mapping index -> 90/180/270, a list of indices or a fraction of the views
    (indices drawn from ``rng``); angles not given are drawn from ROTATION_CHOICES_DEG.
    """
    if rotate_views is None:
        return {}
    if isinstance(rotate_views, Mapping):
        chosen = {int(i): int(d) % 360 for i, d in rotate_views.items()}
    else:
        if isinstance(rotate_views, bool):
            raise TypeError("rotate_views: give a fraction, a list of view indices or a mapping index -> degrees")
        if isinstance(rotate_views, (int, float)):
            fraction = float(rotate_views)
            if not 0.0 <= fraction <= 1.0:
                raise ValueError(f"rotate_views: a fraction must be in [0, 1], got {rotate_views}")
            count = round(fraction * n_images)
            indices = sorted(int(i) for i in rng.choice(n_images, size=count, replace=False))
        else:
            indices = sorted({int(i) for i in rotate_views})
        angles = rng.choice(ROTATION_CHOICES_DEG, size=len(indices)).tolist()
        chosen = dict(zip(indices, (int(a) for a in angles)))
    for index, degrees in chosen.items():
        if not 0 <= index < n_images:
            raise ValueError(f"rotate_views: view index {index} out of range for {n_images} images")
        if degrees % 90:
            raise ValueError(f"rotate_views: rotation must be a multiple of 90 degrees, got {degrees}")
    return {i: d for i, d in sorted(chosen.items()) if d}


def rotate_camera(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int], degrees: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """The camera rolled about its optical axis so that its image is ``np.rot90(image, degrees // 90)``.

    Returns (K, R, t, size); exact (the matrices only permute and negate entries).
    """
    K, R, t = K.copy(), R.copy(), t.copy()
    width, height = size
    for _ in range((degrees // 90) % 4):
        # np.rot90 by one quarter turn: pixel (u, v) -> (v, W - 1 - u); camera axes (x, y, z) -> (y, -x, z).
        M = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, width - 1.0], [0.0, 0.0, 1.0]])
        P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        K, R, t = M @ K @ P.T, P @ R, P @ t
        width, height = height, width
    return K + 0.0, R, t, (width, height)  # + 0.0 turns -0.0 entries into 0.0


def design_scene(
    key: Sequence[int],
    n_images: int,
    size: tuple[int, int],
    rotate_views: Sequence[int] | Mapping[int, int] | float | None = None,
    cameras: int = 1,
    wide_baseline: bool | float = False,
    texel_scale: float = 1.0,
    gap_deg: float = 0.0,
    principal_offset: tuple[float, float] = (0.0, 0.0),
    focal_scale: float = 1.0,
) -> tuple[list[Plane], list[View]]:
    """Planes and views of one scene, drawn from the rng streams ``[*key, 0]`` (layout) and ``[*key, 3]`` (rotations).

    View i belongs to intrinsics group ``i % cameras`` (focal factors from :func:`focal_factors`).
    """
    rng = np.random.default_rng([*key, 0])
    planes = build_planes(rng, texel_scale)
    K, poses = build_cameras(rng, n_images, size, arc_step(wide_baseline), gap_deg, principal_offset, focal_scale)
    factors = focal_factors(cameras)
    rotations = choose_rotations(rotate_views, n_images, np.random.default_rng([*key, 3]))
    views = []
    for i, (R, t) in enumerate(poses):
        K_i = scale_focal(K, factors[i % len(factors)])
        degrees = rotations.get(i, 0)
        if degrees:
            views.append(View(*rotate_camera(K_i, R, t, size, degrees), rotation_deg=degrees))
        else:
            views.append(View(K_i, R, t, size))
    return planes, views
