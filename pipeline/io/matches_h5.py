"""``matches.h5``: the raw matches of the matches stage, one group per pair.

``/<name0>/<name1>`` holds ``keypoints0``, ``keypoints1`` (float32 (N, 2), original-image pixels,
pixel centres at integer coordinates) and ``confidence`` (float32 (N,)). A pair group counts only
when its attribute ``complete`` is set and its attribute ``images`` equals the identity of its two
images (so a changed image invalidates exactly its pairs). The file attribute ``signature`` is the
matcher's settings; a file made with other settings is never extended. The attribute ``facts`` (JSON)
holds what the stages after matching need to know of the matcher, so that they read it from this
file and never ask a matcher: ``shares_keypoints`` (its detections serve every pair: merged exactly,
without a grid) and ``max_size`` (the longest side it matched images at, null: as stored).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
from pathlib import Path

import h5py
import numpy as np

from pipeline.io.h5 import read_h5
from pipeline.io.pairs_file import Pair

logger = logging.getLogger(__name__)

MATCH_KEYS = ("keypoints0", "keypoints1", "confidence")
SPACE_MARGIN = 1 << 20  # bytes kept free for HDF5's own metadata



def signature_text(signature: dict) -> str:
    """The matches file's ``signature`` attribute for a matcher signature (local and Ray runs write the same)."""
    return json.dumps(signature, sort_keys=True, default=str)

def match_identities(identities: dict[str, str], rotations: dict[str, int]) -> dict[str, str]:
    """Image name -> what its matches depend on: its content identity, and the turn it is matched upright
    from (``<sha1>@<degrees>``; an image stored upright keeps its identity)."""
    return {n: f"{i}@{rotations[n]}" if rotations.get(n) else i for n, i in identities.items()}


def pair_identity(identities: dict[str, str] | None, a: str, b: str) -> str | None:
    """The identity mark of one pair: its two images' content identities (None: not checked)."""
    return None if identities is None else f"{identities.get(a)}|{identities.get(b)}"


def empty_matches() -> dict[str, np.ndarray]:
    """The matches of a pair with none."""
    return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
            "confidence": np.zeros(0, np.float32)}


def pair_done(fh: h5py.File, a: str, b: str, identity: str | None = None) -> bool:
    """True when the pair group was completely written (for these image identities, when given)."""
    if a not in fh or b not in fh[a]:
        return False
    attrs = fh[a][b].attrs
    return bool(attrs.get("complete", False)) and (identity is None or attrs.get("images") == identity)


class MatchesWriter:
    """The single writer of a matches file: resumes its ``.partial`` sibling pair by pair.

    Opening moves a finished file with the same ``signature`` back to ``.partial`` (so new pairs
    extend it); a partial file from other settings, or an unreadable one, is started again.
    ``close`` renames the partial file into place.
    """

    def __init__(self, path: Path, signature: str, facts: dict | None = None) -> None:
        self.facts = json.dumps(facts or {}, sort_keys=True)
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for planted in (self.path, self.partial):  # HDF5 would write through a link: a link here is removed
            if planted.is_symlink() or (planted.exists() and not planted.is_file()):
                logger.warning("%s is not a file this project wrote (a link, a folder or a device): removed", planted)
                if planted.is_dir() and not planted.is_symlink():
                    shutil.rmtree(planted)
                else:
                    planted.unlink()  # a link itself, never what it names
        if self.path.exists():
            if _signature_of(self.path) == signature:
                os.replace(self.path, self.partial)
            else:
                self.path.unlink()
        self.fh = self._open(signature)

    def _open(self, signature: str) -> h5py.File:
        if self.partial.exists():
            if _signature_of(self.partial) == signature:
                return h5py.File(self.partial, "a")
            logger.info("%s was made with other settings or is unreadable; starting it again", self.partial)
            self.partial.unlink()
        fh = h5py.File(self.partial, "w")
        fh.attrs["signature"] = signature
        fh.attrs["facts"] = self.facts
        return fh

    def done(self, a: str, b: str, identity: str | None = None) -> bool:
        """True when pair (a, b) is already in the file for these image identities."""
        return pair_done(self.fh, a, b, identity)

    def todo(self, pairs: list[Pair], identities: dict[str, str] | None, counts: dict[str, int]) -> list[Pair]:
        """The pairs still to match (not in the file for these image identities); counts the others as resumed."""
        left = [(a, b) for a, b in pairs if not self.done(a, b, pair_identity(identities, a, b))]
        counts["resumed"] = len(pairs) - len(left)
        if counts["resumed"] and left:
            logger.info("resuming: %d of %d pairs already matched", counts["resumed"], len(pairs))
        return left

    def write(self, a: str, b: str, matches: dict[str, np.ndarray], identity: str | None = None) -> None:
        """Write one pair's matches and flush, so an interruption loses at most this pair.

        HDF5 reports a full disk only while closing objects, where h5py cannot raise; so the free
        space is checked first and a lack of it raised as a plain ``OSError`` (ENOSPC).
        """
        needed = sum(np.asarray(matches[k]).nbytes for k in MATCH_KEYS) * 2 + SPACE_MARGIN
        if shutil.disk_usage(self.partial.parent).free < needed:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.partial))
        group = self.fh.require_group(a)
        if b in group:
            del group[b]
        g = group.create_group(b)
        for key in MATCH_KEYS:
            g.create_dataset(key, data=np.asarray(matches[key], dtype=np.float32))
        if identity is not None:
            g.attrs["images"] = identity
        g.attrs["complete"] = True
        self.fh.flush()

    def close(self, finished: bool = True) -> None:
        """Close the file; when ``finished``, rename the partial file into place."""
        if self.fh.id.valid:
            try:
                self.fh.close()
            except (OSError, RuntimeError):  # a failed flush: the next run finds the file unreadable and restarts it
                if not finished:
                    return
                raise
        if finished:
            os.replace(self.partial, self.path)


def _signature_of(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as fh:
            sig = fh.attrs.get("signature")
            return sig if isinstance(sig, str) else None
    except OSError:
        return None


def read_signature(path: Path) -> dict:
    """The ``signature`` attribute of a matches file: the settings of the matcher that wrote it."""
    with read_h5(path) as fh:
        value = json.loads(str(fh.attrs.get("signature", "{}")))
    return value if isinstance(value, dict) else {}


def read_facts(path: Path) -> dict:
    """The ``facts`` attribute of a matches file (see the module docstring)."""
    with read_h5(path) as fh:
        return json.loads(str(fh.attrs.get("facts", "{}")))


def read_matches(path: Path, pairs: list[Pair], identities: dict[str, str] | None = None) -> dict[Pair, dict[str, np.ndarray]]:
    """Read the matches of ``pairs`` (empty arrays for a pair that is absent, or that was matched from
    other image contents when ``identities`` are given), opening the file once."""
    out = {}
    with read_h5(path) as fh:
        for a, b in pairs:
            if pair_done(fh, a, b, pair_identity(identities, a, b)):
                g = fh[a][b]
                out[(a, b)] = {k: g[k][()] for k in MATCH_KEYS}
            else:
                out[(a, b)] = empty_matches()
    return out
