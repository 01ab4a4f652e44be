"""The one cache mechanism of the stages: an output counts as done only when its ``.done.json``
sidecar holds the same key and the output still has the content the stage wrote.

A stage's key hashes its own settings, the keys of the stages it reads and the identity (content
hash) of the images it depends on, so changing a setting or an image reruns that stage and every
stage after it, while a rerun with the same inputs reuses it. The sidecar also records the output's
fingerprint (size and SHA-1 of the file, or of every file of a folder): an output that was deleted,
truncated or overwritten since is recomputed, with a warning naming it, instead of being trusted.
Matching additionally resumes pair by pair inside its own file
(:class:`pipeline.io.matches_h5.MatchesWriter`).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.atomic import remove_stale_temporaries, write_text_atomic
from pipeline.paths import remove_tree

logger = logging.getLogger(__name__)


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


def fingerprint(output: str | Path) -> dict[str, list]:
    """Size and SHA-1 of a file (key ``""``), or of every file under a folder (keys: relative paths)."""
    output = Path(output)
    files = [output] if output.is_file() else sorted(p for p in output.rglob("*") if p.is_file())
    return {("" if p == output else p.relative_to(output).as_posix()): [p.stat().st_size, file_sha1(p)] for p in files}


def is_done(output: str | Path, key: str) -> bool:
    """True when ``output`` exists, was completed with this ``key``, and still has the content recorded
    then (a sidecar without a fingerprint, from an older run, is trusted)."""
    output = Path(output)
    meta = sidecar(output)
    if not output.exists() or not meta.exists():
        return False
    try:
        info = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(info, dict) or info.get("key") != key:
        return False
    recorded = info.get("fingerprint")
    if recorded is None:
        return True
    try:
        now = fingerprint(output)
    except OSError:
        now = None
    if now != recorded:
        now = now or {}
        changed = sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k))
        where = ", ".join(str(output / k) if k else str(output) for k in changed[:3]) or str(output)
        logger.warning("%s changed since its stage wrote it (%s): recomputing it", output, where)
        return False
    return True


def done_info(output: str | Path) -> dict:
    """What the stage recorded in its sidecar when it finished (empty when there is none)."""
    try:
        return json.loads(sidecar(output).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def mark_done(output: str | Path, key: str, **info: Any) -> None:
    """Record that ``output`` is complete for ``key``, with its fingerprint (plus free-form info for people)."""
    record = {"key": key, **info, "fingerprint": fingerprint(output)}
    write_text_atomic(sidecar(output), json.dumps(record, indent=1, sort_keys=True, default=str))


def invalidate(output: str | Path, remove_output: bool = True) -> None:
    """Remove an output's sidecar (and, by default, the output itself: file or folder)."""
    output = Path(output)
    meta = sidecar(output)
    if meta.exists():
        meta.unlink()
    if remove_output:
        remove_tree(output, output.parent)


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
    invalidate(output, remove_output=not resumable)  # a resumable output checks its own parts (pair by pair)
    remove_stale_temporaries(output)  # what a killed or crashed earlier attempt left beside it
    info = compute() or {}
    if info.get("complete") is False:
        return "incomplete"
    mark_done(output, key, **info)
    return "computed"
