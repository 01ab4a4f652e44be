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


def remove_tree(path: str | os.PathLike, root: str | os.PathLike, protect: Iterable[str | os.PathLike] = ()) -> None:
    """Delete the file or folder ``path``, which must lie strictly inside ``root`` and neither contain nor
    lie inside any ``protect`` folder; otherwise UnsafePathError and nothing is deleted. Symlinks
    are resolved first, so a link cannot redirect the deletion; a link itself is unlinked, never followed."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    # A link is removed itself (its target is left alone), so where the link lies is what is checked.
    target = path.parent.resolve() / path.name if path.is_symlink() else path.resolve()
    base = Path(root).resolve()
    if target == base or base not in target.parents:
        raise UnsafePathError(f"refusing to delete {path}: it is not inside {root}")
    for guarded in protect:
        g = Path(guarded).resolve()
        if g == target or g in target.parents or target in g.parents:
            raise UnsafePathError(f"refusing to delete {path}: it overlaps the input folder {guarded}")
    if path.is_symlink() or not path.is_dir():
        path.unlink()
    else:
        shutil.rmtree(path)
