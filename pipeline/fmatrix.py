"""IMC2022: one fundamental matrix per ``test.csv`` pair -> ``sample_id,fundamental_matrix``.

Input layout (Kaggle IMC2022): ``DIR/test.csv`` with ``sample_id,batch_id,image_1_id,image_2_id`` and
images in ``DIR/test_images/<batch_id>/<image_id>.png``. Matches are cached per batch in
``WORK/<batch_id>/matches-*.h5`` (resumable); F is estimated with USAC_MAGSAC on the raw matches in
original-image pixels. A pair with fewer than 8 matches, or without a model, gets the zero matrix.
"""

from __future__ import annotations

import argparse
import csv
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from pipeline import match_pairs
from pipeline.atomic import write_csv_atomic
from pipeline.config import load_config
from pipeline.failures import InputError, terminate_on_sigterm
from pipeline.geometry import estimate_fundamental
from pipeline.images import IMAGE_EXTENSIONS
from pipeline.io.limits import MAX_TABLE_BYTES, InputTooLargeError, open_text
from pipeline.io.matches_h5 import read_matches
from pipeline.locks import run_lock
from pipeline.matchers.provider import MatcherProvider
from pipeline.paths import UnsafePathError, check_name, check_output, is_within
from pipeline.runtime import seed_everything

logger = logging.getLogger(__name__)

TEST_COLUMNS = ("sample_id", "batch_id", "image_1_id", "image_2_id")


class FmatrixInputError(InputError):
    """test.csv or its images cannot be used; the message names the file."""


def read_test_csv(path: Path) -> list[dict[str, str]]:
    """Read IMC2022 ``test.csv``, checking its columns."""
    if not path.is_file():
        raise FmatrixInputError(f"{path}: test.csv not found (IMC2022 layout: DIR/test.csv, DIR/test_images/<batch>/)")
    try:
        with open_text(path, MAX_TABLE_BYTES, "test.csv") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in TEST_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise FmatrixInputError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(TEST_COLUMNS)}")
            rows = []
            for row in reader:
                lineno = reader.line_num
                if any(not (row.get(c) or "").strip() for c in TEST_COLUMNS):
                    raise FmatrixInputError(f"{path}, line {lineno}: empty or missing value in {','.join(TEST_COLUMNS)}")
                for c in ("batch_id", "image_1_id", "image_2_id"):  # they become folder and file names
                    check_name(row[c].strip(), f"{path}, line {lineno}: {c}")
                rows.append({c: row[c].strip() for c in TEST_COLUMNS})
            return rows
    except UnsafePathError as exc:
        raise FmatrixInputError(f"{exc}; such a row would read or write outside the data and work folders") from None
    except InputTooLargeError as exc:
        raise FmatrixInputError(str(exc)) from None
    except UnicodeDecodeError:
        raise FmatrixInputError(f"{path}: not a UTF-8 text CSV") from None
    except csv.Error as exc:
        raise FmatrixInputError(f"{path}: malformed CSV: {exc}") from None


def _image_name(folder: Path, image_id: str) -> str:
    for ext in (".png", *IMAGE_EXTENSIONS):
        if (folder / f"{image_id}{ext}").is_file():
            return f"{image_id}{ext}"
    return f"{image_id}.png"  # missing: the matcher stage reports it and the pair gets a zero F


def format_fmatrix(F: np.ndarray) -> str:
    """Nine row-major values separated by single spaces, as the IMC2022 metric parses them."""
    return " ".join(f"{v:.8e}" for v in np.asarray(F, dtype=np.float64).reshape(-1))


def run(data: Path, out: Path, config: dict, work: Path) -> dict[str, int]:
    """Match every test.csv pair and write the submission; return counts (pairs, with F, zero F)."""
    rows = read_test_csv(data / "test.csv")
    if is_within(out, data):
        raise FmatrixInputError(f"--out {out} is inside the input folder {data}, which is only read; write it elsewhere")
    seed_everything(int(config["run"]["seed"]))
    matchers = MatcherProvider(config)
    matcher = matchers.get()
    conf = config["fmatrix"]
    by_batch: dict[str, list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        by_batch[row["batch_id"]].append(row)
    results: dict[str, np.ndarray] = {}
    for batch in sorted(by_batch):
        folder = data / "test_images" / batch
        named = [(r["sample_id"], _image_name(folder, r["image_1_id"]), _image_name(folder, r["image_2_id"])) for r in by_batch[batch]]
        pairs = sorted({(a, b) for _, a, b in named})
        path = work / batch / match_pairs.output_name(matcher)
        match_pairs.run(matcher, folder, pairs, path)
        matches = read_matches(path, pairs)
        for sample_id, a, b in named:
            m = matches[(a, b)]
            F, _ = estimate_fundamental(m["keypoints0"], m["keypoints1"], conf["threshold_px"], conf["confidence"],
                                        conf["max_iters"], int(config["run"]["seed"]))
            results[sample_id] = F if F is not None else np.zeros((3, 3))
    write_csv_atomic(out, ["sample_id", "fundamental_matrix"],
                     ([row["sample_id"], format_fmatrix(results[row["sample_id"]])] for row in rows))
    zero = sum(1 for F in results.values() if not np.any(F))
    if matchers.fallback:
        logger.warning("NOTE: %s", matchers.fallback)
    return {"pairs": len(rows), "with_F": len(rows) - zero, "zero_F": zero}


def cli(argv: list[str]) -> int:
    """``python -m pipeline fmatrix --data DIR --out SUBMISSION.csv``."""
    p = argparse.ArgumentParser(prog="python -m pipeline fmatrix", description="IMC2022: a fundamental matrix per test.csv pair.")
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
