"""EXIF GPS puts --model-out's model in metres, east-north-up, within the GPS noise; positions that disagree with
the model leave it as it was. The scene's exact ground truth gives the GPS of each view."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.io.gps import WGS84_A, WGS84_E2, read_gps, to_enu
from pipeline.io.models import poses_by_name
from pipeline.synth import make_scene

FAST = ["--config", "configs/fast_cpu.yaml", "--set", "matcher.sift.max_keypoints=2000"]
ORIGIN = (46.5191, 6.5668, 400.0)  # latitude, longitude, altitude of the first view
SCALE = 20.0  # the scene's units to metres: views tens of metres apart, as GPS can tell
NOISE_M = 0.3


def _gps_of(enu: np.ndarray) -> tuple[float, float, float]:
    """Latitude, longitude, altitude of an east-north-up offset (metres) from ORIGIN, to first order with the
    ellipsoid's radii of curvature (under 1 cm off at these distances)."""
    east, north, up = enu
    phi = math.radians(ORIGIN[0])
    w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
    meridian, normal = WGS84_A * (1 - WGS84_E2) / w ** 1.5, WGS84_A / math.sqrt(w)
    lat = ORIGIN[0] + math.degrees(north / meridian)
    lon = ORIGIN[1] + math.degrees(east / (normal * math.cos(phi)))
    return lat, lon, ORIGIN[2] + up


def _dms(value: float) -> tuple[float, float, float]:
    d = int(abs(value))
    m = int((abs(value) - d) * 60)
    return float(d), float(m), (abs(value) - d - m / 60) * 3600


def _photos_with_gps(scene, folder: Path, positions: dict[str, np.ndarray]) -> None:
    folder.mkdir()
    for name in scene.names:
        lat, lon, alt = _gps_of(positions[name])
        exif = Image.Exif()
        exif[0x8825] = {1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon),
                        5: 0 if alt >= 0 else 1, 6: abs(alt)}
        Image.open(scene.image_dir / name).convert("RGB").save(folder / f"{Path(name).stem}.jpg", quality=95, exif=exif)


def test_exif_gps_is_read_and_converted_to_east_north_up() -> None:
    offset = np.array([120.0, -35.0, 4.0])
    enu = to_enu(np.array([_gps_of(offset)]), ORIGIN)[0]
    np.testing.assert_allclose(enu, offset, atol=0.05)


@pytest.mark.slow
def test_gps_puts_the_model_in_metres_and_disagreeing_gps_leaves_it(tmp_path: Path) -> None:
    scene = make_scene(tmp_path / "data", n_images=8, seed=7)
    rng = np.random.default_rng(0)
    first = scene.centre(scene.names[0])
    truth = {n: SCALE * (scene.centre(n) - first) for n in scene.names}  # world x, y, z: east, north, up
    noisy = {n: p + rng.normal(0, NOISE_M, 3) for n, p in truth.items()}
    photos = tmp_path / "photos"
    _photos_with_gps(scene, photos, noisy)
    lat, lon, alt = read_gps(photos / "0001.jpg")
    np.testing.assert_allclose(to_enu(np.array([[lat, lon, alt]]), _gps_of(noisy[scene.names[0]]))[0],
                               noisy["0001.png"] - noisy[scene.names[0]], atol=0.05)
    model = tmp_path / "model"
    assert main(["reconstruct", str(photos), "--work", str(tmp_path / "work"), "--model-out", str(model), *FAST]) == 0
    report = json.loads((model / "gps.json").read_text())
    assert report["aligned"] and len(report["residuals_m"]) == 8 and max(report["residuals_m"].values()) < 4 * NOISE_M
    poses = poses_by_name(pycolmap.Reconstruction(str(model / "sparse" / "0")))
    origin = _gps_of(noisy[scene.names[0]])
    for name, (R, t) in poses.items():
        expected = to_enu(np.array([_gps_of(truth[name.replace(".jpg", ".png")])]), origin)[0]
        assert np.linalg.norm(-R.T @ t - expected) < 4 * NOISE_M, name  # metres, east-north-up
    # GPS that contradicts the model (positions shuffled between the views): the model is written as it was
    shuffled = dict(zip(scene.names, [noisy[n] for n in np.roll(scene.names, 3)]))
    other = tmp_path / "photos2"
    _photos_with_gps(scene, other, {n: SCALE * 3 * rng.normal(size=3) + shuffled[n] for n in scene.names})
    model2 = tmp_path / "model2"
    assert main(["reconstruct", str(other), "--work", str(tmp_path / "work"), "--model-out", str(model2), *FAST]) == 0
    report2 = json.loads((model2 / "gps.json").read_text())
    assert not report2["aligned"] and "inconsistent" in report2["reason"]
