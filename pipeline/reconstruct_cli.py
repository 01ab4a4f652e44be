"""``python -m pipeline reconstruct``: options, the embedded default data, and the printed summary."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.config import MATCHERS, ConfigError, load_config
from pipeline.evaluate import evaluate
from pipeline.failures import (
    EXIT_DEGRADED,
    EXIT_INPUT,
    EXIT_INTERRUPTED,
    EXIT_IO,
    EXIT_LOCKED,
    EXIT_OK,
    EXIT_TERMINATED,
    Interrupted,
    Terminated,
    fatal_io_error,
    terminate_on_sigterm,
)
from pipeline.imc2025.run import Imc2025Summary, report, run_imc2025
from pipeline.layout import LayoutError, imc2025_split
from pipeline.locks import RunLockedError, run_lock
from pipeline.matchers.provider import WeightsError
from pipeline.paths import UnsafePathError
from pipeline.reconstruct import run
from pipeline.summary import STAGES, RunSummary
from pipeline.synth import make_scene

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The ``reconstruct`` command's options."""
    p = argparse.ArgumentParser(
        prog="python -m pipeline reconstruct",
        description="Reconstruct IMC2023/IMC2024 scenes or a folder of images and write an IMC submission.",
    )
    p.add_argument("--data", type=Path, default=None,
                   help="competition root (train/, test/) or a folder of images; default: the embedded synthetic "
                        "scene, rendered on first use into WORK/synthetic-data")
    p.add_argument("--out", required=True, type=Path, help="submission CSV to write")
    p.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    p.add_argument("--matcher", choices=MATCHERS, help="matcher (overrides matcher.name)")
    p.add_argument("--work", type=Path, default=Path("work"), help="work folder for cached stage outputs (default ./work)")
    p.add_argument("--scenes", nargs="+", metavar="DATASET/SCENE", help="only these scenes")
    p.add_argument("--split", choices=["train", "test"], help="which split to use (default: test when a sample submission exists)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set verification.threshold_px=0.75 (repeatable)")
    p.add_argument("--stop-after", choices=STAGES, help="stop every scene after this stage (rerun to resume)")
    p.add_argument("--fresh", action="store_true",
                   help="start over: recompute every stage of each scene (an existing --out keeps its rows until "
                        "their scene is redone)")
    return p


def default_data(work: Path) -> Path:
    """The embedded default input: a 12-image synthetic scene with exact ground truth, rendered once."""
    root = work / "synthetic-data"
    if not (root / "train" / "train_labels.csv").exists():
        logger.info("no --data given: rendering the embedded synthetic scene into %s", root)
        make_scene(root, n_images=12, seed=0)
    return root


def score_against_labels(data: Path, split: str | None, submission: Path) -> dict[str, dict] | None:
    """IMC2023 and IMC2024 scores of a train-split submission when its labels are present, else None."""
    folder = data / "train"
    labels, thresholds = folder / "train_labels.csv", folder / "train_thresholds.csv"
    if split == "test" or not labels.is_file() or not thresholds.is_file():
        return None
    return {m: evaluate(labels, thresholds, submission, metric=m, allow_missing=True) for m in ("imc2023", "imc2024")}


def cli(argv: list[str]) -> int:
    """Run, print the per-scene summary (and scores on labelled data); the exit code follows
    :mod:`pipeline.failures` (0 done, 3 some scenes degraded, 2 bad input, 1 I/O, 75 busy, 130 / 143 stopped)."""
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.matcher:
        overrides.append(f"matcher.name={args.matcher}")
    terminate_on_sigterm()
    try:
        config = load_config(args.config, overrides)
        if args.work.exists() and not args.work.is_dir():
            logger.error("--work %s: is a file, not a folder", args.work)
            return EXIT_IO
        with run_lock(args.work):  # run() takes the submission's lock once --out is checked
            data = args.data if args.data is not None else default_data(args.work)
            if imc2025_split(data, args.split):
                summary: RunSummary | Imc2025Summary = run_imc2025(data, args.out, config, args.work, args.scenes,
                                                                  args.split, args.stop_after, fresh=args.fresh)
            else:
                summary = run(data, args.out, config, args.work, args.scenes, args.split, args.stop_after,
                              fresh=args.fresh)
    except (ConfigError, LayoutError, WeightsError, UnsafePathError) as exc:
        logger.error("%s", exc)
        return EXIT_INPUT
    except RunLockedError as exc:
        logger.error("%s", exc)
        return EXIT_LOCKED
    except Interrupted as exc:
        logger.error("%s", exc)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        logger.error("%s; rerun the same command to resume",
                     "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted")
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    except OSError as exc:
        message = fatal_io_error(exc)
        if message is None:
            raise
        logger.error("%s; stopped (finished scenes are in %s, cached stages in %s)", message, args.out, args.work)
        return EXIT_IO
    if isinstance(summary, Imc2025Summary):
        print(report(summary, data))
    else:
        print(summary.table())
        if summary.matcher_fallback:
            print(f"\nNOTE: {summary.matcher_fallback}")
        if args.stop_after is None:
            try:
                scores = score_against_labels(data, summary.split, args.out)
            except ValueError as exc:  # labels that do not fit the data: report, but the run itself succeeded
                logger.warning("could not score against the train labels: %s", exc)
                scores = None
            if scores:
                ran = {s.key for s in summary.scenes}
                print("\n| scene | mAA imc2023 | mAA imc2024 |\n|---|---:|---:|")
                for key in sorted(ran & set(scores["imc2023"]["scenes"])):
                    print(f"| {key} | {scores['imc2023']['scenes'][key]:.4f} | {scores['imc2024']['scenes'][key]:.4f} |")
        print(f"\nsubmission: {summary.submission} ({summary.total_time:.1f}s)")
    degraded = [] if args.stop_after else summary.degraded()
    for line in degraded:
        logger.error("degraded: %s", line)
    if degraded:
        logger.error("the submission %s has every row, but %d scene(s) above are not this run's reconstruction "
                     "(exit %d)", args.out, len(degraded), EXIT_DEGRADED)
        return EXIT_DEGRADED
    return EXIT_OK
