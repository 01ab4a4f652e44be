"""Stage bookkeeping: an output counts as done only when its ``.done.json`` sidecar holds the same key.

A stage's key hashes its own settings and the keys of the stages it reads, so changing a setting
reruns that stage and everything after it, while a rerun with the same settings resumes.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.atomic import write_text_atomic


def _sidecar(output: Path) -> Path:
    return output.with_name(output.name + ".done.json")


def is_done(output: str | Path, key: str) -> bool:
    """True when ``output`` exists and was completed with this ``key``."""
    output = Path(output)
    meta = _sidecar(output)
    if not output.exists() or not meta.exists():
        return False
    try:
        return json.loads(meta.read_text(encoding="utf-8")).get("key") == key
    except (OSError, json.JSONDecodeError):
        return False


def mark_done(output: str | Path, key: str, **info: Any) -> None:
    """Record that ``output`` is complete for ``key`` (plus free-form info for people reading it)."""
    write_text_atomic(_sidecar(Path(output)), json.dumps({"key": key, **info}, indent=1, sort_keys=True, default=str))


def invalidate(output: str | Path) -> None:
    """Remove an output (file or folder) and its sidecar before recomputing it."""
    output = Path(output)
    meta = _sidecar(output)
    if meta.exists():
        meta.unlink()
    if output.is_dir():
        shutil.rmtree(output)
    elif output.exists():
        output.unlink()


def run_stage(output: str | Path, key: str, compute: Callable[[], dict]) -> str:
    """Reuse ``output`` when it is done for ``key`` ("cached"); else clear it, ``compute()`` it, mark it done.

    ``compute`` writes ``output`` and returns info recorded in the sidecar. Clearing first means a
    crash mid-stage can never leave an output paired with an older run's key.
    """
    if is_done(output, key):
        return "cached"
    invalidate(output)
    info = compute()
    mark_done(output, key, **(info or {}))
    return "computed"
