"""Procedural textures and the exact per-pixel-centre rasteriser of the synthetic scene."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from pipeline.synth.geometry import Plane, View

NOISE_OCTAVES = ((3, 0.30), (7, 0.42), (16, 0.48), (40, 0.42), (100, 0.30))  # (cell size in texels, amplitude)
MARK_AREA = 150  # texels per random mark
MARK_MAX = 10  # largest mark radius in texels
# Texture styles: (noise amplitude factor, texels per mark relative to MARK_AREA, mark contrast, least marks).
# "low" is nearly textureless: faint noise and a few faint marks.
# "plaster" is "low" in one neutral colour (a white object: every face alike); "repetitive" is a regular pattern
# (flutes and rings at a fixed period) over plaster: every copy looks alike.
TEXTURE_STYLES: dict[str, tuple[float, int, float, int]] = {"normal": (1.0, 1, 1.0, 8), "low": (0.08, 40, 0.15, 2),
                                                            "plaster": (0.13, 25, 0.25, 3), "repetitive": (0.13, 25, 0.25, 3)}
REPEAT_TEXELS = 12  # period of the repetitive pattern
CAMERA_LIGHT = np.array([0.25, -0.55, -0.8]) / np.linalg.norm([0.25, -0.55, -0.8])  # turntable lamp, camera frame
SHININESS = 10.0
# The "hard" turntable look, what real captures of small plaster objects add to the plain one: a dim, darker
# object (few keypoints above the noise), a broad sheen on every face (specular plaster: the shading of a
# face changes with the view), a shadow cast by the lamp (self-occlusion), a slightly soft lens and JPEG.
HARD_ALBEDO = 0.55
HARD_SHEEN = (0.35, 3.0)  # strength and Phong exponent of the highlight every face gets
HARD_SHADOW = 0.35  # what is left of the lamp's light in a cast shadow
HARD_BLUR_SIGMA = 0.7
HARD_JPEG_QUALITY = 75


def make_texture(rng: np.random.Generator, columns: int, rows: int, style: str = "normal") -> np.ndarray:
    """Non-repeating RGB texture: multi-scale noise, blobs, bars, stripes and glyphs (uint8, rows x columns x 3);
    ``repetitive`` adds a regular pattern of flutes and rings on top of the low-texture surface."""
    if style == "repetitive":
        base = make_texture(rng, columns, rows, "plaster").astype(np.float32)
        a, b = np.meshgrid(np.arange(columns), np.arange(rows))
        pattern = 0.5 + 0.5 * np.cos(2 * np.pi * a / REPEAT_TEXELS) * (0.6 + 0.4 * np.cos(2 * np.pi * b / (4 * REPEAT_TEXELS)))
        return np.clip(base * (0.75 + 0.35 * pattern[..., None]), 0, 255).astype(np.uint8)
    noise_gain, sparsity, contrast, least = TEXTURE_STYLES[style]
    tint = rng.uniform(-0.15, 0.15, 3).astype(np.float32)
    if style == "plaster":
        tint = np.full(3, 0.15, np.float32)  # light grey, the same on every face
    image = np.full((rows, columns, 3), 0.5, np.float32) + tint
    for cell, amplitude in NOISE_OCTAVES:
        grid = rng.random((rows // cell + 3, columns // cell + 3, 3), dtype=np.float32) - 0.5
        grid = cv2.resize(grid, (grid.shape[1] * cell, grid.shape[0] * cell), interpolation=cv2.INTER_CUBIC)
        image += (amplitude * noise_gain) * grid[cell : cell + rows, cell : cell + columns]
    canvas = np.clip(image * 255, 0, 255).astype(np.uint8)
    n = max(least, rows * columns // (MARK_AREA * sparsity))
    # Draw every mark's parameters at once (one rng call per parameter, not per mark).
    kinds = rng.integers(0, 5, n).tolist()
    colours = rng.integers(0, 256, (n, 3))
    if contrast != 1.0:  # pull the marks' colours towards the surface colour
        base = 255 * (0.5 + tint.astype(np.float64))
        colours = np.rint(base + contrast * (colours - base)).clip(0, 255).astype(np.int64)
    colours = colours.tolist()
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


def rasterise(
    planes: list[Plane],
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size: tuple[int, int],
    textures: list[np.ndarray] | None = None,
    look: str = "daylight",
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Per-pixel inverse depth (0 = nothing), plane index (-1 = nothing) and, with textures, float RGB.

    ``daylight``: a fixed sun in the world; ``turntable``: a lamp fixed to the camera (the object turns
    under it), and glossy planes get a Phong highlight that moves with the view; ``hard``: the turntable's
    lamp on a darker object, a broad sheen on every face and the shadows the lamp casts (``HARD_*``)."""
    width, height = size
    inv_depth = np.zeros((height, width), np.float64)
    plane_id = np.full((height, width), -1, np.int32)
    colour = np.zeros((height, width, 3), np.float32) if textures is not None else None
    K_inv = np.linalg.inv(K)
    light = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
    if look in ("turntable", "hard"):
        light = R.T @ CAMERA_LIGHT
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
            if look == "turntable":
                shade = 0.25 + 0.75 * max(0.0, float(plane.normal @ light))
            if look == "hard":
                direct = max(0.0, float(plane.normal @ light))
                if direct > 0:  # where another face stands between the point and the lamp, its light is gone
                    points = _world_points(K_inv, R, t, us[hit], vs[hit], inv_z[hit])
                    direct = direct * np.where(_shadowed(planes, index, points, light), HARD_SHADOW, 1.0)
                shade = HARD_ALBEDO * (0.2 + 0.8 * np.asarray(direct, np.float32))
            lit = warped[hit].astype(np.float32) * np.reshape(shade, (-1, 1))
            if look == "turntable" and plane.specular > 0:
                lit += 255.0 * plane.specular * _highlight(K_inv, R, n_c, us[hit], vs[hit], inv_z[hit])[:, None]
            if look == "hard":
                strength, exponent = HARD_SHEEN
                lit += 255.0 * max(strength, plane.specular) * _highlight(K_inv, R, n_c, us[hit], vs[hit], inv_z[hit],
                                                                          exponent)[:, None]
            colour[y0:y1, x0:x1][hit] = lit
    return inv_depth, plane_id, colour


