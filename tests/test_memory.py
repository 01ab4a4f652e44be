"""Freed C-heap pages go back to the system (glibc's malloc_trim), measured in a fresh process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.infra.memory import release_freed_memory

SCRIPT = """
import sys
import numpy as np
from pipeline.infra.memory import release_freed_memory

def anon():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) << 10 for line in fh if line.startswith("RssAnon"))

base = anon()
blocks = [np.ones(128) for _ in range(200_000)]  # 1 KB each: small blocks of the C heap, not their own mappings
kept = blocks[::64]  # a few survivors scattered through the heap: it cannot shrink from its top
del blocks
held = anon()
assert release_freed_memory()
print(base, held, anon())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or not release_freed_memory(), reason="needs glibc's malloc_trim")
def test_freed_small_blocks_are_returned_to_the_system() -> None:
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    base, held, after = map(int, done.stdout.split())
    assert held - base > 150 << 20  # freed, yet still resident
    assert after - base < (held - base) / 3  # handed back
