"""Command-line dispatcher: ``python -m pipeline <command> [options]``.

Each command lives in its own module, which exposes ``cli(argv) -> int`` with its own
argparse parser, so ``python -m pipeline <command> --help`` documents it.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import os
import sys
from collections.abc import Callable

from pipeline.infra.invocation import OPENCV_HINT, program

COMMANDS: dict[str, tuple[str, str]] = {
    "reconstruct": ("pipeline.commands.reconstruct", "IMC data or a folder of images -> COLMAP models and an IMC submission"),
    "stage": ("pipeline.commands.stage", "run one stage on the files already in a scene's work folder"),
    "fmatrix": ("pipeline.commands.fmatrix", "IMC2022: one fundamental matrix per test.csv pair"),
    "synth": ("pipeline.commands.synth", "render a synthetic scene with exact ground truth in IMC2023 layout"),
    "evaluate": ("pipeline.commands.evaluate", "score a submission with the IMC2023 / IMC2024 / IMC2025 metrics"),
    "pairs": ("pipeline.commands.pairs", "select image pairs for one folder of images (exhaustive / retrieval / ...)"),
    "localize": ("pipeline.commands.localize", "poses of new images in a model written by reconstruct --model-out"),
    "triangulate": ("pipeline.commands.triangulate", "a model from known poses: points triangulated, the poses kept"),
    "export": ("pipeline.commands.export", "a scene's keypoints and matches as hloc's features.h5 / matches.h5 / pairs.txt"),
}


def setup_logging(level: int = logging.INFO) -> None:
    """Configure root logging once, in a compact format that plays well with tqdm."""
    root = logging.getLogger()
    if root.handlers:
        return
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def usage() -> str:
    """Return the top-level help text listing every command."""
    width = max(len(c) for c in COMMANDS)
    prog = program()
    lines = [f"usage: {prog} <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", f"Run '{prog} <command> --help' for a command's options."]
    return "\n".join(lines)


def run_command(command: Callable[[list[str]], int | None], argv: list[str]) -> int:
    """Run one command's ``cli(argv)`` so that whatever goes wrong is one line and an exit code
    (:mod:`pipeline.infra.failures`): bad input 2, an I/O error 1, a busy folder 75, Ctrl-C 130, SIGTERM 143, and
    anything else (a bug) 70, its traceback shown with ``PIPELINE_DEBUG=1``."""
    from pipeline.infra.failures import (  # after logging is set up: these import nothing heavy
        EXIT_INPUT,
        EXIT_INTERNAL,
        EXIT_INTERRUPTED,
        EXIT_IO,
        EXIT_LOCKED,
        EXIT_TERMINATED,
        InputError,
        Interrupted,
        Terminated,
        fatal_io_error,
    )
    from pipeline.infra.locks import RunLockedError

    log = logging.getLogger("pipeline")
    try:
        return int(command(argv) or 0)
    except InputError as exc:
        log.error("%s", exc)
        return EXIT_INPUT
    except RunLockedError as exc:
        log.error("%s", exc)
        return EXIT_LOCKED
    except Interrupted as exc:
        log.error("%s", exc)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        log.error("%s; rerun the same command to resume", "terminated (SIGTERM)" if isinstance(exc, Terminated)
                  else "interrupted")
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        log.error("%s", fatal_io_error(exc) or f"{where}{exc.strerror or exc}")
        return EXIT_IO
    except MemoryError:
        log.error("out of memory")
        return EXIT_IO
    except Exception as exc:  # a bug: still one line, unless asked for the traceback
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        log.error("internal error: %s: %s (set PIPELINE_DEBUG=1 to see where)", type(exc).__name__, str(exc)[:500])
        return EXIT_INTERNAL


def main(argv: list[str] | None = None) -> int:
    """Dispatch to the command module named by the first argument."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    setup_logging()
    if importlib.util.find_spec("cv2") is None:  # every command reads images or geometry with OpenCV
        logging.getLogger("pipeline").error("%s %s: %s", program(), name, OPENCV_HINT)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return run_command(module.cli, rest)
