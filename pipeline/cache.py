"""The one cache mechanism of the stages: an output counts as done only when its ``.done.json``
sidecar holds the same key.

A stage's key hashes its own settings, the keys of the stages it reads and the identity (content
hash) of the images it depends on, so changing a setting or an image reruns that stage and every
stage after it, while a rerun with the same inputs reuses it. Matching additionally resumes pair by
pair inside its own file (:class:`pipeline.io.matches_h5.MatchesWriter`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.atomic import write_text_atomic


def stage_key(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable values (the key of a cached stage output)."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:10]


def file_sha1(path: str | Path) -> str:
    """SHA-1 of a file's bytes (the identity of an image or a checkpoint in cache keys)."""
    digest = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def sidecar(output: str | Path) -> Path:
    """The ``<output>.done.json`` file that marks ``output`` complete."""
    output = Path(output)
    return output.with_name(output.name + ".done.json")


def is_done(output: str | Path, key: str) -> bool:
    """True when ``output`` exists and was completed with this ``key``."""
    output = Path(output)
    meta = sidecar(output)
    if not output.exists() or not meta.exists():
        return False
    try:
        return json.loads(meta.read_text(encoding="utf-8")).get("key") == key
    except (OSError, ValueError):
        return False


def done_info(output: str | Path) -> dict:
    """What the stage recorded in its sidecar when it finished (empty when there is none)."""
    try:
        return json.loads(sidecar(output).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def mark_done(output: str | Path, key: str, **info: Any) -> None:
    """Record that ``output`` is complete for ``key`` (plus free-form info for people reading it)."""
    write_text_atomic(sidecar(output), json.dumps({"key": key, **info}, indent=1, sort_keys=True, default=str))


def invalidate(output: str | Path, remove_output: bool = True) -> None:
    """Remove an output's sidecar (and, by default, the output itself: file or folder)."""
    output = Path(output)
    meta = sidecar(output)
    if meta.exists():
        meta.unlink()
    if not remove_output:
        return
    if output.is_dir():
        shutil.rmtree(output)
    elif output.exists():
        output.unlink()


def run_stage(output: str | Path, key: str, compute: Callable[[], dict | None], resumable: bool = False) -> str:
    """Reuse ``output`` when it is done for ``key`` ("cached"); else ``compute()`` it and mark it done.

    ``compute`` writes ``output`` (atomically) and returns info recorded in the sidecar. The sidecar
    is removed first, so a crash mid-stage never leaves an output paired with a key; the output is
    removed too unless the stage is ``resumable`` (it then reuses its own partial work). An info with
    ``"complete": False`` (a resumable stage that could not do everything) is not marked done, so the
    next run tries again ("incomplete").
    """
    if is_done(output, key):
        return "cached"
    invalidate(output, remove_output=not resumable)
    info = compute() or {}
    if info.get("complete") is False:
        return "incomplete"
    mark_done(output, key, **info)
    return "computed"
