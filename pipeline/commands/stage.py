"""``python -m pipeline stage NAME --work SCENE_WORK``: one stage run on the files already in a scene's work folder.

The scene's work folder is what a run of ``reconstruct`` left (``WORK/<dataset>/<scene>/``, for IMC2025
``WORK/<dataset>/all/`` and ``component<k>/``): ``scene.json`` names its images, ``config.yaml`` the config
it ran with (the default here; ``--config`` and ``--set`` change it), and the outputs of the stages before
``NAME`` are read from there. The stage's output is written where the run writes it, with the same key and
the same bytes as in a full run; it is reused when it is done for its key already (``--force`` runs it
again). Stages that need the matcher build it from the config.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.config import load_config
from pipeline.infra.failures import InputError, terminate_on_sigterm
from pipeline.infra.invocation import program
from pipeline.infra.locks import run_lock
from pipeline.infra.runtime import seed_everything, set_colmap_log_level
from pipeline.matchers.provider import MatcherProvider
from pipeline.run.scene import run_stage
from pipeline.stages import BY_NAME, SCENE_FILE, STAGES, Context
from pipeline.stages.cache import invalidate

logger = logging.getLogger(__name__)


def cli(argv: list[str]) -> int:
    """Run the stage; print its status and output."""
    p = argparse.ArgumentParser(prog=f"{program()} stage", description=__doc__.split("\n\n")[0])
    p.add_argument("name", choices=STAGES, help="the stage to run")
    p.add_argument("--work", required=True, type=Path, help="a scene's work folder: WORK/<dataset>/<scene>")
    p.add_argument("--config", default=None, help="YAML config (default: the config.yaml the scene ran with)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set verification.threshold_px=0.75 (repeatable)")
    p.add_argument("--force", action="store_true", help="run it even when its output is done for its key")
    args = p.parse_args(argv)
    work = args.work
    if not (work / SCENE_FILE).is_file():
        raise InputError(f"--work {work}: no {SCENE_FILE} there; give a scene's work folder (WORK/<dataset>/<scene>) "
                         "that a reconstruct run has started")
    saved = work / "config.yaml"
    config = load_config(args.config if args.config else (saved if saved.is_file() else None), args.overrides)
    terminate_on_sigterm()
    seed_everything(int(config["run"]["seed"]))
    set_colmap_log_level(int(config["run"]["colmap_log_level"]))
    stage = BY_NAME[args.name]
    with run_lock(work):
        context = Context(config, MatcherProvider(config) if stage.matcher else None)
        if args.force:
            invalidate(work / stage.output, remove_output=not stage.resumable)
        status, info = run_stage(stage, config, work, context)
    shown = {k: v for k, v in info.items() if k not in ("key", "fingerprint")}
    print(f"{stage.name}: {status}: {work / stage.output}" + (f" {shown}" if shown else ""))
    return 0
