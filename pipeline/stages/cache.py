"""The one cache mechanism of the stages: an output counts as done only when its ``.done.json``
sidecar holds the same key and the output still has the content the stage wrote.

A stage's key hashes its own settings, the keys of the stages it reads and the identity (content
hash) of the images it depends on, so changing a setting or an image reruns that stage and every
stage after it, while a rerun with the same inputs reuses it. The sidecar also records the output's
fingerprint (size and SHA-1 of the file, or of every file of a folder): an output that was deleted,
truncated or overwritten since is recomputed, with a warning naming it, instead of being trusted.
Matching additionally resumes pair by pair inside its own file
(:class:`pipeline.io.matches_h5.MatchesWriter`).

Keys depend on content, not on where a scene lies, so one run's work folder indexes every output it
completes by key (``WORK/.outputs-by-key/``): a scene of other folder and scene names with the same images
and settings (the photos command on a folder a competition run already reconstructed) copies the output
from there instead of computing it again, once the copy's source is checked done for that key.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.infra.paths import is_within, remove_tree
from pipeline.io.atomic import remove_stale_temporaries, write_text_atomic
from pipeline.io.digest import file_sha1, stage_key
from pipeline.io.limits import PlantedFileError, read_json, regular_file

logger = logging.getLogger(__name__)


def sidecar(output: str | Path) -> Path:
    """The ``<output>.done.json`` file that marks ``output`` complete."""
    output = Path(output)
    return output.with_name(output.name + ".done.json")


def fingerprint(output: str | Path) -> dict[str, list]:
    """Size and SHA-1 of a file (key ``""``), or of every file under a folder (keys: relative paths).
    PlantedFileError for a link, a device or a FIFO among them (what a stage writes is none of these)."""
    output = Path(output)
    if output.is_symlink():
        raise PlantedFileError(f"{output}: a symbolic link")
    files = [output] if not output.is_dir() else sorted(p for p in output.rglob("*") if not p.is_dir() or p.is_symlink())
    return {("" if p == output else p.relative_to(output).as_posix()): [regular_file(p).stat().st_size, file_sha1(p)]
            for p in files}


def is_done(output: str | Path, key: str) -> bool:
    """True when ``output`` exists, was completed with this ``key`` (not ``complete: false``), and still has
    the content recorded then."""
    output = Path(output)
    meta = sidecar(output)
    if not os.path.lexists(output) or not meta.exists():
        return False
    info = read_json(meta)
    if not isinstance(info, dict) or info.get("key") != key or info.get("complete") is False:
        return False
    recorded = info.get("fingerprint")
    try:
        now = fingerprint(output)
    except PlantedFileError as exc:
        logger.warning("%s: recomputing it", exc)
        return False
    except OSError:
        now = None
    if now != recorded:
        now = now or {}
        recorded = recorded if isinstance(recorded, dict) else {}
        changed = sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k))
        where = ", ".join(str(output / k) if k else str(output) for k in changed[:3]) or str(output)
        logger.warning("%s changed since its stage wrote it (%s): recomputing it", output, where)
        return False
    return True


def done_info(output: str | Path) -> dict:
    """What the stage said of ``output`` in its sidecar (empty when there is none)."""
    info = read_json(sidecar(output))
    return info if isinstance(info, dict) else {}


def note(output: str | Path, **info: Any) -> None:
    """What a stage says of its ``output`` while it computes it (counts, ``complete=False`` when it could not
    do all its work), kept in the output's sidecar; the stage loop adds the key and fingerprint once the
    stage has returned (:func:`run_stage`). Several calls add up."""
    record = {k: v for k, v in done_info(output).items() if k not in ("key", "fingerprint")}
    record.update(info)
    write_text_atomic(sidecar(output), json.dumps(record, indent=1, sort_keys=True, default=str))


def mark_done(output: str | Path, key: str, **info: Any) -> None:
    """Record that ``output`` was made for ``key``, with its fingerprint and the stage's info."""
    record = {"key": key, **info, "fingerprint": fingerprint(output)}
    write_text_atomic(sidecar(output), json.dumps(record, indent=1, sort_keys=True, default=str))


