"""Pictures of what the pipeline did: matches of one pair, a top-down plot of the cameras, a 3D view of a model.

Everything draws with matplotlib's Agg backend (no display needed) and either saves a PNG or draws
into an ``Axes`` the caller owns, so notebooks and scripts share the same code.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from pipeline.io.images import read_image
from pipeline.io.limits import read_json
from pipeline.io.matches_h5 import read_matches
from pipeline.io.models import poses_by_name
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.matchers.base import Matcher
from pipeline.matchers.pair_matching import ImageCache, match_pair
from pipeline.metrics.rotations import camera_centres as metric_camera_centres

if TYPE_CHECKING:
    import pycolmap
    from matplotlib.axes import Axes

logger = logging.getLogger(__name__)

ImageLike = np.ndarray | str | Path
PoseMap = Mapping[str, tuple[np.ndarray, np.ndarray]]


def pyplot() -> ModuleType:
    """matplotlib.pyplot on the Agg backend unless a backend (e.g. a notebook's inline one) is already active."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _as_image(image: ImageLike) -> np.ndarray:
    return image if isinstance(image, np.ndarray) else read_image(image)


def finish_figure(fig: object, path_or_ax: str | Path | Axes, plt: ModuleType) -> Path | None:
    """Save and close a figure this module created; nothing to do when drawing into the caller's Axes."""
    if fig is None:
        return None
    path = Path(path_or_ax)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    logger.info("wrote %s", path)
    return path


def draw_matches(
    image0: ImageLike,
    image1: ImageLike,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    path_or_ax: str | Path | Axes,
    confidence: np.ndarray | None = None,
    max_lines: int = 300,
    title: str | None = None,
) -> Path | None:
    """Draw two images side by side with a line per match (at most ``max_lines``, evenly subsampled).

    ``kpts0``/``kpts1`` are (N, 2) pixel coordinates (pixel centres at integers) in the original
    images; lines are coloured by ``confidence`` when given. Saves a PNG and returns its path when
    ``path_or_ax`` is a path, else draws into that Axes and returns None.
    """
    plt = pyplot()
    im0, im1 = _as_image(image0), _as_image(image1)
    kpts0, kpts1 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2), np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if len(kpts0) != len(kpts1):
        raise ValueError(f"draw_matches: {len(kpts0)} keypoints in image 0 but {len(kpts1)} in image 1")
    h = max(im0.shape[0], im1.shape[0])
    canvas = np.full((h, im0.shape[1] + im1.shape[1], 3), 255, np.uint8)
    for offset, im in ((0, im0), (im0.shape[1], im1)):
        rgb = im if im.ndim == 3 else np.repeat(im[..., None], 3, axis=2)
        canvas[: rgb.shape[0], offset : offset + rgb.shape[1]] = rgb

    keep = np.arange(len(kpts0))
    if len(keep) > max_lines:
        keep = np.linspace(0, len(kpts0) - 1, max_lines).round().astype(int)
    colours = plt.get_cmap("viridis")(
        np.clip(np.asarray(confidence, dtype=np.float64)[keep], 0.0, 1.0) if confidence is not None else np.full(len(keep), 0.8)
    )

    fig = None
    if isinstance(path_or_ax, (str, Path)):
        fig, ax = plt.subplots(figsize=(12, 12 * h / canvas.shape[1] + 0.6))
    else:
        ax = path_or_ax
    ax.imshow(canvas)
    x1 = kpts1[keep, 0] + im0.shape[1]
    for i, k in enumerate(keep):
        ax.plot([kpts0[k, 0], x1[i]], [kpts0[k, 1], kpts1[k, 1]], color=colours[i], linewidth=0.7, alpha=0.8)
    ax.scatter(kpts0[keep, 0], kpts0[keep, 1], s=3, c=colours)
    ax.scatter(x1, kpts1[keep, 1], s=3, c=colours)
    ax.set_title(title or f"{len(kpts0)} matches" + (f" ({len(keep)} drawn)" if len(keep) < len(kpts0) else ""))
    ax.set_axis_off()
    return finish_figure(fig, path_or_ax, plt)


def matches_file(scene_work: str | Path) -> Path:
    """The matches file the last run of a scene used, as recorded in its ``stages.json``."""
    manifest = Path(scene_work) / "stages.json"
    try:
        path = Path(scene_work) / read_json(manifest)["matches"]["file"]  # type: ignore[index]
    except (TypeError, KeyError):
        raise FileNotFoundError(f"{manifest}: no matches stage recorded (run the pipeline with stop_after='matches' first)") from None
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recorded in {manifest} but missing (rerun the pipeline)")
    return path


