"""Untrusted text inputs read within bounds: configs, CSVs (sample submissions, labels, thresholds,
``test.csv``), pairs lists.

Each is read only when it is a regular file of at most a stated size, so ``/dev/zero``, a FIFO or a
multi-gigabyte file is one line naming it instead of a machine out of memory; and any text of theirs
that reaches a message is cut to a readable length (:func:`pipeline.infra.failures.shorten`).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from pipeline.infra.failures import InputError

MAX_CONFIG_BYTES = 1 << 20  # a config file: a few kB in practice
MAX_TABLE_BYTES = 256 << 20  # a CSV: a million rows of a few hundred bytes
MAX_LIST_BYTES = 256 << 20  # a pairs list: a million pairs of two long names


class InputTooLargeError(InputError):
    """A text input that is not a regular file, or larger than its limit; the message names it."""


def check_text_file(path: str | os.PathLike, limit: int, what: str) -> int:
    """The size of ``path`` when it is a regular file of at most ``limit`` bytes, else InputTooLargeError
    (FileNotFoundError when it does not exist, as ``open`` would raise)."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a device, FIFO or socket"
        raise InputTooLargeError(f"{path}: the {what} is {kind}, not a regular file")
    if st.st_size > limit:
        raise InputTooLargeError(f"{path}: the {what} is {st.st_size / 1e6:.1f} MB, above its limit of "
                                 f"{limit / 1e6:.0f} MB")
    return st.st_size


def read_bytes(path: str | os.PathLike, limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (see :func:`check_text_file`)."""
    check_text_file(path, limit, what)
    with open(path, "rb") as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:  # it grew since
        raise InputTooLargeError(f"{path}: the {what} is above its limit of {limit / 1e6:.0f} MB")
    return data


def read_text(path: str | os.PathLike, limit: int, what: str, encoding: str = "utf-8") -> str:
    """The text of a regular file of at most ``limit`` bytes (UnicodeDecodeError as ``read_text``)."""
    return read_bytes(path, limit, what).decode(encoding)


@contextlib.contextmanager
def open_text(path: str | os.PathLike, limit: int, what: str, encoding: str = "utf-8-sig") -> Iterator[TextIO]:
    """A text stream (CSV-ready: ``newline=""``) of a regular file of at most ``limit`` bytes."""
    data = read_bytes(Path(path), limit, what)
    yield io.TextIOWrapper(io.BytesIO(data), encoding=encoding, newline="")


class PlantedFileError(OSError):
    """A stage output that is a symbolic link, a device or a FIFO: never this project's, never read."""


def regular_file(path: Path) -> Path:
    """``path`` when it is a regular file and no link; PlantedFileError otherwise."""
    st = os.lstat(path)
    if not stat.S_ISREG(st.st_mode):
        raise PlantedFileError(f"{path}: {'a symbolic link' if stat.S_ISLNK(st.st_mode) else 'not a regular file'}")
    return path


def read_json(path: Path) -> object:
    """A JSON file the stages wrote in the work folder (a sidecar, ``stages.json``), or None for a missing,
    planted (a link, a FIFO) or unreadable one."""
    try:
        return json.loads(read_text(regular_file(path), MAX_TABLE_BYTES, "work file"))
    except (OSError, ValueError):
        return None
