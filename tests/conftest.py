"""Shared test fixtures: the ../shared folder (skipped on a fresh clone, required in CI)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PIPELINE_SHARED", REPO.parent / "shared"))


def _need_shared(sub: str) -> Path:
    path = SHARED / sub
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"CI run but {path} is missing: tests that need ../shared must run in CI")
        pytest.skip(f"needs {path} (../shared is not part of a fresh clone; CI provides it)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ../shared folder; skip when absent locally, fail when absent in CI."""
    return _need_shared("")


@pytest.fixture(scope="session")
def topicfm_fixtures() -> Path:
    """../shared/fixtures/topicfm_reference (authors' tensors)."""
    return _need_shared("fixtures/topicfm_reference")


@pytest.fixture(scope="session")
def imc_train() -> Path:
    """../shared/data/imc/train (real scenes with GT poses)."""
    return _need_shared("data/imc/train")


@pytest.fixture(scope="session")
def pairs_data() -> Path:
    """../shared/data/pairs (two-view ground truth)."""
    return _need_shared("data/pairs")
