"""How a run stops early: Ctrl-C, SIGTERM and the I/O errors that end it, each told in one line, and
the exit codes of the commands.

Exit codes: 0 every scene was reconstructed (or stopped where ``--stop-after`` asked); 1 an I/O error
stopped the run (disk full, unwritable folder); 2 bad input or config (nothing was done); 3 the
submission is complete but some scenes failed, were not finished or have no model (each named on
stderr); 75 another run holds the work folder or the submission (try again later); 130 interrupted
by Ctrl-C; 143 terminated by SIGTERM (what Kaggle and job schedulers send). After 1, 3, 130 and 143 a
rerun of the same command resumes from what is cached.
"""

from __future__ import annotations

import errno
import os
import signal

# Errors of the file system, not of one scene's data: the next scene would fail the same way.
FATAL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR,
                errno.EEXIST, errno.EIO}
_MESSAGES = {os.strerror(e): e for e in FATAL_ERRNOS}


EXIT_OK, EXIT_IO, EXIT_INPUT, EXIT_DEGRADED, EXIT_LOCKED, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 1, 2, 3, 75, 130, 143
EXIT_INTERNAL = 70  # a bug: an exception no rule above knows (one line; PIPELINE_DEBUG=1 shows the traceback)


class InputError(ValueError):
    """Bad input or arguments (a file, a CSV column, a config key, a path): the message names it; exit 2."""


class ConfigError(InputError):
    """A config file or override that cannot be used (or asks for what the hardware cannot run); the message
    names the file or key."""


MAX_SHOWN = 120  # characters of an input's text shown in a message


def shorten(text: object, limit: int = MAX_SHOWN) -> str:
    """Text from an input cut to ``limit`` characters (saying how long it was), for messages: a 1 GB name
    in a pairs list is not echoed into every line of the log."""
    text = str(text)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (raised by the handler :func:`terminate_on_sigterm` installs)."""


def terminate_on_sigterm() -> None:
    """Turn SIGTERM into :class:`Terminated`, so a terminated run stops like a Ctrl-C: one line, its work
    kept (and COLMAP's own signal handler, which prints a stack trace, is replaced)."""

    def handler(signum: int, frame: object) -> None:
        raise Terminated()

    signal.signal(signal.SIGTERM, handler)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during a stage of a scene (the work done so far is kept; a rerun resumes)."""

    def __init__(self, scene: str, stage: str, by: BaseException | None = None) -> None:
        super().__init__(scene, stage)
        self.scene, self.stage = scene, stage
        self.terminated = isinstance(by, Terminated)

    @property
    def exit_code(self) -> int:
        """143 after SIGTERM, 130 after Ctrl-C."""
        return EXIT_TERMINATED if self.terminated else EXIT_INTERRUPTED

    def __str__(self) -> str:
        how = "terminated (SIGTERM)" if self.terminated else "interrupted"
        return f"{how} during {self.stage} of {self.scene}; rerun the same command to resume"


def fatal_io_error(exc: BaseException) -> str | None:
    """One line naming the path and the meaning of the errno when ``exc`` is an I/O error that ends
    the run (disk full, read-only or unwritable folder, a file where a folder is expected), else None.

    HDF5 reports a full disk as an OSError without errno, its message holding the C library's text.
    """
    if not isinstance(exc, OSError):
        return None
    code = exc.errno if exc.errno in FATAL_ERRNOS else next((e for m, e in _MESSAGES.items() if m in str(exc)), None)
    if code is None:
        return None
    where = exc.filename or "(a file under the work folder)"
    said = exc.strerror if exc.errno == code and exc.strerror and exc.strerror.startswith(os.strerror(code)) else None
    return f"{where}: {said or os.strerror(code)} (errno {errno.errorcode[code]})"
