"""Helpers of the tests that run the command line as a user does and read the submissions it writes."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
IDENTITY = "1.0;0.0;0.0;0.0;1.0;0.0;0.0;0.0;1.0"


def cli(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m pipeline ...`` in a subprocess (so stderr shows exactly what a user sees)."""
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})


def registered_rows(path: Path) -> dict[str, str]:
    """image_path -> pose text of every row of an IMC2023/2024 submission that is not the identity fallback."""
    with open(path, newline="", encoding="utf-8") as fh:
        return {r["image_path"]: r["rotation_matrix"] + r["translation_vector"] for r in csv.DictReader(fh)
                if r["rotation_matrix"] != IDENTITY}


def copy_data(root: Path, tmp_path: Path) -> Path:
    """A private copy (``tmp_path/data``) of a synthetic data folder that a test may change."""
    import shutil

    copy = tmp_path / "data"
    shutil.copytree(root, copy)
    return copy


def scene_images(root: Path) -> Path:
    """The image folder of the default synthetic scene under a data root."""
    return root / "train" / "synthetic" / "box-scene" / "images"
