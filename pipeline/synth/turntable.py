"""The turntable scene: a small low-texture object on a dark background, photographed from a ring.

It reproduces what breaks real turntable captures (the Middlebury temple rings, objects on a
rotating stage): a plaster-like object whose faces carry only faint texture, a black background
with nothing to match, a light that turns with the camera (the object turns under a fixed lamp,
so each face's shading changes from view to view), glossy faces whose highlight moves with the
view, and a colonnade of identical pillars with a regular pattern (repetitive structure).

The object (about 1.7 m x 0.8 m x 1.15 m, world z up, centred near the origin): a base slab, a
step, five pillars (three in front, two behind), an altar, a side annex, an architrave, a roof slab
and a pediment over the front half, each face its own rectangle. Cameras sit on a
ring of radius ``TURNTABLE_RADIUS_M`` at ``TURNTABLE_ELEVATION_DEG``, evenly spaced in azimuth
(48 views: 7.5 degrees apart; a sparse ring of 16: 22.5 degrees), looking at the object's centre.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.synth.geometry import Plane, View, choose_rotations, look_at, rotate_camera

TURNTABLE_RADIUS_M = 3.0
TURNTABLE_ELEVATION_DEG = 28.0
OBJECT_TEXEL_M = 0.004
PILLAR_SPECULAR = 0.0  # pillars: the repetitive part
GLOSSY_SPECULAR = 0.5  # steps and roof: glossy faces


def _box(name: str, centre: tuple[float, float], half: tuple[float, float], z0: float, z1: float, texel: float,
         style: str = "plaster", specular: float = 0.0, top: bool = True) -> list[Plane]:
    """The four side faces (outward) and, with ``top``, the top of an axis-aligned box from z0 to z1."""
    cx, cy = centre
    hx, hy = half
    corners = [np.array([cx - hx, cy - hy]), np.array([cx + hx, cy - hy]), np.array([cx + hx, cy + hy]),
               np.array([cx - hx, cy + hy])]
    faces = []
    for k in range(4):
        p0, p1 = corners[k], corners[(k + 1) % 4]
        edge = np.array([p1[0] - p0[0], p1[1] - p0[1], 0.0])
        width = float(np.linalg.norm(edge))
        # Counter-clockwise corners: edge x z points outwards.
        faces.append(Plane(f"{name}-side{k}", np.array([p0[0], p0[1], z0]), edge / width, np.array([0.0, 0.0, 1.0]),
                           (width, z1 - z0), texel, style, specular))
    if top:
        faces.append(Plane(f"{name}-top", np.array([cx - hx, cy - hy, z1]), np.array([1.0, 0.0, 0.0]),
                           np.array([0.0, 1.0, 0.0]), (2 * hx, 2 * hy), texel, style, specular))
    return faces


def build_object(texel_scale: float = 1.0) -> list[Plane]:
    """The temple-like object (see the module docstring); pillars carry the ``repetitive`` texture,
    steps and roof are glossy."""
    t = OBJECT_TEXEL_M * texel_scale
    planes = _box("base", (0.0, 0.0), (0.6, 0.4), -0.45, -0.33, t)
    planes += _box("step", (0.0, 0.0), (0.52, 0.33), -0.33, -0.26, t, specular=GLOSSY_SPECULAR)
    # Three pillars in front, two behind, an altar off the centre and an annex on one side: the object is not
    # symmetric (a symmetric, textureless one makes opposite views look alike, a different failure).
    columns = [(float(x), -0.22) for x in np.linspace(-0.4, 0.4, 3)] + [(-0.4, 0.22), (0.4, 0.22)]
    for k, (x, y) in enumerate(columns):
        planes += _box(f"pillar{k}", (x, y), (0.05, 0.05), -0.26, 0.38, t, style="repetitive", specular=PILLAR_SPECULAR,
                       top=False)
    planes += _box("altar", (0.12, 0.08), (0.09, 0.07), -0.26, -0.02, t)
    planes += _box("annex", (-0.78, 0.12), (0.16, 0.2), -0.45, -0.12, t, specular=GLOSSY_SPECULAR)
    planes += _box("architrave", (0.0, 0.0), (0.5, 0.3), 0.38, 0.47, t)
    planes += _box("roof", (0.0, 0.0), (0.58, 0.37), 0.47, 0.6, t, specular=GLOSSY_SPECULAR)
    planes += _box("pediment", (0.0, -0.18), (0.45, 0.12), 0.6, 0.7, t)
    return planes


def turntable_cameras(rng: np.random.Generator, n_images: int, size: tuple[int, int], focal_scale: float = 1.0
                      ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Shared K and per-image (R, t) on the ring, evenly spaced from a random start azimuth."""
    width, height = size
    focal = float(rng.uniform(1.3, 1.45)) * max(width, height) * float(focal_scale)
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    start = float(rng.uniform(0, 360))
    elevation = math.radians(TURNTABLE_ELEVATION_DEG)
    poses = []
    for i in range(n_images):
        azimuth = math.radians(start + 360.0 * i / n_images + rng.uniform(-0.5, 0.5))
        radius = TURNTABLE_RADIUS_M + rng.uniform(-0.02, 0.02)  # a turntable: the distance barely changes
        centre = radius * np.array([math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                                    math.sin(elevation)])
        target = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.05])
        poses.append(look_at(centre, target, math.radians(rng.uniform(-1, 1))))
    return K, poses


def design_turntable(key: Sequence[int], n_images: int, size: tuple[int, int],
                     rotate_views: Sequence[int] | Mapping[int, int] | float | None = None,
                     texel_scale: float = 1.0, focal_scale: float = 1.0) -> tuple[list[Plane], list[View]]:
    """Planes and views of a turntable scene, from the rng streams ``[*key, 0]`` (cameras) and ``[*key, 3]`` (rotations)."""
    planes = build_object(texel_scale)
    K, poses = turntable_cameras(np.random.default_rng([*key, 0]), n_images, size, focal_scale)
    rotations = choose_rotations(rotate_views, n_images, np.random.default_rng([*key, 3]))
    views = []
    for i, (R, t) in enumerate(poses):
        degrees = rotations.get(i, 0)
        views.append(View(*rotate_camera(K, R, t, size, degrees), rotation_deg=degrees) if degrees else View(K, R, t, size))
    return planes, views
