"""Opening the HDF5 files between stages for reading, with an error that names the file."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import h5py

from pipeline.infra.failures import InputError


class UnreadableFileError(InputError):
    """A stage's input file that cannot be read (truncated, overwritten, not HDF5); the message names it."""


@contextlib.contextmanager
def read_h5(path: str | Path) -> Iterator[h5py.File]:
    """``h5py.File(path, "r")``; a file that does not open, or breaks while it is read, raises
    UnreadableFileError naming it (h5py's own message often names no file)."""
    try:
        with h5py.File(path, "r") as fh:
            yield fh
    except (OSError, KeyError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise  # a plain I/O error (missing file, permissions, disk): its own message names the path
        raise UnreadableFileError(f"{path}: cannot be read as HDF5 ({exc}); delete it (or rerun with --fresh) "
                                  "and it is made again") from None
