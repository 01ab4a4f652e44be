"""One run at a time per work folder and per submission: advisory locks (``fcntl.flock``) held for the run.

``WORK/.lock`` and ``.<submission name>.lock`` beside the submission each hold the pid of the run that
holds them. A second run that finds either taken stops at once with one line naming the holder
(:class:`RunLockedError`), before it reads or writes anything. The locks are released when the run
ends, or by the system when its process dies, so a killed run never leaves a stale lock. Within one
process the locks are reentrant (the CLI and the run it calls both take them).
"""

from __future__ import annotations

import contextlib
import errno
import os
import time
from collections.abc import Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Linux / macOS: no locking
    fcntl = None  # type: ignore[assignment]

_HELD: dict[Path, tuple[int, int]] = {}  # resolved lock path -> (fd, count) in this process


class RunLockedError(RuntimeError):
    """Another run holds the work folder or the submission; the message names it and its pid."""


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "unknown pid"


@contextlib.contextmanager
def _locked(path: Path, what: str) -> Iterator[None]:
    path = path.resolve()
    if path in _HELD:
        fd, count = _HELD[path]
        _HELD[path] = (fd, count + 1)
        try:
            yield
        finally:
            fd, count = _HELD[path]
            _HELD[path] = (fd, count - 1)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                    raise
                raise RunLockedError(f"{what} is in use by another run ({_holder(fd)}); wait for it to finish "
                                     "or use another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, since {time.strftime('%H:%M:%S')}".encode(), 0)
        _HELD[path] = (fd, 1)
        try:
            yield
        finally:
            _HELD.pop(path, None)
    finally:
        os.close(fd)  # closing the descriptor releases the lock


@contextlib.contextmanager
def run_lock(work: str | os.PathLike, out: str | os.PathLike | None = None) -> Iterator[None]:
    """Hold the work folder's lock (and the submission's, when ``out`` is given) for the block."""
    work = Path(work)
    with contextlib.ExitStack() as stack:
        stack.enter_context(_locked(work / ".lock", f"work folder {work}"))
        if out is not None:
            out = Path(out)
            stack.enter_context(_locked(out.parent / f".{out.name}.lock", f"submission {out}"))
        yield
