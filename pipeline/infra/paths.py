"""Paths built from untrusted input stay under their root, and nothing outside the work folder is deleted.

Dataset, scene and image names come from CSV files and folder listings. :func:`check_name` accepts
one path component (no separator, not ``.`` or ``..``, no NUL, at most 255 bytes); :func:`inside`
joins names to a root and checks that the result, symlinks resolved, lies under it;
:func:`remove_tree` is the one function that deletes folders, and it refuses anything that is not
strictly inside its root or that overlaps a protected folder (the input data).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from pipeline.infra.failures import InputError, shorten

MAX_NAME_BYTES = 255  # a path component on ext4, xfs, btrfs, tmpfs, overlayfs


class UnsafePathError(InputError):
    """A name or path that would leave its root (or cannot be a file name); the message says where it came from."""


def check_name(name: str, what: str) -> str:
    """``name`` if it is usable as one path component, else UnsafePathError naming ``what`` (e.g. the
    file and line it came from) and the problem."""
    problem = None
    shown = shorten(repr(name))
    if name in ("", ".", ".."):
        problem = f"{shown} is not a name"
    elif "/" in name or "\\" in name:
        problem = f"{shown} contains a path separator"
    elif "\0" in name:
        problem = f"{shown} contains a NUL character"
    elif len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        problem = f"a name of {len(name.encode('utf-8', 'surrogateescape'))} bytes (at most {MAX_NAME_BYTES})"
    if problem:
        raise UnsafePathError(f"{what}: {problem}")
    return name


def is_within(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    """Whether ``path`` (symlinks resolved) is ``root`` or lies under it."""
    p, r = Path(path).resolve(), Path(root).resolve()
    return p == r or r in p.parents


def inside(root: str | os.PathLike, *names: str, what: str = "path") -> Path:
    """``root / names...`` after checking each name and that the result stays under ``root``."""
    for name in names:
        check_name(name, what)
    path = Path(root).joinpath(*names)
    if not is_within(path, root):
        raise UnsafePathError(f"{what}: {path} resolves outside {root}")
    return path


def check_removable(path: str | os.PathLike, root: str | os.PathLike, protect: Iterable[str | os.PathLike] = ()) -> None:
    """UnsafePathError unless :func:`remove_tree` may delete ``path`` (see there)."""
    path = Path(path)
    # A link is removed itself (its target is left alone), so where the link lies is what is checked.
    target = path.parent.resolve() / path.name if path.is_symlink() else path.resolve()
    base = Path(root).resolve()
    if target == base or base not in target.parents:
        raise UnsafePathError(f"refusing to delete {path}: it is not inside {root}")
    for guarded in protect:
        g = Path(guarded).resolve()
        if g == target or g in target.parents or target in g.parents:
            raise UnsafePathError(f"refusing to delete {path}: it overlaps the input folder {guarded}")


def remove_tree(path: str | os.PathLike, root: str | os.PathLike, protect: Iterable[str | os.PathLike] = ()) -> None:
    """Delete the file or folder ``path``, which must lie strictly inside ``root`` and neither contain nor
    lie inside any ``protect`` folder; otherwise UnsafePathError and nothing is deleted. Symlinks
    are resolved first, so a link cannot redirect the deletion; a link itself is unlinked, never followed."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    check_removable(path, root, protect)
    if path.is_symlink() or not path.is_dir():
        path.unlink()
    else:
        shutil.rmtree(path)


# The files of an input folder a submission must never replace (labels, thresholds, sample submissions).
INPUT_FILE_NAMES = ("sample_submission.csv", "train_labels.csv", "train_thresholds.csv", "calibration.csv", "test.csv")


def check_roots(data: str | os.PathLike, work: str | os.PathLike, out: str | os.PathLike | None,
                image_extensions: Iterable[str] = ()) -> None:
    """UnsafePathError when the submission ``out`` would replace an input of the run (an image, labels,
    thresholds, a sample submission inside ``data``), or the work folder lies in a split folder of
    ``data`` (``train/``, ``test/``), where its folders would be read as datasets or scenes."""
    if out is not None and is_within(out, data):
        name = Path(out).name
        if name in INPUT_FILE_NAMES or Path(name).suffix.lower() in tuple(image_extensions):
            raise UnsafePathError(f"--out {out} would replace an input of the run ({name} inside the input folder "
                                  f"{data}, which is only read); write the submission elsewhere")
    for split in ("train", "test"):
        if is_within(work, Path(data) / split):
            raise UnsafePathError(f"--work {work} lies inside {Path(data) / split}, where its folders would be read as "
                                  "scenes; use a work folder outside it")


def protected(data: str | os.PathLike, work: str | os.PathLike, image_dirs: Iterable[str | os.PathLike]) -> list[Path]:
    """The folders no deletion may touch: the whole input folder, or, when the work folder lies inside
    it, the parts of it the run reads (its split folders and image folders)."""
    data = Path(data)
    if not is_within(work, data):
        return [data]
    return [data / s for s in ("train", "test") if (data / s).is_dir()] + [Path(d) for d in image_dirs]


