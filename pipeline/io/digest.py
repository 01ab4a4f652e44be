"""Identities for cache keys: the SHA-1 of a file's bytes (images, checkpoints, pairs lists, hloc files), read
in blocks so a large file costs no memory, and a short stable hash of JSON-serialisable values."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def file_sha1(path: str | Path) -> str:
    """SHA-1 of a file's bytes (the identity of an image or a checkpoint in cache keys)."""
    digest = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def stage_key(*parts: Any) -> str:
    """A short stable hash of JSON-serialisable values (the key of a cached stage output)."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:10]