def _highlight(K_inv: np.ndarray, R: np.ndarray, n_c: np.ndarray, us: np.ndarray, vs: np.ndarray,
               inv_z: np.ndarray, shininess: float = SHININESS) -> np.ndarray:
    """Phong highlight max(0, r . v)^shininess at the given pixels of a plane with camera-frame normal ``n_c``
    (lamp ``CAMERA_LIGHT`` in the camera frame, v towards the camera)."""
    rays = (K_inv @ np.stack([us, vs, np.ones_like(us)])).T / inv_z[:, None]
    view = -rays / np.linalg.norm(rays, axis=1, keepdims=True)
    reflected = 2.0 * float(n_c @ CAMERA_LIGHT) * n_c - CAMERA_LIGHT
    return np.clip(view @ reflected, 0.0, 1.0) ** shininess


def _world_points(K_inv: np.ndarray, R: np.ndarray, t: np.ndarray, us: np.ndarray, vs: np.ndarray,
                  inv_z: np.ndarray) -> np.ndarray:
    """World coordinates (N, 3) of the surface points seen at the given pixels."""
    cam = (K_inv @ np.stack([us, vs, np.ones_like(us)])).T / inv_z[:, None]
    return (cam - t) @ R  # R^T (x - t), row-wise


def _shadowed(planes: list[Plane], index: int, points: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Whether each point of plane ``index`` has another plane between it and a lamp in the direction ``light``."""
    blocked = np.zeros(len(points), bool)
    for other, plane in enumerate(planes):
        if other == index:
            continue
        facing = float(plane.normal @ light)
        if abs(facing) < 1e-9:
            continue
        dist = ((plane.origin - points) @ plane.normal) / facing
        ahead = dist > 1e-4
        if not ahead.any():
            continue
        hit = points[ahead] + dist[ahead, None] * light - plane.origin
        a, b = hit @ plane.u, hit @ plane.v
        inside = (a >= 0) & (a <= plane.extent[0]) & (b >= 0) & (b <= plane.extent[1])
        blocked[np.flatnonzero(ahead)[inside]] = True
    return blocked


def photograph(colour: np.ndarray, plane_id: np.ndarray, rng: np.random.Generator, look: str = "daylight") -> np.ndarray:
    """The background where nothing was hit (sky for ``daylight``, a dark cloth for ``turntable``), then a
    small brightness change and sensor noise; uint8 RGB."""
    height = colour.shape[0]
    if look in ("turntable", "hard"):
        background = np.full((height, 3), 12.0, np.float32)
    else:
        background = np.linspace(np.array([150, 180, 225]), np.array([205, 220, 240]), height, dtype=np.float32)
    colour = np.where((plane_id < 0)[..., None], background[:, None, :], colour)
    gain = rng.uniform(0.9, 1.1)
    bias = rng.uniform(-8, 8)
    if look == "hard":  # a slightly soft lens before the sensor
        colour = cv2.GaussianBlur(colour, (0, 0), HARD_BLUR_SIGMA)
    noisy = colour * gain + bias + rng.normal(0.0, 1.2, colour.shape).astype(np.float32)
    image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if look == "hard":  # and the camera's JPEG (the file itself stays a PNG of these pixels)
        ok, data = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, HARD_JPEG_QUALITY])
        image = np.ascontiguousarray(cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1])
    return image


def render_view(
    planes: list[Plane],
    textures: list[np.ndarray],
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size: tuple[int, int],
    rotation_deg: int,
    rng: np.random.Generator,
    look: str = "daylight",
) -> np.ndarray:
    """Photograph of one view (uint8 RGB); a view rotated in-plane gets the sky and noise of the upright view, rotated."""
    _, plane_id, colour = rasterise(planes, K, R, t, size, textures, look)
    assert colour is not None
    turns = (rotation_deg // 90) % 4
    if not turns:
        return photograph(colour, plane_id, rng, look)
    upright = photograph(np.rot90(colour, -turns), np.rot90(plane_id, -turns), rng, look)
    return np.ascontiguousarray(np.rot90(upright, turns))



def render_views(
    key: Sequence[int], planes: list[Plane], views: list[View], texture: str = "normal", look: str = "daylight"
) -> Iterator[np.ndarray]:
    """Photographs of the views, in order; textures (each plane's own style, else ``texture``) from the rng
    stream ``[*key, 1]``, view i's noise from ``[*key, 2, i]``."""
    texture_rng = np.random.default_rng([*key, 1])
    textures = [make_texture(texture_rng, *plane.texture_shape(), style=plane.style or texture) for plane in planes]
    for i, view in enumerate(views):
        yield render_view(planes, textures, view.K, view.R, view.t, view.size, view.rotation_deg,
                          np.random.default_rng([*key, 2, i]), look)
