"""``python -m pipeline fmatrix``: IMC2022, one fundamental matrix per ``test.csv`` pair
(:mod:`pipeline.run.fmatrix`)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.config import load_config
from pipeline.infra.failures import terminate_on_sigterm
from pipeline.infra.invocation import program
from pipeline.infra.locks import run_lock
from pipeline.infra.paths import check_output
from pipeline.run.fmatrix import run

logger = logging.getLogger(__name__)


def cli(argv: list[str]) -> int:
    """``python -m pipeline fmatrix --data DIR --out SUBMISSION.csv``."""
    p = argparse.ArgumentParser(prog=f"{program()} fmatrix", description="IMC2022: a fundamental matrix per test.csv pair.")
    p.add_argument("--data", required=True, type=Path, help="folder with test.csv and test_images/")
    p.add_argument("--out", required=True, type=Path, help="submission CSV to write")
    p.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    p.add_argument("--matcher", choices=["topicfm", "sift"], help="matcher (overrides matcher.name)")
    p.add_argument("--work", type=Path, default=Path("work/imc2022"), help="cache folder for matches")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    overrides = args.overrides + ([f"matcher.name={args.matcher}"] if args.matcher else [])
    terminate_on_sigterm()
    # Bad input, a busy folder, Ctrl-C and SIGTERM: one line and the exit code (pipeline.cli.run_command).
    config = load_config(args.config, overrides)
    check_output(args.out, "--out", reads=[args.data / "test.csv", args.data / "test_images"])
    check_output(args.work, "--work", reads=[args.data / "test_images"], folder=True)
    with run_lock(args.work, args.out):
        counts = run(args.data, args.out, config, args.work)
    logger.info("wrote %s: %d pairs, %d with F, %d zero", args.out, counts["pairs"], counts["with_F"], counts["zero_F"])
    return 0
