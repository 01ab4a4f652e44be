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
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.atomic import remove_stale_temporaries, write_text_atomic
from pipeline.io.limits import MAX_TABLE_BYTES, read_text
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


class PlantedFileError(OSError):
    """A stage output that is a symbolic link, a device or a FIFO: never this project's, never read."""


def _regular(path: Path) -> Path:
    """``path`` when it is a regular file and no link; PlantedFileError otherwise."""
    st = os.lstat(path)
    if not stat.S_ISREG(st.st_mode):
        raise PlantedFileError(f"{path}: {'a symbolic link' if stat.S_ISLNK(st.st_mode) else 'not a regular file'}")
    return path


def fingerprint(output: str | Path) -> dict[str, list]:
    """Size and SHA-1 of a file (key ``""``), or of every file under a folder (keys: relative paths).
    PlantedFileError for a link, a device or a FIFO among them (what a stage writes is none of these)."""
    output = Path(output)
    if output.is_symlink():
        raise PlantedFileError(f"{output}: a symbolic link")
    files = [output] if not output.is_dir() else sorted(p for p in output.rglob("*") if not p.is_dir() or p.is_symlink())
    return {("" if p == output else p.relative_to(output).as_posix()): [_regular(p).stat().st_size, file_sha1(p)]
            for p in files}


def read_json(path: Path) -> object:
    """A JSON file the stages wrote in the work folder (a sidecar, ``stages.json``), or None for a missing,
    planted (a link, a FIFO) or unreadable one."""
    try:
        return json.loads(read_text(_regular(path), MAX_TABLE_BYTES, "stage sidecar"))
    except (OSError, ValueError):
        return None


def is_done(output: str | Path, key: str) -> bool:
    """True when ``output`` exists, was completed with this ``key``, and still has the content recorded
    then (a sidecar without a fingerprint, from an older run, is trusted)."""
    output = Path(output)
    meta = sidecar(output)
    if not os.path.lexists(output) or not meta.exists():
        return False
    info = read_json(meta)
    if not isinstance(info, dict) or info.get("key") != key:
        return False
    recorded = info.get("fingerprint")
    if recorded is None:
        return True
    try:
        now = fingerprint(output)
    except PlantedFileError as exc:
        logger.warning("%s: recomputing it", exc)
        return False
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
    info = read_json(sidecar(output))
    return info if isinstance(info, dict) else {}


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


def run_stage(output: str | Path, key: str, compute: Callable[[], dict | None], resumable: bool = False
              ) -> tuple[str, dict]:
    """Reuse ``output`` when it is done for ``key`` ("cached"); else ``compute()`` it and mark it done
    ("computed"). Returns the status and the stage's info (recorded in the sidecar, or just returned).

    ``compute`` writes ``output`` (atomically) and returns info recorded in the sidecar. The sidecar
    is removed first, so a crash mid-stage never leaves an output paired with a key; the output is
    removed too unless the stage is ``resumable`` (it then reuses its own partial work). An info with
    ``"complete": False`` (a stage that could not do everything: pairs that failed, or time that ran out)
    is not marked done, so the next run tries again ("incomplete"); its output is still this run's to use.
    """
    if is_done(output, key):
        return "cached", done_info(output)
    invalidate(output, remove_output=not resumable)  # a resumable output checks its own parts (pair by pair)
    remove_stale_temporaries(output)  # what a killed or crashed earlier attempt left beside it
    info = compute() or {}
    if info.get("complete") is False:
        return "incomplete", info
    mark_done(output, key, **info)
    return "computed", info
