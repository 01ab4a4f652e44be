"""Paths built from untrusted input stay under their root, and nothing outside the work folder is deleted.

Dataset, scene and image names come from CSV files and folder listings. :func:`check_name` accepts
one path component (no separator, not ``.`` or ``..``, no NUL, at most 255 bytes); :func:`inside`
joins names to a root and checks that the result, symlinks resolved, lies under it;
:func:`remove_tree` is the one function that deletes folders, and it refuses anything that is not
strictly inside its root or that overlaps a protected folder (the input data).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path

MAX_NAME_BYTES = 255  # a path component on ext4, xfs, btrfs, tmpfs, overlayfs


class UnsafePathError(ValueError):
    """A name or path that would leave its root (or cannot be a file name); the message says where it came from."""


def check_name(name: str, what: str) -> str:
    """``name`` if it is usable as one path component, else UnsafePathError naming ``what`` (e.g. the
    file and line it came from) and the problem."""
    problem = None
    if name in ("", ".", ".."):
        problem = f"{name!r} is not a name"
    elif "/" in name or "\\" in name:
        problem = f"{name!r} contains a path separator"
    elif "\0" in name:
        problem = f"{name!r} contains a NUL character"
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
