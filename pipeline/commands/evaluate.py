"""``python -m pipeline evaluate``: score a submission against labels with the IMC metrics
(:mod:`pipeline.metrics.evaluate`; IMC2022: :func:`pipeline.metrics.imc2022.score_submission`), print the
table and optionally write the scores as JSON."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from pipeline.infra.invocation import program
from pipeline.infra.paths import UnsafePathError, check_output
from pipeline.io.atomic import write_text_atomic
from pipeline.metrics.evaluate import METRICS, evaluate, format_table
from pipeline.metrics.imc2022 import score_submission
from pipeline.metrics.tables import TableError

LOG = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The ``evaluate`` command's argument parser."""
    parser = argparse.ArgumentParser(
        prog=f"{program()} evaluate",
        description="Score an IMC submission against ground-truth labels with the IMC2022, IMC2023, IMC2024 or "
                    "IMC2025 metric; prints a per-scene Markdown table and the means.",
        epilog="Images match per scene on their path without any leading train/ or test/, <dataset>/, <scene>/ "
               "and images/ components (IMC2025: per dataset, without train/ or test/ and <dataset>/).")
    parser.add_argument("--labels", required=True,
                        help="GT labels CSV (train_labels.csv layout, 2023/2024/2025); imc2022: the train folder "
                             "(<scene>/calibration.csv, scaling_factors.csv)")
    parser.add_argument("--thresholds", help="per-scene thresholds CSV (not for imc2022: its thresholds are fixed)")
    parser.add_argument("--submission", required=True, help="submission CSV")
    parser.add_argument("--metric", choices=("imc2022", *METRICS), default="imc2023", help="metric (default: imc2023)")
    parser.add_argument("--allow-missing", action="store_true",
                        help="score GT images missing from the submission as unregistered instead of failing, "
                             "with one warning per file (imc2023: every pair with them fails; imc2024/2025: not "
                             "registered; imc2025: label 'outliers')")
    parser.add_argument("--json", metavar="FILE", help="also write the scores as JSON")
    return parser


def cli(argv: list[str]) -> int:
    """Run the ``evaluate`` command; returns the exit status (2 on unusable input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.metric != "imc2022" and not args.thresholds:
        parser.error(f"--thresholds is needed for --metric {args.metric}")
    try:
        if args.metric == "imc2022":
            result = score_submission(args.labels, args.submission)
        else:
            result = evaluate(args.labels, args.thresholds, args.submission, args.metric, args.allow_missing)
    except TableError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.json:
        try:
            check_output(args.json, "--json", reads=[p for p in (args.labels, args.thresholds, args.submission) if p])
            write_text_atomic(args.json, json.dumps(result, indent=2) + "\n")
        except UnsafePathError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"error: {args.json}: cannot write the JSON scores ({exc.strerror or exc})", file=sys.stderr)
            return 2
        LOG.info("wrote %s", args.json)
    return 0
