"""``python -m pipeline pairs``: only the pair selection of one folder of images, into a pairs list."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.config import load_config
from pipeline.infra.invocation import program
from pipeline.infra.paths import check_output
from pipeline.io.images import list_images
from pipeline.io.pairs_file import write_pairs
from pipeline.pairing import select_pairs

logger = logging.getLogger(__name__)


def cli(argv: list[str]) -> int:
    """``python -m pipeline pairs --images DIR --out pairs.txt [--config ...] [--set ...]``."""
    parser = argparse.ArgumentParser(prog=f"{program()} pairs", description="Select image pairs of one scene.")
    parser.add_argument("--images", required=True, type=Path, help="folder of images")
    parser.add_argument("--out", required=True, type=Path, help="pairs file to write")
    parser.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    if not args.images.is_dir():
        parser.error(f"{args.images}: not a folder of images")
    # errors below: one line and the exit code (pipeline.cli.run_command)
    config = load_config(args.config, args.overrides)
    check_output(args.out, "--out", reads=[args.images])
    names = [p.name for p in list_images(args.images)]
    if len(names) < 2:
        parser.error(f"{args.images}: {len(names)} image(s); at least 2 are needed to make pairs")
    pairs, counts = select_pairs(args.images, names, config["pairs"], config["matcher"]["topicfm"])
    write_pairs(args.out, pairs)
    logger.info("wrote %s (%s)", args.out, ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return 0
