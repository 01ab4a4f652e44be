"""Finding TopicFM weights under input folders (Kaggle datasets and Kaggle Models mounts) by a rule
that is printed with the choice.

Candidates: files ending in ``.ckpt``, ``.safetensors``, ``.pt`` or ``.pth`` whose name, or a folder
on whose path, mentions ``topicfm`` (a Kaggle Models mount is
``/kaggle/input/<model>/pytorch/<variation>/<version>/<file>``, where the file may have any name).
Each candidate's variant is read from its path (``plus`` / ``fast``; unknown when neither appears).
The choice, in this order of preference (:data:`RULE`):

1. the wanted variant, then a candidate of unknown variant, then the other variant;
2. the highest Kaggle Models version (the last all-digit folder on the path);
3. the released file names (``topicfm_fast``, ``topicfm_plus``, any suffix) before other names;
4. ``.ckpt`` before ``.safetensors`` before ``.pt`` / ``.pth``;
5. the shortest path, then alphabetical order.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

SUFFIXES = (".ckpt", ".safetensors", ".pt", ".pth")
RELEASED = ("topicfm_fast", "topicfm_plus")  # the released files' names, whatever their format
MAX_DEPTH = 8  # folders below each root searched (a Models mount is 4 deep)
RULE = ("wanted variant first (then unknown, then the other), highest Kaggle Models version, released file "
        "name, .ckpt > .safetensors > .pt/.pth, shortest path")


@dataclass(frozen=True)
class Candidate:
    """One weights file found, with what the rule reads from its path."""

    path: Path
    variant: str | None  # "fast", "plus" or None (the path does not say)
    version: int  # the last all-digit folder on the path (a Kaggle Models version), -1 when there is none


@dataclass
class Discovery:
    """The weights chosen (None: none found), the variant to load them as, and every candidate seen."""

    path: Path | None
    variant: str | None
    candidates: list[Candidate] = field(default_factory=list)

    def describe(self) -> str:
        """One line for the log and the notebook: the choice, how many candidates, the rule."""
        if self.path is None:
            return "TopicFM weights: none found (the run falls back to SIFT)"
        others = len(self.candidates) - 1
        return (f"TopicFM weights: {self.path} (TopicFM-{self.variant or '?'})"
                + (f"; chosen among {len(self.candidates)} candidates by: {RULE}" if others else ""))


def _variant(path: Path) -> str | None:
    text = str(path).lower()
    plus, fast = bool(re.search(r"plus|\+", text)), "fast" in text
    return "plus" if plus and not fast else "fast" if fast and not plus else None


def _version(path: Path) -> int:
    digits = [int(part) for part in path.parent.parts if part.isdigit()]
    return digits[-1] if digits else -1


def candidates(roots: list[str | os.PathLike]) -> list[Candidate]:
    """Every weights file under ``roots`` (see the module docstring), each once, symlinks not followed."""
    found: dict[Path, Candidate] = {}
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            continue
        base_depth = len(root.parts)
        for folder, subdirs, files in os.walk(root):
            here = Path(folder)
            if len(here.parts) - base_depth >= MAX_DEPTH:
                subdirs[:] = []
            for name in files:
                path = here / name
                below = path.relative_to(root)  # only what lies under the root names the model
                if path.suffix.lower() in SUFFIXES and "topicfm" in str(below).lower():
                    found.setdefault(path.resolve(), Candidate(path, _variant(below), _version(below)))
    return list(found.values())


def choose(found: list[Candidate], variant: str) -> Discovery:
    """The candidate the rule prefers for the wanted ``variant`` (see the module docstring)."""
    if not found:
        return Discovery(None, None, [])

    def rank(c: Candidate) -> tuple:
        fit = 0 if c.variant == variant else 1 if c.variant is None else 2
        return (fit, -c.version, c.path.stem.lower() not in RELEASED, SUFFIXES.index(c.path.suffix.lower()),
                len(str(c.path)), str(c.path))

    ordered = sorted(found, key=rank)
    best = ordered[0]
    return Discovery(best.path, best.variant or variant, ordered)


def discover(roots: list[str | os.PathLike], variant: str = "fast") -> Discovery:
    """Find and choose TopicFM weights under ``roots`` for the wanted ``variant``."""
    return choose(candidates(roots), variant)
