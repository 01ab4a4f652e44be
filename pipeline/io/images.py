"""Reading image files with clear errors (size and pixel limits, formats, bit depths), turning them upright,
and their EXIF (focal length, camera, orientation)."""

from __future__ import annotations

import logging
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image as PILImage

from pipeline.infra.failures import InputError

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
# Images above this many pixels are refused before decoding (their row gets the fallback pose): more than any
# camera sensor sold (150 MP medium format), and a bound on what one decode costs (~540 MB as RGB).
MAX_IMAGE_PIXELS = 180_000_000
MAX_IMAGE_BYTES = 2 << 30  # a file above this is not read at all (180 MP as 16-bit RGBA is 1.4 GB)
# EXIF focal lengths outside this range, as a share of the longest side, are ignored: COLMAP's own bounds for
# a plausible focal length (min_focal_length_ratio / max_focal_length_ratio).
FOCAL_RATIO_RANGE = (0.1, 10.0)


class ImageError(InputError):
    """An image file that cannot be used; the message names the file and the problem."""


def list_images(folder: str | Path) -> list[Path]:
    """Return the image files directly inside ``folder``, sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as uint8 RGB (HxWx3) or gray (HxW); raise ImageError naming the file if unusable."""
    path = Path(path)
    if not path.is_file():
        why = "does not exist" if not os.path.lexists(path) else "is not a regular file (a folder, a device or a FIFO)"
        raise ImageError(f"{path}: image file {why}")
    size = path.stat().st_size
    if size > MAX_IMAGE_BYTES:
        raise ImageError(f"{path}: image file of {size / 1e9:.1f} GB, above the limit of {MAX_IMAGE_BYTES / 1e9:.1f} GB; "
                         "skipped (its row gets the fallback pose)")
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise ImageError(f"{path}: image file is empty")
    _check_pixel_count(path)
    try:
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # e.g. OpenCV's own pixel limit (CV_IO_MAX_IMAGE_PIXELS)
        raise ImageError(f"{path}: cannot decode image: {str(exc).strip().splitlines()[-1]}") from None
    if image is None or image.size == 0:
        raise ImageError(f"{path}: cannot decode image (corrupt or unsupported format)")
    if image.dtype != np.uint8:  # 16-bit or float: stretch to the full 8-bit range
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if grayscale:
        return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def _check_pixel_count(path: Path) -> None:
    """ImageError when the image header announces more than MAX_IMAGE_PIXELS (read without decoding)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PIL's decompression-bomb warning: we decide below
            saved, PILImage.MAX_IMAGE_PIXELS = PILImage.MAX_IMAGE_PIXELS, None
            try:
                with PILImage.open(path) as im:
                    width, height = im.size
            finally:
                PILImage.MAX_IMAGE_PIXELS = saved
    except Exception:  # not a format PIL reads: OpenCV's decoder decides
        return
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageError(f"{path}: image is {width}x{height} ({width * height / 1e6:.0f} MP), above the limit of "
                         f"{MAX_IMAGE_PIXELS / 1e6:.0f} MP; skipped (its row gets the fallback pose)")


def upright(image: np.ndarray, degrees: int) -> np.ndarray:
    """The image turned back upright (``degrees``: how it is turned, as :func:`pipeline.stages.orientation.detect` says)."""
    return np.ascontiguousarray(np.rot90(image, -(degrees // 90) % 4)) if degrees % 360 else image


def upright_to_stored(points: np.ndarray, degrees: int, stored_size: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates (x, y; centres at integers) in the upright image -> in the stored image of
    (width, height) ``stored_size`` that is the upright one turned by ``degrees``."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    turns = (degrees // 90) % 4
    width, height = stored_size if turns % 2 == 0 else stored_size[::-1]  # the upright image's size
    for _ in range(turns):
        # One quarter turn (np.rot90, k=1) of an image of width W: pixel (x, y) -> (y, W - 1 - x).
        pts = np.column_stack([pts[:, 1], width - 1 - pts[:, 0]])
        width, height = height, width
    return pts.astype(np.float32)


def image_size(path: str | Path) -> tuple[int, int]:
    """Return (width, height) of an image, decoding it (and so validating it) once."""
    image = read_image(path, grayscale=True)
    return int(image.shape[1]), int(image.shape[0])


def to_gray(image: np.ndarray) -> np.ndarray:
    """Convert an HxW or HxWx3 RGB uint8 image to HxW uint8 gray."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    raise ValueError(f"expected an HxW or HxWx3 image, got shape {image.shape}")


@dataclass(frozen=True)
class Exif:
    """What the pipeline reads from an image's EXIF: focal length in pixels, camera make/model, orientation."""

    focal_px: float | None = None
    make: str = ""
    model: str = ""
    orientation: int = 1  # 1: pixels as stored; 2-8: a viewer would flip or rotate them


def read_exif(path: str | Path, width: int, height: int) -> Exif:
    """Focal length in pixels (35 mm equivalent, or focal length plus sensor size), make, model and
    orientation from EXIF; an image without (readable) EXIF gives ``Exif()``."""
    try:
        with PILImage.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769) if exif else {}
            base = dict(exif) if exif else {}
    except Exception:  # unreadable EXIF is not an error: we fall back to the prior
        return Exif()
    make, model = (str(base.get(t) or "").strip("\x00 ").strip() for t in (0x010F, 0x0110))
    try:
        orientation = int(base.get(0x0112) or 1)
    except (TypeError, ValueError):
        orientation = 1
    try:
        focal = _focal_pixels(sub, width, height)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        focal = None
    return Exif(checked_focal(focal, width, height, Path(path)), make, model, orientation)


def checked_focal(focal: float | None, width: int, height: int, path: Path) -> float | None:
    """``focal`` (pixels) when it is finite and within FOCAL_RATIO_RANGE of the longest side; otherwise
    None, with a warning naming the image (a nan, negative or absurd EXIF focal must never reach COLMAP)."""
    if focal is None:
        return None
    longest = float(max(width, height))
    low, high = FOCAL_RATIO_RANGE
    if not (math.isfinite(focal) and low * longest <= focal <= high * longest):
        logger.warning("%s: EXIF focal length of %s px is not plausible for a %dx%d image (allowed %g-%g x the "
                       "longest side); ignored, the default prior is used", path, f"{focal:.4g}", width, height, low, high)
        return None
    return float(focal)


def _focal_pixels(sub: dict, width: int, height: int) -> float | None:
    if not sub:
        return None
    longest = float(max(width, height))
    f35 = sub.get(0xA405)  # FocalLengthIn35mmFilm
    if f35:
        return float(f35) / 36.0 * longest
    focal_mm = sub.get(0x920A)  # FocalLength
    res_x, unit = sub.get(0xA20E), sub.get(0xA210)  # FocalPlaneXResolution, FocalPlaneResolutionUnit
    if focal_mm and res_x and unit in (2, 3):
        mm_per_unit = 25.4 if unit == 2 else 10.0
        px_per_mm = float(res_x) / mm_per_unit
        exif_w = float(sub.get(0xA002) or width)  # PixelXDimension: resolution the sensor size refers to
        return float(focal_mm) * px_per_mm * width / exif_w
    return None
