"""Command-line dispatcher: ``python -m pipeline <command> [options]``.

Each command lives in its own module, which exposes ``cli(argv) -> int`` with its own
argparse parser, so ``python -m pipeline <command> --help`` documents it.
"""

from __future__ import annotations

import importlib
import logging
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "reconstruct": ("pipeline.reconstruct_cli", "IMC data or a folder of images -> COLMAP models and an IMC submission"),
    "fmatrix": ("pipeline.fmatrix", "IMC2022: one fundamental matrix per test.csv pair"),
    "synth": ("pipeline.synth", "render a synthetic scene with exact ground truth in IMC2023 layout"),
    "evaluate": ("pipeline.evaluate", "score a submission with the IMC2023 / IMC2024 / IMC2025 metrics"),
    "pairs": ("pipeline.pairs", "select image pairs for one folder of images (exhaustive / retrieval / ...)"),
    "export": ("pipeline.export", "a scene's keypoints and matches as hloc's features.h5 / matches.h5 / pairs.txt"),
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
    lines = ["usage: python -m pipeline <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'python -m pipeline <command> --help' for a command's options."]
    return "\n".join(lines)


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
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.cli(rest) or 0)