def draw_scene_pair(image_dir: str | Path, scene_work: str | Path, path: str | Path, pair: Pair | None = None) -> tuple[Pair, int]:
    """Draw the matches of one pair of a scene from its work folder (default: the pair with most matches).

    Returns the pair drawn and its number of matches; the PNG goes to ``path``.
    """
    scene_work, image_dir = Path(scene_work), Path(image_dir)
    pairs = [pair] if pair is not None else read_pairs(scene_work / "pairs.txt")
    if not pairs:
        raise ValueError(f"{scene_work}/pairs.txt lists no pairs")
    source = matches_file(scene_work)
    matches = read_matches(source, pairs)
    best = max(pairs, key=lambda p: len(matches[p]["keypoints0"]))  # first of the sorted pairs on ties
    m = matches[best]
    draw_matches(image_dir / best[0], image_dir / best[1], m["keypoints0"], m["keypoints1"], path,
                 confidence=m["confidence"], title=f"{best[0]} - {best[1]}: {len(m['keypoints0'])} matches ({source.name})")
    return best, len(m["keypoints0"])


def preview_pair(matcher: Matcher, image_dir: str | Path, pairs_path: str | Path, path: str | Path,
                 max_pairs: int = 3) -> tuple[Pair, int]:
    """Match a few pairs of a scene in memory and draw the one with the most matches into ``path``: a look at
    the matcher that costs seconds whatever the size of the scene (the notebook's demo cell). The pairs
    are the first ``max_pairs`` of ``pairs.txt`` that hold its first image. Returns the pair and its matches."""
    pairs = read_pairs(pairs_path)
    if not pairs:
        raise ValueError(f"{pairs_path} lists no pairs")
    chosen = [p for p in pairs if pairs[0][0] in p][:max(1, int(max_pairs))]
    cache = ImageCache(Path(image_dir), matcher, len(chosen) + 1)
    found = {p: match_pair(matcher, cache, *p) for p in chosen}
    best = max(chosen, key=lambda p: len(found[p]["keypoints0"]))  # the first on ties
    m = found[best]
    draw_matches(Path(image_dir) / best[0], Path(image_dir) / best[1], m["keypoints0"], m["keypoints1"], path,
                 confidence=m.get("confidence"), title=f"{best[0]} - {best[1]}: {len(m['keypoints0'])} matches "
                                                      f"({matcher.name}, best of {len(chosen)} pair(s))")
    return best, len(m["keypoints0"])