def invalidate(output: str | Path, remove_output: bool = True) -> None:
    """Remove an output's sidecar (and, by default, the output itself: file or folder)."""
    output = Path(output)
    meta = sidecar(output)
    if os.path.lexists(meta):
        meta.unlink()
    if remove_output:
        remove_tree(output, output.parent)


INDEX = ".outputs-by-key"  # in a run's work folder: <output name>.<key>.json -> where such an output lies


def _index_entry(work: Path, output: Path, key: str) -> Path:
    return work / INDEX / f"{output.name}.{key}.json"


def remember(work: Path, output: str | Path, key: str) -> None:
    """Index ``output`` (done for ``key``, inside the run's work folder ``work``) for other scenes of the run."""
    output = Path(output)
    index = Path(work) / INDEX
    if index.is_symlink() or (index.exists() and not index.is_dir()):  # planted: never written through
        logger.warning("%s is not a folder this project made: outputs are not indexed by key", index)
        return
    if is_within(output, work):
        rel = os.path.relpath(output.resolve(), Path(work).resolve())
        write_text_atomic(_index_entry(work, output, key), json.dumps({"output": rel}))


def reuse(work: Path, output: str | Path, key: str) -> dict | None:
    """Copy an output done for ``key`` elsewhere in ``work`` (see the module docstring) to ``output``, with
    its sidecar; what its stage said of it, or None when there is none to copy."""
    output = Path(output)
    entry = _index_entry(work, output, key)
    if (Path(work) / INDEX).is_symlink() or entry.is_symlink() or not entry.is_file():
        return None
    try:
        rel = read_json(entry).get("output")
        source = Path(work).joinpath(str(rel))
    except (OSError, ValueError, AttributeError, TypeError):
        return None
    if (not isinstance(rel, str) or not is_within(source, work) or source.is_symlink()
            or source.resolve() == output.resolve() or not is_done(source, key)):
        return None
    info = {k: v for k, v in done_info(source).items() if k not in ("key", "fingerprint")}
    staging = output.with_name(f".{output.name}.reused")
    remove_tree(staging, output.parent)
    if source.is_dir():
        shutil.copytree(source, staging, symlinks=True)
    else:
        shutil.copyfile(source, staging)
    remove_tree(output, output.parent)
    os.replace(staging, output)
    mark_done(output, key, **info)
    logger.info("%s: the same key as %s (same images and settings): copied from there", output, source)
    return info


def run_stage(output: str | Path, key: str, compute: Callable[[], object], resumable: bool = False,
              work: Path | None = None) -> tuple[str, dict]:
    """Reuse ``output`` when it is done for ``key`` ("cached"); else ``compute()`` it and mark it done
    ("computed"). Returns the status and what the stage said of its output (:func:`note`).

    ``compute`` writes ``output`` (atomically). The sidecar is removed first, so a crash mid-stage never
    leaves an output paired with a key; the output is removed too unless the stage is ``resumable`` (it
    then reuses its own partial work). An output noted ``complete=False`` (a stage that could not do
    everything: pairs that failed, or time that ran out) is recorded with its key but not as done, so the
    next run tries again ("incomplete"); it is still this run's to use, and later stages key on it.
    """
    if is_done(output, key):
        return "cached", done_info(output)
    invalidate(output, remove_output=not resumable)  # a resumable output checks its own parts (pair by pair)
    remove_stale_temporaries(output)  # what a killed or crashed earlier attempt left beside it
    reused = reuse(work, output, key) if work is not None else None
    if reused is not None:
        return "cached", reused
    compute()
    info = {k: v for k, v in done_info(output).items() if k not in ("key", "fingerprint")}
    mark_done(output, key, **info)
    if work is not None and info.get("complete") is not False:
        remember(work, output, key)
    return ("incomplete" if info.get("complete") is False else "computed"), info


def output_key(output: str | Path) -> str | None:
    """What a later stage's key takes of ``output``: its key, marked with how far it got when it is incomplete
    (so neither the complete rerun nor one that gets further reuses what was built on it); None when the
    output was never made."""
    info = done_info(output)
    if "key" not in info:
        return None
    if info.get("complete") is False:
        said = {k: v for k, v in info.items() if k not in ("key", "fingerprint")}
        return stage_key(info["key"], "incomplete", said)
    return str(info["key"])
