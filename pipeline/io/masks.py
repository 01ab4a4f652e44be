"""Masks as COLMAP reads them: ``<folder>/<image name>.png``, black (0) where nothing may be detected or
matched (a turntable, the sky, a moving person), any other value where the image is used. The folder may
name its scene with ``{dataset}`` and ``{scene}``; an image without a mask file is used whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.infra.failures import InputError
from pipeline.infra.paths import inside
from pipeline.io.digest import file_sha1
from pipeline.io.images import ImageError, read_image


class MaskError(InputError):
    """A mask that cannot be used (unreadable, or not the size of its image); the message names it."""


def mask_folder(template: str | None, dataset: str, scene: str) -> Path | None:
    """The scene's mask folder (``{dataset}`` / ``{scene}`` filled in), or None when masks are off."""
    if not template:
        return None
    return Path(str(template).replace("{dataset}", dataset).replace("{scene}", scene))


def mask_path(folder: Path | None, name: str) -> Path | None:
    """The mask file of image ``name`` (``<name>.png`` in ``folder``, never outside it), or None where it has none."""
    if folder is None:
        return None
    path = inside(folder, *f"{name}.png".split("/"), what="a mask file")
    return path if path.is_file() else None


def mask_digests(folder: Path | None, names: list[str]) -> dict[str, str]:
    """SHA-1 of each image's mask file, for the images that have one (what the keypoints depend on)."""
    found = {n: mask_path(folder, n) for n in names}
    return {n: file_sha1(p) for n, p in sorted(found.items()) if p is not None}


def read_mask(path: Path, width: int, height: int) -> np.ndarray:
    """The boolean (height, width) array of the pixels that may be used; MaskError naming the file when it
    cannot be read or is not ``width`` x ``height``."""
    try:
        mask = read_image(path, grayscale=True)
    except ImageError as exc:
        raise MaskError(f"mask {exc}") from None
    if mask.shape != (height, width):
        raise MaskError(f"{path}: mask of {mask.shape[1]}x{mask.shape[0]} pixels for an image of {width}x{height}: "
                        "a mask must have its image's size")
    return mask > 0


def unmasked(mask: np.ndarray | None, xy: np.ndarray) -> np.ndarray:
    """Whether each position (pixel centres at integers) lies on a usable pixel of ``mask`` (all, without one)."""
    if mask is None:
        return np.ones(len(xy), dtype=bool)
    h, w = mask.shape
    col = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, h - 1)
    return mask[row, col]
