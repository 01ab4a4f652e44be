"""COLMAP work in a child process: a crash, a hang or a signal there never takes the run down with it.

pycolmap runs C++ that can abort the process (SQLite "disk is full" inside a destructor), loop for
a long time (bundle adjustment fed a degenerate problem), or print a stack trace when a signal
arrives (glog's failure handler). :func:`run_isolated` runs one such call in a spawned child:

* the result (anything picklable) comes back through a pipe; a Python exception in the child is
  raised again in the parent with its message;
* a child that dies without answering gives :class:`IsolatedCrash` naming the work and the signal,
  or an ENOSPC ``OSError`` naming the folder when its disk is (nearly) full;
* past ``timeout`` seconds the child is killed and :class:`IsolatedTimeout` is raised;
* Ctrl-C or SIGTERM in the parent kill the child and propagate at once.

The child gets the parent's log level and pycolmap's log level, ignores Ctrl-C (the parent handles
it) and dies quietly on SIGTERM.
"""

from __future__ import annotations

import errno
import logging
import multiprocessing
import os
import shutil
import signal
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
    """A Python exception in the child of a type the parent cannot rebuild; the message is the child's."""


def _child(conn: Any, fn: Callable[..., Any], args: tuple, log_level: int, colmap_level: int | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what Ctrl-C does
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        if colmap_level is not None:
            import pycolmap

            pycolmap.logging.minloglevel = colmap_level
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # after pycolmap's import: no stack trace, just exit
        result = fn(*args)
        conn.send(("ok", result))
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
        try:
            conn.send(("error", exc, traceback.format_exc()))
        except Exception:  # the exception does not pickle: send its text
            conn.send(("error", IsolatedError(f"{type(exc).__name__}: {exc}"), traceback.format_exc()))
    finally:
        conn.close()


def _colmap_level() -> int | None:
    import sys

    module = sys.modules.get("pycolmap")
    return int(module.logging.minloglevel) if module is not None else None


def _stop(proc: multiprocessing.process.BaseProcess) -> None:
    if proc.is_alive():
        proc.kill()
    proc.join(5)


def run_isolated(fn: Callable[..., Any], args: tuple, what: str, timeout: float | None = None,
                 disk: str | os.PathLike | None = None) -> Any:
    """``fn(*args)`` in a spawned child process; its result, or its exception raised here (see the
    module docstring). ``what`` names the work in messages; ``disk`` is the folder whose free space
    explains a crash."""
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child_conn, fn, args, logging.getLogger().getEffectiveLevel(),
                                             _colmap_level()), daemon=True)
    proc.start()
    child_conn.close()
    try:
        if not parent_conn.poll(timeout):
            raise IsolatedTimeout(f"{what} ran past its time limit of {timeout:.0f} s (run.colmap_timeout_s) "
                                  "and was stopped")
        try:
            message = parent_conn.recv()
        except EOFError:
            message = None
    except BaseException:
        _stop(proc)
        raise
    finally:
        parent_conn.close()
    proc.join(30)
    if message is None:
        _stop(proc)
        code = proc.exitcode
        if disk is not None and shutil.disk_usage(Path(disk)).free < LOW_DISK_BYTES:
            raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({what} crashed)", str(disk))
        how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
        raise IsolatedCrash(f"{what} crashed in COLMAP ({how})")
    _stop(proc)
    status, *payload = message
    if status == "ok":
        return payload[0]
    exc, trace = payload
    logger.debug("%s failed in its child process:\n%s", what, trace)
    raise exc
