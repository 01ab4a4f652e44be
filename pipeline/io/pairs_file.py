"""``pairs.txt``: the image pairs of a scene, one ``name0 name1`` per line (hloc's format).

Names are percent-encoded (RFC 3986, ``/`` kept), so a name with spaces, ``%``, ``#`` or non-ASCII
characters survives the space-separated format; plain names (letters, digits, ``_.-~/``) are written
as they are, so files of ordinary names read the same as hloc's. Names are sorted within a pair and
the pairs are sorted, so the file is deterministic.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from urllib.parse import quote, unquote

from pipeline.infra.failures import shorten
from pipeline.io.atomic import write_text_atomic
from pipeline.io.limits import MAX_LIST_BYTES, read_text

Pair = tuple[str, str]
MAX_NAME_CHARS = 4096  # an image name (a path, for hloc's lists) longer than this names no file (PATH_MAX)


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """Every unordered pair of ``names``, sorted."""
    return [(a, b) for a, b in itertools.combinations(sorted(names), 2)]


def normalise_pairs(pairs: set[Pair] | list[Pair]) -> list[Pair]:
    """Sort names within each pair, drop self-pairs and duplicates, and sort the list."""
    return sorted({tuple(sorted(p)) for p in pairs if p[0] != p[1]})


def encode_name(name: str) -> str:
    """A name as written in a pairs file (percent-encoded; ordinary names unchanged)."""
    return quote(name, safe="/")


def write_pairs(path: str | Path, pairs: list[Pair]) -> None:
    """Write a pairs file atomically."""
    write_text_atomic(path, "".join(f"{encode_name(a)} {encode_name(b)}\n" for a, b in pairs))


def read_pairs(path: str | Path) -> list[Pair]:
    """Read a pairs file (at most MAX_LIST_BYTES, a regular file); a malformed line is a ValueError naming the
    file and line (a line with a name over MAX_NAME_CHARS characters is malformed)."""
    pairs = []
    for lineno, line in enumerate(read_text(path, MAX_LIST_BYTES, "pairs list").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'name0 name1' (names percent-encoded), got {shorten(repr(line))}")
        if max(len(p) for p in parts) > MAX_NAME_CHARS:
            raise ValueError(f"{path}:{lineno}: a name of {max(len(p) for p in parts)} characters (at most "
                             f"{MAX_NAME_CHARS}): {shorten(repr(line))}")
        pairs.append((unquote(parts[0]), unquote(parts[1])))
    return pairs
