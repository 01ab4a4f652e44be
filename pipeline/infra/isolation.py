"""COLMAP work in a child process: a crash, a hang or a signal there never takes the run down with it.

pycolmap runs C++ that can abort the process (SQLite "disk is full" inside a destructor), loop for
a long time (bundle adjustment fed a degenerate problem), or print a stack trace when a signal
arrives (glog's failure handler). :func:`run_isolated` runs one such call in a fresh interpreter
(``python -m pipeline.infra.isolation``, so the caller's ``__main__`` is never imported again, unlike
multiprocessing's spawn):

* the function (module-level, pickled by reference) and its arguments go in on stdin, the
  result (anything picklable) comes back through a pipe; a Python exception in the child is raised
  again in the parent;
* a child that dies without answering gives :class:`IsolatedCrash` naming the work and the signal,
  or an ENOSPC ``OSError`` naming the folder when its disk is (nearly) full;
* past ``timeout`` seconds the child is killed and :class:`IsolatedTimeout` is raised;
* Ctrl-C or SIGTERM in the parent kill the child and propagate at once.

The child gets the parent's ``sys.path``, log level and pycolmap log level, ignores Ctrl-C (the
parent handles it), dies quietly on SIGTERM, and dies with its parent (a SIGKILL of the parent never
leaves it running without the run's lock). Its stderr comes back through a pipe: COLMAP's own messages
(glog lines, which pycolmap 4.2.1 prints whatever its log flags say) are passed on through logging
only from ``run.colmap_log_level`` up, the child's Python log lines as they are, and the rest (a C++
stack trace, a Python traceback) is kept for the debug log, its last COLMAP error line named in the
error. An exception of the child while its disk is (nearly) full is reported as ENOSPC.
"""

from __future__ import annotations

import errno
import logging
import os
import pickle
import re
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

CHILD_FLAG = "PIPELINE_ISOLATED_CHILD"  # set in a child's environment: its progress goes to the parent
LOW_DISK_BYTES = 64 << 20  # a child that crashed with less free space than this: the disk was full
GLOG_LINE = re.compile(r"^([IWEF])(?:\d{4}){1,2} \d\d:\d\d:\d\d\.\d+ +\d+ ([^\]]*)\] ?(.*)$")  # I20261220 02:09:57.57 1 f.cc:9] text
PY_LOG_LINE = re.compile(r"^\d\d:\d\d:\d\d (DEBUG|INFO|WARNING|ERROR|CRITICAL) ")  # the child's logging format
PROGRESS_LINE = re.compile(r"^PIPELINE_PROGRESS (\S+) (\d+) (\d+)$")  # a step of the child's work: desc, done, total
COLMAP_LEVELS = {"I": 0, "W": 1, "E": 2, "F": 3}
colmap_logger = logging.getLogger("pipeline.colmap")


class IsolatedCrash(RuntimeError):
    """The child process died without a result (a C++ abort or a signal)."""


class IsolatedTimeout(RuntimeError):
    """The child process ran past its time limit and was killed."""


class IsolatedError(RuntimeError):
    """A Python exception in the child of a type that could not be sent back; the message is the child's."""


def _colmap_level() -> int | None:
    module = sys.modules.get("pycolmap")
    return int(module.logging.minloglevel) if module is not None else None


