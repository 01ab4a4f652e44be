"""Stage 1: choose which image pairs of a scene to match, and write them as a pairs file.

The pairs file has one ``name0 name1`` per line (hloc's format), names sorted within a pair and
pairs sorted, so it is deterministic. Strategies are combined by union (see ``configs/default.yaml``).
"""

from __future__ import annotations

import argparse
import itertools
import logging
from pathlib import Path

from pipeline.atomic import write_text_atomic

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """Every unordered pair of ``names``."""
    return [(a, b) for a, b in itertools.combinations(sorted(names), 2)]


def normalise_pairs(pairs: set[Pair] | list[Pair]) -> list[Pair]:
    """Sort names within each pair, drop self-pairs and duplicates, and sort the list."""
    return sorted({tuple(sorted(p)) for p in pairs if p[0] != p[1]})


def select_pairs(image_dir: Path, names: list[str], conf: dict) -> tuple[list[Pair], dict[str, int]]:
    """Apply the configured strategies to a scene; return the pairs and how many each strategy kept."""
    strategies = list(conf.get("strategies") or ["exhaustive"])
    if len(names) < int(conf.get("exhaustive_below", 0)) or "exhaustive" in strategies:
        pairs = exhaustive_pairs(names)
        return pairs, {"exhaustive": len(pairs)}
    unknown = [s for s in strategies if s != "exhaustive"]
    raise ValueError(f"pair strategies {unknown} are not available yet; use pairs.strategies=[exhaustive]")


def write_pairs(path: str | Path, pairs: list[Pair]) -> None:
    """Write a pairs file atomically."""
    write_text_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs))


def read_pairs(path: str | Path) -> list[Pair]:
    """Read a pairs file; a malformed line is an error naming the file and line."""
    pairs = []
    for lineno, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def cli(argv: list[str]) -> int:
    """``python -m pipeline pairs --images DIR --out pairs.txt [--config ...] [--set ...]``."""
    from pipeline.config import load_config
    from pipeline.images import list_images

    parser = argparse.ArgumentParser(prog="python -m pipeline pairs", description="Select image pairs of one scene.")
    parser.add_argument("--images", required=True, type=Path, help="folder of images")
    parser.add_argument("--out", required=True, type=Path, help="pairs file to write")
    parser.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    config = load_config(args.config, args.overrides)
    names = [p.name for p in list_images(args.images)]
    pairs, counts = select_pairs(args.images, names, config["pairs"])
    write_pairs(args.out, pairs)
    logger.info("%d images -> %d pairs (%s) written to %s", len(names), len(pairs), counts, args.out)
    return 0