def check_output(out: str | os.PathLike, what: str, reads: Iterable[str | os.PathLike] = (), folder: bool = False) -> None:
    """UnsafePathError unless a command may write ``out`` (``what`` names the option): it is not a symbolic
    link (outputs are never written through one), not a folder where a file goes (or a file where a folder
    goes, ``folder=True``), not one of the files of ``reads`` (what the command reads), not inside one of
    its folders, and, for a folder, holding none of them."""
    out = Path(out)
    if out.is_symlink():
        raise UnsafePathError(f"{what} {out}: is a symbolic link; outputs are never written through a link")
    if folder and out.exists() and not out.is_dir():
        raise UnsafePathError(f"{what} {out}: is a file, not a folder")
    if not folder and out.is_dir():
        raise UnsafePathError(f"{what} {out}: is a folder; give the file to write")
    for read in reads:
        read = Path(read)
        if not os.path.lexists(read):
            continue
        if read.is_dir() and is_within(out, read):
            raise UnsafePathError(f"{what} {out}: lies inside {read}, which this command only reads; write elsewhere")
        if not read.is_dir() and out.resolve() == read.resolve():
            raise UnsafePathError(f"{what} {out}: would replace the input {read}; write elsewhere")
        if folder and is_within(read, out):
            raise UnsafePathError(f"{what} {out}: holds {read}, which this command only reads; write elsewhere")


MARKER = ".topicfm-sfm"  # the file that says a folder was written by this project (and by which command)


def check_claim(folder: str | os.PathLike, kind: str, what: str, overwrite: bool = False) -> None:
    """UnsafePathError unless ``folder`` may be written by the command of ``kind`` (e.g. ``model``): it does
    not exist, is empty, or holds this project's marker for ``kind``; a non-empty folder without it is the
    user's, and is written only with ``overwrite``. A file or a link is never a folder to write."""
    folder = Path(folder)
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise UnsafePathError(f"{what} {folder}: is {'a symbolic link' if folder.is_symlink() else 'a file'}, "
                              "not a folder")
    if not folder.is_dir() or overwrite:
        return
    marker = folder / MARKER
    if marker.is_file() and not marker.is_symlink():
        try:
            if marker.read_text(encoding="utf-8", errors="replace").split()[:1] == [kind]:
                return
        except OSError:
            pass
    if any(True for _ in folder.iterdir()):
        raise UnsafePathError(f"{what} {folder}: holds files this project did not write (no {MARKER} marker of "
                              f"{kind!r}); choose an empty folder, or allow replacing them explicitly")


def claim(folder: str | os.PathLike, kind: str) -> Path:
    """Create ``folder`` (checked by :func:`check_claim` before) and mark it as written by ``kind``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / MARKER
    if marker.is_symlink() or (marker.exists() and not marker.is_file()):
        remove_tree(marker, folder)
    if not marker.is_file():
        fd, tmp = tempfile.mkstemp(prefix=f".{MARKER}.", dir=folder)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"{kind}\nwritten by topicfm-sfm-pipeline; its next runs may replace what it wrote here\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, marker)
    return folder


WORK_NAME_BYTES = 64  # a work folder named after a dataset or scene keeps at most this much of its name
MAX_DATABASE_PATH_BYTES = 480  # SQLite's unix file layer takes paths of at most 512 bytes; room for its suffixes


def work_name(name: str) -> str:
    """The work folder's name for a dataset or scene ``name``: the name itself when it is short, else its
    first bytes (whole characters) and a hash of all of it, so that work paths stay short (a 255-byte
    folder name nested twice would reach SQLite's and the file system's limits)."""
    raw = name.encode("utf-8", "surrogateescape")
    if len(raw) <= WORK_NAME_BYTES:
        return name
    digest = hashlib.sha1(raw).hexdigest()[:12]
    head = raw[:WORK_NAME_BYTES - 13].decode("utf-8", "ignore").rstrip(". ")
    return f"{head}-{digest}"


def check_path_length(folder: str | os.PathLike) -> None:
    """UnsafePathError when the COLMAP database in the work folder ``folder`` would have a path longer than
    SQLite takes (MAX_DATABASE_PATH_BYTES, with the longest file name a stage writes there)."""
    longest = Path(folder).resolve() / ".database-per-image.db.XXXXXXXX.db-journal"
    size = len(str(longest).encode("utf-8", "surrogateescape"))
    if size > MAX_DATABASE_PATH_BYTES:
        raise UnsafePathError(f"{folder}: a work path of {size} bytes, above the {MAX_DATABASE_PATH_BYTES} bytes SQLite "
                              "takes for the database; use a shorter --work")
