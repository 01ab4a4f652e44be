"""GPS positions from EXIF (the GPS IFD: latitude, longitude and altitude with their references), and the
local east-north-up frame they are compared in (WGS84, metres)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


def _degrees(value: object) -> float:
    """Degrees from EXIF's (degrees, minutes, seconds) rationals (or one number)."""
    if isinstance(value, (tuple, list)):
        d, m, s = (float(v) for v in (list(value) + [0, 0, 0])[:3])
        return d + m / 60.0 + s / 3600.0
    return float(value)  # type: ignore[arg-type]


def read_gps(path: str | Path) -> tuple[float, float, float] | None:
    """(latitude, longitude, altitude in metres) of an image's EXIF GPS, or None without a usable one."""
    try:
        with PILImage.open(path) as im:
            exif = im.getexif()
            gps = dict(exif.get_ifd(0x8825)) if exif else {}
    except Exception:  # unreadable EXIF: no position
        return None
    try:
        lat, lon = _degrees(gps[2]), _degrees(gps[4])
        if str(gps.get(1, "N")).upper().startswith("S"):
            lat = -lat
        if str(gps.get(3, "E")).upper().startswith("W"):
            lon = -lon
        alt = float(gps.get(6, 0.0))
        below = gps.get(5, 0)
        if below in (1, b"\x01", "1"):
            alt = -alt
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)) or abs(lat) > 90 or abs(lon) > 180:
        return None
    return lat, lon, alt


def ecef(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
    """Earth-centred coordinates (N, 3) of WGS84 latitude / longitude (degrees) and altitude (metres)."""
    phi, lam = np.radians(lat), np.radians(lon)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(phi) ** 2)
    return np.stack([(n + alt) * np.cos(phi) * np.cos(lam), (n + alt) * np.cos(phi) * np.sin(lam),
                     (n * (1.0 - WGS84_E2) + alt) * np.sin(phi)], axis=1)


def to_enu(positions: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """East-north-up metres (N, 3) of (latitude, longitude, altitude) rows, around ``origin``."""
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    lat0, lon0, alt0 = origin
    d = ecef(positions[:, 0], positions[:, 1], positions[:, 2]) - ecef(np.array([lat0]), np.array([lon0]), np.array([alt0]))
    phi, lam = math.radians(lat0), math.radians(lon0)
    R = np.array([[-math.sin(lam), math.cos(lam), 0.0],
                  [-math.sin(phi) * math.cos(lam), -math.sin(phi) * math.sin(lam), math.cos(phi)],
                  [math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam), math.sin(phi)]])
    return d @ R.T