class _ChildStderr:
    """The child's stderr, line by line: COLMAP's messages passed on from ``level`` up, Python log lines as
    they are, everything else kept (the last lines) for a crash report."""

    def __init__(self, level: int | None) -> None:
        self.level = 2 if level is None else level
        self.buffer = b""
        self.shown = False  # whether the current glog message (and its continuation lines) is passed on
        self.kept: list[str] = []
        self.last_error = ""
        self.bar: Any = None  # the progress bar the child's steps move (pipeline.infra.progress: terminals only)

    def feed(self, chunk: bytes) -> None:
        """Take a chunk of output (b"" at the end: flush what is left)."""
        self.buffer += chunk
        *lines, self.buffer = self.buffer.split(b"\n")
        if not chunk and self.buffer:
            lines, self.buffer = [*lines, self.buffer], b""
        for raw in lines:
            self._line(raw.decode("utf-8", "replace").rstrip("\r"))

    def _line(self, line: str) -> None:
        step = PROGRESS_LINE.match(line)
        if step:
            desc, done, total = step.group(1), int(step.group(2)), int(step.group(3))
            if self.bar is None:
                from pipeline.infra.progress import progress

                self.bar = progress(total=total, desc=desc, unit="image")
            self.bar.total = max(total, done)
            self.bar.n = done
            self.bar.refresh()
            return
        glog = GLOG_LINE.match(line)
        if glog:
            level = COLMAP_LEVELS[glog.group(1)]
            self.shown = level >= self.level and level < 3  # a fatal one is the error's own line
            if level >= 2:
                self.last_error = f"{glog.group(2)}: {glog.group(3)}".strip()
            if self.shown:
                colmap_logger.log(logging.WARNING if level == 1 else logging.ERROR if level == 2 else logging.INFO,
                                  "%s", glog.group(3))
            else:
                self._keep(line)
        elif PY_LOG_LINE.match(line):
            self.shown = False
            sys.stderr.write(line + "\n")
        elif self.shown and line.strip():
            colmap_logger.info("%s", line)
        elif line.strip():
            self._keep(line)

    def _keep(self, line: str) -> None:
        self.kept = [*self.kept[-39:], line]

    def close(self) -> None:
        """Remove the progress bar, if the child drew one."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def report_progress(desc: str, done: int, total: int) -> None:
    """In a child of :func:`run_isolated`: move the parent's progress bar ``desc`` to ``done`` of ``total`` (a
    line on stderr that the parent reads; elsewhere nothing)."""
    if os.environ.get(CHILD_FLAG):
        sys.stderr.write(f"PIPELINE_PROGRESS {desc} {int(done)} {int(total)}\n")
        sys.stderr.flush()


def _read_all(fd: int, err_fd: int, stderr: _ChildStderr, deadline: float | None) -> bytes:
    """Everything written to ``fd`` until the child closes it, passing its stderr on as it comes;
    IsolatedTimeout past ``deadline``."""
    chunks = []
    open_fds = {fd, err_fd}
    while fd in open_fds:
        wait = None if deadline is None else max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select(sorted(open_fds), [], [], wait)
        if not ready:
            raise IsolatedTimeout("")
        for ready_fd in ready:
            chunk = os.read(ready_fd, 1 << 20)
            if ready_fd == err_fd:
                stderr.feed(chunk)
            elif chunk:
                chunks.append(chunk)
            if not chunk:
                open_fds.discard(ready_fd)
    return b"".join(chunks)


def _drain(err_fd: int, stderr: _ChildStderr) -> None:
    """The rest of the child's stderr once it has exited (a crash report comes after the result pipe closed)."""
    while True:
        ready, _, _ = select.select([err_fd], [], [], 2.0)
        if not ready:
            break
        chunk = os.read(err_fd, 1 << 20)
        stderr.feed(chunk)
        if not chunk:
            break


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
    level = _colmap_level()
    payload = pickle.dumps((fn, args, logging.getLogger().getEffectiveLevel(), level))
    read_fd, write_fd = os.pipe()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.infra.isolation", str(write_fd), str(os.getpid())],
                                stdin=subprocess.PIPE, stderr=subprocess.PIPE, pass_fds=(write_fd,),
                                env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), CHILD_FLAG: "1"})
    except BaseException:
        os.close(read_fd)
        os.close(write_fd)
        raise
    os.close(write_fd)
    assert proc.stdin is not None and proc.stderr is not None
    stderr = _ChildStderr(level)
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        try:
            proc.stdin.write(payload)
            proc.stdin.close()
        except BrokenPipeError:  # the child died at once: its exit status says why
            pass
        try:
            answer = _read_all(read_fd, proc.stderr.fileno(), stderr, deadline)
        except IsolatedTimeout:
            raise IsolatedTimeout(f"{what} ran past its time limit of {timeout:.0f} s (run.colmap_timeout_s) "
                                  "and was stopped") from None
        code = proc.wait()
        _drain(proc.stderr.fileno(), stderr)
    except BaseException:
        _stop(proc)
        raise
    finally:
        os.close(read_fd)
        proc.stderr.close()
        stderr.close()
    if stderr.kept:
        logger.debug("%s: the child's other output:\n%s", what, "\n".join(stderr.kept))
    full = disk is not None and shutil.disk_usage(Path(disk)).free < LOW_DISK_BYTES
    if not answer:
        if full:
            raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({what} crashed)", str(disk))
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
        said = f": {stderr.last_error[:300]}" if stderr.last_error else ""
        raise IsolatedCrash(f"{what} crashed in COLMAP ({how}){said}")
    status, *rest = pickle.loads(answer)
    if status == "ok":
        return rest[0]
    exc, trace = rest
    logger.debug("%s failed in its child process:\n%s", what, trace)
    if full and not isinstance(exc, OSError):  # e.g. "No registered database factory succeeded." on a full disk
        raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({what}: {type(exc).__name__}: {exc})", str(disk))
    raise exc


def _die_with_parent(parent: int) -> None:
    """Be killed when the parent dies (Linux: PR_SET_PDEATHSIG), and exit now if it already has."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the check below still runs
            pass
    if os.getppid() != parent:
        os._exit(1)


def _child(write_fd: int, parent: int) -> None:
    """The child's side: read the call from stdin, run it, write ("ok", result) or ("error", exc, trace)."""
    _die_with_parent(parent)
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
    try:
        with os.fdopen(write_fd, "wb") as out:
            out.write(answer)
    except BrokenPipeError:  # the parent is gone: nobody to tell
        os._exit(1)


if __name__ == "__main__":
    _child(int(sys.argv[1]), int(sys.argv[2]))
