"""Reading images with clear errors, and the camera prior (EXIF focal length) for each one."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


class ImageError(ValueError):
    """An image file that cannot be used; the message names the file and the problem."""


def list_images(folder: str | Path) -> list[Path]:
    """Return the image files directly inside ``folder``, sorted by name."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as uint8 RGB (HxWx3) or gray (HxW); raise ImageError naming the file if unusable."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: image file does not exist")
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise ImageError(f"{path}: image file is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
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


def exif_focal_pixels(path: str | Path, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF (35 mm equivalent, or focal length plus sensor size), else None."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a requirement
        return None
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769) if exif else {}
    except Exception:  # unreadable EXIF is not an error: we fall back to the prior
        return None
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
