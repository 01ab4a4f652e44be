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
import stat
import time
from collections.abc import Iterator
from pathlib import Path

from pipeline.infra.paths import UnsafePathError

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
    path = path.parent.resolve() / path.name  # the folder resolved, the lock itself never followed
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
    try:  # never through a link: a lock planted as a symlink would write its text into the file it names
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0), 0o644)
    except OSError as exc:
        if os.path.islink(path) or exc.errno == errno.ELOOP:
            raise UnsafePathError(f"{path}: the lock of {what} is a symbolic link; locks are never written through "
                                  "a link (remove it)") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UnsafePathError(f"{path}: the lock of {what} is not a regular file (remove it)")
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
def run_lock(work: str | os.PathLike, out: str | os.PathLike | None = None, what: str = "work folder") -> Iterator[None]:
    """Hold the lock of the folder ``work`` (``what`` names it in messages; a ``--model-out`` folder has one too)
    and the submission's, when ``out`` is given, for the block."""
    work = Path(work)
    with contextlib.ExitStack() as stack:
        stack.enter_context(_locked(work / ".lock", f"{what} {work}"))
        if out is not None:
            out = Path(out)
            stack.enter_context(_locked(out.parent / f".{out.name}.lock", f"submission {out}"))
        yield
