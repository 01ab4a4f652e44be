"""Atomic file writes: write to a temporary sibling, fsync, then rename over the target."""

from __future__ import annotations

import contextlib
import csv
import glob
import io
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import h5py


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left untouched, so a crash
    never leaves a half-written output that a rerun would mistake for a finished one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o644)  # mkstemp makes owner-only files; outputs are meant to be shared
    try:
        yield tmp_path
        with open(tmp_path, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:  # e.g. a write that hit a full disk: name the file
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def remove_stale_temporaries(path: str | os.PathLike) -> None:
    """Delete the temporary siblings ``atomic_path`` makes for ``path`` (``.<name>.*``, with SQLite's
    ``-wal`` / ``-shm`` beside a database) that a killed or crashed process left behind."""
    path = Path(path)
    if path.parent.is_dir():
        for stale in path.parent.glob(f".{glob.escape(path.name)}.*"):
            if stale.is_file():
                stale.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a full disk raises a plain OSError and leaves nothing behind)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def h5_atomic(path: str | os.PathLike) -> Iterator[h5py.File]:
    """An HDF5 file built in memory, then written to ``path`` atomically.

    HDF5 writes lazily and reports a full disk only while closing objects, where h5py cannot raise
    (and the library can crash); building the file in memory keeps every disk write in Python.
    """
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as fh:
        yield fh
    write_bytes_atomic(path, buffer.getvalue())


def write_csv_atomic(path: str | os.PathLike, header: list[str], rows: Iterable[list]) -> None:
    """Write a CSV (``\n`` line ends) atomically. A row with a carriage return in a value (a file name
    may hold one) is written with every value quoted: the csv module quotes only the line terminator's
    characters, and an unquoted CR would split the row for every reader."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    quoted = csv.writer(buf, lineterminator="\n", quoting=csv.QUOTE_ALL)
    writer.writerow(header)
    for row in rows:
        (quoted if any("\r" in str(v) for v in row) else writer).writerow(row)
    write_text_atomic(path, buf.getvalue())
