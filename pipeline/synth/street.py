"""The street scene: a long row of building fronts photographed by a camera walking past them.

It is the shape of the captures that grow large (a street, a facade survey, a drive): each view overlaps only
its neighbours, so the pair graph is a long chain and a scene of N views has about N * ``STREET_STEP_M`` metres
of street. The buildings (5-12 m wide, 6-14 m tall) stand at different setbacks (``STREET_FACADE_M`` plus 0-2.5 m,
their side walls visible where the setback changes), on a textured ground, with kiosk-like boxes on the pavement
between the camera and the fronts (parallax, occlusion). Every surface has its own non-repeating texture.

The camera walks along the world x axis at about 1.6 m height, ``STREET_STEP_M`` metres between views (jittered),
facing the fronts (+y) with a few degrees of yaw, pitch and roll drawn per view.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pipeline.synth.geometry import Plane, View, _box, _vertical_face, look_at

STREET_STEP_M = 0.5  # metres walked between consecutive views
STREET_FACADE_M = 7.0  # distance from the walking line to the nearest building front
STREET_TEXEL_M = 0.02  # texture resolution of the fronts and the ground (about 1.5 px at 8 m with a 640 px image)
STREET_MARGIN_M = 12.0  # street built beyond the first and the last view
GROUND_TILE_M = 20.0  # the ground is cut into tiles this long (each its own texture)


def build_street(rng: np.random.Generator, length: float) -> list[Plane]:
    """Ground tiles, building fronts and side walls, and pavement boxes along ``length`` metres of street
    (x from ``-STREET_MARGIN_M`` to ``length + STREET_MARGIN_M``)."""
    x0, x1 = -STREET_MARGIN_M, length + STREET_MARGIN_M
    planes: list[Plane] = []
    far = STREET_FACADE_M + 3.0
    for k, start in enumerate(np.arange(x0, x1, GROUND_TILE_M)):
        end = min(float(start) + GROUND_TILE_M, x1)
        planes.append(Plane(f"ground{k}", np.array([float(start), -3.0, 0.0]), np.array([1.0, 0.0, 0.0]),
                            np.array([0.0, 1.0, 0.0]), (end - float(start), far + 3.0), STREET_TEXEL_M))
    x, previous, k = x0, None, 0
    while x < x1:
        width = float(rng.uniform(5.0, 12.0))
        setback = STREET_FACADE_M + float(rng.uniform(0.0, 2.5))
        height = float(rng.uniform(6.0, 14.0))
        end = min(x + width, x1)
        # A front along +x faces -y (towards the street): _vertical_face's visible side is (p1 - p0) x z.
        planes.append(_vertical_face(f"front{k}", np.array([x, setback]), np.array([end, setback]), height, STREET_TEXEL_M))
        if previous is not None and abs(previous[0] - setback) > 0.05:
            back, front = max(previous[0], setback), min(previous[0], setback)
            wall_height = previous[1] if previous[0] < setback else height  # the wall of the building standing forward
            if previous[0] > setback:  # this building stands forward: its left flank faces -x
                p0, p1 = np.array([x, back]), np.array([x, front])
            else:  # the previous one stands forward: its right flank faces +x
                p0, p1 = np.array([x, front]), np.array([x, back])
            planes.append(_vertical_face(f"flank{k}", p0, p1, wall_height, STREET_TEXEL_M))
        previous, x, k = (setback, height), end, k + 1
    x = x0 + float(rng.uniform(0.0, 4.0))
    k = 0
    while x < x1:
        half = (float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.2, 0.5)))
        centre = np.array([x, float(rng.uniform(2.5, 4.8))])
        planes += _box(f"kiosk{k}", centre, half, float(rng.uniform(0.5, 2.0)), float(rng.uniform(-0.3, 0.3)),
                       STREET_TEXEL_M / 2)
        x, k = x + float(rng.uniform(3.0, 9.0)), k + 1
    return planes


def street_cameras(rng: np.random.Generator, n_images: int, size: tuple[int, int]
                   ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Shared K and per-view (R, t) walking along x (see the module docstring)."""
    width, height = size
    focal = float(rng.uniform(1.05, 1.2)) * max(width, height)
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    poses = []
    for i in range(n_images):
        along = i * STREET_STEP_M + float(rng.uniform(-0.1, 0.1)) * STREET_STEP_M
        centre = np.array([along, float(rng.uniform(-0.15, 0.15)), 1.6 + float(rng.uniform(-0.1, 0.1))])
        yaw = math.radians(float(rng.uniform(-8.0, 8.0)))
        target = centre + np.array([math.sin(yaw), math.cos(yaw), 0.0]) * STREET_FACADE_M
        target[2] = 2.2 + float(rng.uniform(-0.3, 0.3))
        poses.append(look_at(centre, target, math.radians(float(rng.uniform(-2.0, 2.0)))))
    return K, poses


def design_street(key: Sequence[int], n_images: int, size: tuple[int, int]) -> tuple[list[Plane], list[View]]:
    """Planes and views of a street scene of ``n_images`` views, from the rng stream ``[*key, 0]``."""
    rng = np.random.default_rng([*key, 0])
    K, poses = street_cameras(rng, n_images, size)
    planes = build_street(rng, (n_images - 1) * STREET_STEP_M)
    return planes, [View(K, R, t, size) for R, t in poses]
