"""How a run stops early: a Ctrl-C and the I/O errors that end it, each told in one line."""

from __future__ import annotations

import errno
import os

# Errors of the file system, not of one scene's data: the next scene would fail the same way.
FATAL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR,
                errno.EEXIST, errno.EIO}
_MESSAGES = {os.strerror(e): e for e in FATAL_ERRNOS}


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a stage of a scene (the work done so far is kept; a rerun resumes)."""

    def __init__(self, scene: str, stage: str) -> None:
        super().__init__(scene, stage)
        self.scene, self.stage = scene, stage

    def __str__(self) -> str:
        return f"interrupted during {self.stage} of {self.scene}; rerun the same command to resume"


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
    return f"{where}: {os.strerror(code)} (errno {errno.errorcode[code]})"
