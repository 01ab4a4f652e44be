"""``python -m pipeline export hloc``: a scene's keypoints and matches in hloc's files
(:mod:`pipeline.outputs.hloc_export`)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.infra.invocation import program
from pipeline.outputs.hloc_export import export_hloc

logger = logging.getLogger(__name__)


def cli(argv: list[str]) -> int:
    """``python -m pipeline export hloc --work SCENE_WORK --out DIR [--verified]``."""
    p = argparse.ArgumentParser(prog=f"{program()} export",
                                description="A scene's keypoints and matches as hloc's features.h5 / matches.h5 / pairs.txt.")
    p.add_argument("format", choices=["hloc"], help="the file layout to write")
    p.add_argument("--work", required=True, type=Path, help="a scene's work folder: WORK/<dataset>/<scene>")
    p.add_argument("--out", required=True, type=Path, help="folder to write features.h5, matches.h5, pairs.txt into")
    p.add_argument("--verified", action="store_true", help="only the verified (MAGSAC) inliers of each pair")
    args = p.parse_args(argv)
    export_hloc(args.work, args.out, args.verified)  # errors: one line and the exit code (pipeline.cli.run_command)
    return 0
