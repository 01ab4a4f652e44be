"""The command lines: one module per ``python -m pipeline COMMAND``, each a ``cli(argv) -> int`` with its own
argparse parser (:data:`pipeline.cli.COMMANDS` lists them)."""
