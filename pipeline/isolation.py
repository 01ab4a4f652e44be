"""COLMAP work in a child process: a crash, a hang or a signal there never takes the run down with it.

pycolmap runs C++ that can abort the process (SQLite "disk is full" inside a destructor), loop for
a long time (bundle adjustment fed a degenerate problem), or print a stack trace when a signal
arrives (glog's failure handler). :func:`run_isolated` runs one such call in a fresh interpreter
(``python -m pipeline.isolation``, so the caller's ``__main__`` is never imported again, unlike
multiprocessing's spawn):

* the function (module-level, pickled by reference) and its arguments go in on stdin, the
  result (anything picklable) comes back through a pipe; a Python exception in the child is raised
  again in the parent;
* a child that dies without answering gives :class:`IsolatedCrash` naming the work and the signal,
  or an ENOSPC ``OSError`` naming the folder when its disk is (nearly) full;
* past ``timeout`` seconds the child is killed and :class:`IsolatedTimeout` is raised;
* Ctrl-C or SIGTERM in the parent kill the child and propagate at once.

The child gets the parent's ``sys.path``, log level and pycolmap log level, ignores Ctrl-C (the
parent handles it) and dies quietly on SIGTERM. Its stderr is the parent's, so COLMAP's own
messages still show.
"""

from __future__ import annotations

import errno
import logging
import os
import pickle
import select
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

LOW_DISK_BYTES = 64 << 20  # a child that crashed with less free space than this: the disk was full


class IsolatedCrash(RuntimeError):
    """The child process died without a result (a C++ abort or a signal)."""


class IsolatedTimeout(RuntimeError):
    """The child process ran past its time limit and was killed."""


class IsolatedError(RuntimeError):
    """A Python exception in the child of a type that could not be sent back; the message is the child's."""


def _colmap_level() -> int | None:
    module = sys.modules.get("pycolmap")
    return int(module.logging.minloglevel) if module is not None else None


def _read_all(fd: int, proc: subprocess.Popen, deadline: float | None) -> bytes:
    """Everything written to ``fd`` until the child closes it; IsolatedTimeout past ``deadline``."""
    chunks = []
    while True:
        wait = None if deadline is None else max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select([fd], [], [], wait)
        if not ready:
            raise IsolatedTimeout("")
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:  # pragma: no cover - a child that ignores SIGKILL (uninterruptible I/O)
        pass


def run_isolated(fn: Callable[..., Any], args: tuple, what: str, timeout: float | None = None,
                 disk: str | os.PathLike | None = None) -> Any:
    """``fn(*args)`` in a child interpreter; its result, or its exception raised here (see the module
    docstring). ``what`` names the work in messages; ``disk`` is the folder whose free space explains a
    crash."""
    payload = pickle.dumps((fn, args, logging.getLogger().getEffectiveLevel(), _colmap_level()))
    read_fd, write_fd = os.pipe()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.isolation", str(write_fd)], stdin=subprocess.PIPE,
                                pass_fds=(write_fd,), env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    except BaseException:
        os.close(read_fd)
        os.close(write_fd)
        raise
    os.close(write_fd)
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        assert proc.stdin is not None
        try:
            proc.stdin.write(payload)
            proc.stdin.close()
        except BrokenPipeError:  # the child died at once: its exit status says why
            pass
        try:
            answer = _read_all(read_fd, proc, deadline)
        except IsolatedTimeout:
            raise IsolatedTimeout(f"{what} ran past its time limit of {timeout:.0f} s (run.colmap_timeout_s) "
                                  "and was stopped") from None
        code = proc.wait()
    except BaseException:
        _stop(proc)
        raise
    finally:
        os.close(read_fd)
    if not answer:
        if disk is not None and shutil.disk_usage(Path(disk)).free < LOW_DISK_BYTES:
            raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({what} crashed)", str(disk))
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
        raise IsolatedCrash(f"{what} crashed in COLMAP ({how})")
    status, *rest = pickle.loads(answer)
    if status == "ok":
        return rest[0]
    exc, trace = rest
    logger.debug("%s failed in its child process:\n%s", what, trace)
    raise exc


def _child(write_fd: int) -> None:
    """The child's side: read the call from stdin, run it, write ("ok", result) or ("error", exc, trace)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C does
    fn, args, log_level, colmap_level = pickle.loads(sys.stdin.buffer.read())
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        if colmap_level is not None:
            import pycolmap

            pycolmap.logging.minloglevel = colmap_level
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # after pycolmap's import: no stack trace, just exit
        answer = pickle.dumps(("ok", fn(*args)))
    except BaseException as exc:  # every failure goes back to the parent
        trace = traceback.format_exc()
        try:
            answer = pickle.dumps(("error", exc, trace))
        except Exception:  # the exception does not pickle: send its text
            answer = pickle.dumps(("error", IsolatedError(f"{type(exc).__name__}: {exc}"), trace))
    with os.fdopen(write_fd, "wb") as out:
        out.write(answer)


if __name__ == "__main__":
    _child(int(sys.argv[1]))
