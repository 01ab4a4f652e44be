"""``python -m pipeline reconstruct``: options, the embedded default data, and the printed summary."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from pipeline.config import MATCHERS, load_config
from pipeline.infra import hardware
from pipeline.infra.failures import (
    EXIT_DEGRADED,
    EXIT_IO,
    EXIT_OK,
    fatal_io_error,
    terminate_on_sigterm,
)
from pipeline.infra.invocation import program
from pipeline.infra.locks import run_lock
from pipeline.run.budget import TimeBudget, budget_seconds
from pipeline.run.cost import unit_megapixels
from pipeline.run.results import STAGES
from pipeline.run.runner import plan_run, run
from pipeline.synth import make_scene

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The ``reconstruct`` command's options."""
    p = argparse.ArgumentParser(
        prog=f"{program()} reconstruct",
        description="Reconstruct a folder of photos, IMC2023 / IMC2024 scenes or IMC2025 datasets into COLMAP models, "
                    "and write an IMC submission. Example: python -m pipeline reconstruct photos/ --model-out model/",
    )
    p.add_argument("photos", nargs="?", type=Path, default=None,
                   help="a folder of images, or a competition root (train/, test/); the same as --data")
    p.add_argument("--data", type=Path, default=None,
                   help="competition root (train/, test/) or a folder of images; default: the embedded synthetic "
                        "scene, rendered on first use into WORK/synthetic-data")
    p.add_argument("--out", type=Path, default=None, help="submission CSV to write (default WORK/submission.csv)")
    p.add_argument("--model-out", type=Path, default=None, metavar="MODEL",
                   help="also write each scene's models here: sparse/<k> (COLMAP binary and text, largest first), "
                        "points.ply, view.png, view.html (turn it with the mouse) and summary.txt")
    p.add_argument("--dense-out", type=Path, default=None, metavar="DIR",
                   help="also hand each scene's largest model to dense reconstruction: undistorted images and the model "
                        "as COLMAP's patch_match_stereo and OpenMVS's InterfaceCOLMAP read them (docs/offline.md)")
    p.add_argument("--masks", default=None, metavar="DIR",
                   help="COLMAP-style masks: DIR/<image name>.png, black where nothing may be matched ({dataset} and "
                        "{scene} in DIR are each scene's); the same as --set masks.folder=DIR")
    p.add_argument("--model-overwrite", action="store_true",
                   help="let --model-out replace files in a folder this project did not write (refused otherwise)")
    p.add_argument("--config", default=None, help="YAML config (default configs/default.yaml)")
    p.add_argument("--matcher", choices=MATCHERS, help="matcher (overrides matcher.name)")
    p.add_argument("--work", type=Path, default=Path("work"), help="work folder for cached stage outputs (default ./work)")
    p.add_argument("--scenes", nargs="+", metavar="DATASET/SCENE", help="only these scenes")
    p.add_argument("--split", choices=["train", "test"], help="which split to use (default: test when a sample submission exists)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set verification.threshold_px=0.75 (repeatable)")
    p.add_argument("--stop-after", choices=STAGES, help="stop every scene after this stage (rerun to resume)")
    p.add_argument("--budget-hours", default=None, metavar="H",
                   help="a time budget for the whole run: each scene (IMC2025: dataset) gets its share of what is "
                        "left, with cheaper settings when it would overrun, and stops at its share's end")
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


def cli(argv: list[str]) -> int:
    """Run, print the per-scene summary (and scores on labelled data); the exit code follows
    :mod:`pipeline.infra.failures` (0 done, 3 some scenes degraded, 2 bad input, 1 I/O, 75 busy, 130 / 143 stopped)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.photos is not None and args.data is not None and args.photos != args.data:
        parser.error(f"two inputs given: {args.photos} and --data {args.data}; give one")
    out = args.out if args.out is not None else args.work / "submission.csv"
    overrides = list(args.overrides)
    if args.matcher:
        overrides.append(f"matcher.name={args.matcher}")
    if args.masks is not None:
        overrides.append(f"masks.folder={json.dumps(args.masks)}")  # JSON: a YAML string whatever the path holds
    terminate_on_sigterm()
    started = time.monotonic()
    # Bad input, a busy folder, Ctrl-C and SIGTERM: one line and the exit code (pipeline.cli.run_command).
    config = load_config(args.config, overrides)
    total = None if args.budget_hours is None else budget_seconds(args.budget_hours)
    if args.work.exists() and not args.work.is_dir():
        logger.error("--work %s: is a file, not a folder", args.work)
        return EXIT_IO
    try:
        with run_lock(args.work):  # run() takes the submission's lock once --out is checked
            given = args.photos if args.photos is not None else args.data
            data = given if given is not None else default_data(args.work)
            budget = None
            if total is not None:
                plan = plan_run(data, args.work, args.split, args.scenes)
                budget = TimeBudget(total - (time.monotonic() - started), {u.key: len(u.names) for u in plan.units},
                                    megapixels=unit_megapixels(plan.units),
                                    device="cuda" if hardware.cuda_count() else "cpu")
            summary = run(data, out, config, args.work, args.scenes, args.split, args.stop_after,
                          fresh=args.fresh, budget=budget, model_out=args.model_out, model_overwrite=args.model_overwrite,
                          dense_out=args.dense_out)
    except OSError as exc:
        message = fatal_io_error(exc)
        if message is None:
            raise
        logger.error("%s; stopped (finished scenes are in %s, cached stages in %s)", message, out, args.work)
        return EXIT_IO
    print(summary.report())
    models = summary.models
    for key, stats in models.items():
        print("\n".join([f"{key}: models in {args.model_out if len(models) == 1 else args.model_out / key}",
                          *(f"  {s.line()}" for s in stats)] if stats else [f"{key}: no model"]))
    degraded = [] if args.stop_after else summary.degraded()
    for line in degraded:
        logger.error("degraded: %s", line)
    if degraded:
        logger.error("the submission %s has every row, but %d scene(s) above are not this run's reconstruction "
                     "(exit %d)", out, len(degraded), EXIT_DEGRADED)
        return EXIT_DEGRADED
    return EXIT_OK
