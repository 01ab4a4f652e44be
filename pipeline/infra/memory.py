"""Memory given back to the system between the steps of a run.

glibc's allocator keeps the pages of freed small blocks (matches, keypoints, a model's points: millions of them)
in the process for reuse, so a process that held a gigabyte once keeps that resident for the rest of the run even
when it holds little: measured at 800 views, the run's own process held 1.05 GB during mapping, of which
``malloc_trim`` returned 540 MB. :func:`release_freed_memory` hands such pages back; it is called between stages
and between the big steps of mapping (a no-op where the C library has no ``malloc_trim``: macOS, musl).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    """glibc's ``malloc_trim``, or None where the C library has none."""
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


def release_freed_memory() -> bool:
    """Return the free pages of the C heap to the system; True when the C library could (glibc)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
