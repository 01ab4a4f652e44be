"""Exact ground-truth depth and covisibility of the synthetic scene."""

from __future__ import annotations

import numpy as np

from pipeline.synth.geometry import SynthScene
from pipeline.synth.render import rasterise


def render_depth(scene: SynthScene, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-pixel depth (z in camera coordinates, inf where nothing) and plane index (-1) of one view."""
    K, R, t = scene.K[name], scene.R[name], scene.t[name]
    inv_depth, plane_id, _ = rasterise(scene.planes, K, R, t, scene.image_size(name))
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
    points: dict[str, np.ndarray] = {}
    planes_seen: dict[str, np.ndarray] = {}
    id_buffers: dict[str, np.ndarray] = {}
    totals: dict[str, int] = {}
    for name in scene.names:
        width, height = scene.image_size(name)
        vs, us = np.mgrid[0:height:stride, 0:width:stride]
        pixels = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)]).astype(np.float64)
        totals[name] = pixels.shape[1]
        depth, plane_id = render_depth(scene, name)
        id_buffers[name] = plane_id
        sampled = plane_id[vs.ravel(), us.ravel()]
        keep = sampled >= 0
        rays = np.linalg.inv(scene.K[name]) @ pixels[:, keep]
        cam = rays * depth[vs.ravel(), us.ravel()][keep]
        points[name] = scene.R[name].T @ (cam - scene.t[name][:, None])
        planes_seen[name] = sampled[keep]

    def overlap(a: str, b: str) -> float:
        width, height = scene.image_size(b)
        cam = scene.R[b] @ points[a] + scene.t[b][:, None]
        front = cam[2] > 1e-9
        pix = scene.K[b] @ cam[:, front]
        u = np.rint(pix[0] / pix[2]).astype(np.int64)
        v = np.rint(pix[1] / pix[2]).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = id_buffers[b][v[inside], u[inside]] == planes_seen[a][front][inside]
        return float(seen.sum()) / totals[a]

    pairs = []
    for i, a in enumerate(scene.names):
        for b in scene.names[i + 1 :]:
            score = min(overlap(a, b), overlap(b, a))
            if score >= min_overlap:
                pairs.append((a, b, score))
    return pairs