def camera_centres(poses: PoseMap) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Names (sorted), centres ``-R.T @ t``, viewing directions ``R.T @ z`` and up vectors ``-R.T @ y`` of world-to-camera poses."""
    names = sorted(poses)
    R = np.array([np.asarray(poses[n][0], dtype=np.float64).reshape(3, 3) for n in names]).reshape(-1, 3, 3)
    t = np.array([np.asarray(poses[n][1], dtype=np.float64).reshape(3) for n in names]).reshape(-1, 3)
    Rt = np.transpose(R, (0, 2, 1))
    return names, metric_camera_centres(R, t), Rt[:, :, 2], -Rt[:, :, 1]


def top_down_basis(up_vectors: np.ndarray) -> np.ndarray:
    """Two orthonormal world axes spanning the ground plane, i.e. orthogonal to the cameras' mean up vector.

    Upright photos share roughly one up direction, whatever frame the reconstruction is in, so this
    gives a bird's-eye view for COLMAP models as well as for ground-truth (z-up) poses.
    """
    up = up_vectors.mean(axis=0) if len(up_vectors) else np.zeros(3)
    if np.linalg.norm(up) < 1e-9:
        up = np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    seed = np.eye(3)[int(np.argmin(np.abs(up)))]
    e0 = seed - up * (seed @ up)
    e0 /= np.linalg.norm(e0)
    return np.stack([e0, np.cross(up, e0)])


def plot_cameras(cameras: pycolmap.Reconstruction | PoseMap, path_or_ax: str | Path | Axes, title: str | None = None,
                 label_every: int | None = None) -> Path | None:
    """Top-down view of camera centres (dots) and viewing directions (arrows) of a model or of poses.

    ``cameras`` is a ``pycolmap.Reconstruction`` (its registered images) or a mapping name -> (R, t)
    of world-to-camera poses (e.g. ``SceneResult.poses``). Saves a PNG and returns its path when
    ``path_or_ax`` is a path, else draws into that Axes and returns None.
    """
    plt = pyplot()
    if not isinstance(cameras, Mapping):
        cameras = poses_by_name(cameras)
    names, centres, views, ups = camera_centres(cameras)
    fig = None
    if isinstance(path_or_ax, (str, Path)):
        fig, ax = plt.subplots(figsize=(6, 6))
    else:
        ax = path_or_ax
    ax.set_title(title or f"{len(names)} cameras (top-down)")
    ax.set_aspect("equal")
    if names:
        basis = top_down_basis(ups)
        xy, dxy = centres @ basis.T, views @ basis.T
        spread = float(np.ptp(xy, axis=0).max()) if len(xy) > 1 else 1.0
        arrow = 0.08 * (spread or 1.0)
        norm = np.linalg.norm(dxy, axis=1, keepdims=True)
        dxy = np.divide(dxy, norm, out=np.zeros_like(dxy), where=norm > 1e-9) * arrow
        ax.quiver(xy[:, 0], xy[:, 1], dxy[:, 0], dxy[:, 1], angles="xy", scale_units="xy", scale=1, color="tab:orange", width=0.004)
        ax.scatter(xy[:, 0], xy[:, 1], s=18, c="tab:blue", zorder=3)
        ends = np.concatenate([xy, xy + dxy])  # quiver does not autoscale to its arrow tips
        lo, hi = ends.min(axis=0), ends.max(axis=0)
        centre, half = (lo + hi) / 2, 0.55 * max(float((hi - lo).max()), 1e-6)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        step = label_every or max(1, len(names) // 12)
        for i in range(0, len(names), step):
            ax.annotate(Path(names[i]).stem, xy[i], fontsize=7, xytext=(3, 3), textcoords="offset points")
    else:
        ax.text(0.5, 0.5, "no registered cameras", ha="center", va="center", transform=ax.transAxes)
    ax.grid(True, alpha=0.3)
    return finish_figure(fig, path_or_ax, plt)


def model_geometry(rec: pycolmap.Reconstruction, max_points: int = 30000, seed: int = 0) -> dict[str, np.ndarray]:
    """What a 3D view of a model draws, in an up-aligned frame (z: the cameras' mean up vector): points
    (at most ``max_points``, a seeded sample) with their colours in [0, 1], camera centres, and each
    camera's frustum corners (four per camera, 8% of the scene's extent deep)."""
    poses = poses_by_name(rec)
    names, centres, views, ups = camera_centres(poses)
    ground = top_down_basis(ups) if names else np.eye(3)[:2]
    frame = np.vstack([ground, np.cross(ground[0], ground[1])])  # rows: world axes of the drawing frame
    points = [(p.xyz, p.color) for _, p in rec.points3D.items()]
    xyz = np.array([p for p, _ in points], np.float64).reshape(-1, 3)
    rgb = np.array([c for _, c in points], np.float64).reshape(-1, 3) / 255.0
    if len(xyz) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    if len(xyz) >= 20:  # the far 2% of points would set the scale of the whole picture
        lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
        pad = 0.25 * (hi - lo)
        inlier = np.all((xyz >= lo - pad) & (xyz <= hi + pad), axis=1)
        xyz, rgb = xyz[inlier], rgb[inlier]
    span = np.concatenate([xyz, centres]) if len(centres) else xyz
    extent = float(np.ptp(span, axis=0).max()) if len(span) > 1 else 1.0
    depth = 0.08 * (extent or 1.0)
    corners = []
    for name in names:
        R, _ = poses[name]
        cam = rec.find_image_with_name(name)
        camera = rec.cameras[cam.camera_id]
        w, h = camera.width, camera.height
        f = float(camera.mean_focal_length())
        rays = np.array([[-w / 2, -h / 2, f], [w / 2, -h / 2, f], [w / 2, h / 2, f], [-w / 2, h / 2, f]]) / f
        corners.append(np.asarray(R).T @ (rays.T * depth))
    corners_world = (np.stack(corners).transpose(0, 2, 1) + centres[:, None, :]) if corners else np.zeros((0, 4, 3))
    return {"points": xyz @ frame.T, "colors": rgb, "centres": centres @ frame.T,
            "corners": corners_world @ frame.T, "names": np.array(names)}


def plot_model_3d(rec: pycolmap.Reconstruction, path_or_ax: str | Path | Axes, title: str | None = None,
                  elev: float = 30.0, azim: float = -60.0, geometry: dict[str, np.ndarray] | None = None) -> Path | None:
    """A 3D picture of a model: its points in their colours and every camera as a small frustum, z up.

    ``path_or_ax``: a PNG path (saved, path returned) or a 3D Axes (``projection="3d"``) to draw into;
    ``geometry``: :func:`model_geometry` of ``rec`` when the caller has it already."""
    plt = pyplot()
    g = geometry if geometry is not None else model_geometry(rec)
    fig = None
    if isinstance(path_or_ax, (str, Path)):
        fig = plt.figure(figsize=(8, 7))
        ax = fig.add_subplot(projection="3d")
    else:
        ax = path_or_ax
    ax.set_title(title or f"{len(g['centres'])} cameras, {len(g['points'])} points")
    if len(g["points"]):
        ax.scatter(*g["points"].T, c=g["colors"], s=0.6, depthshade=False, linewidths=0)
    for c, quad in zip(g["centres"], g["corners"]):
        loop = np.vstack([quad, quad[:1]])
        ax.plot(*loop.T, color="tab:red", linewidth=0.8)
        for corner in quad:
            ax.plot(*np.stack([c, corner]).T, color="tab:red", linewidth=0.5)
    span = np.concatenate([g["points"], g["centres"]]) if len(g["centres"]) else g["points"]
    if len(span):
        lo, hi = span.min(axis=0), span.max(axis=0)
        centre, half = (lo + hi) / 2, 0.5 * max(float((hi - lo).max()), 1e-6)
        for axis, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            setter(centre[axis] - half, centre[axis] + half)
        ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("up")
    return finish_figure(fig, path_or_ax, plt)
