"""IMC2022: one fundamental matrix per ``test.csv`` pair -> ``sample_id,fundamental_matrix`` (the ``fmatrix``
command, :mod:`pipeline.commands.fmatrix`).

Input layout (Kaggle IMC2022): ``DIR/test.csv`` with ``sample_id,batch_id,image_1_id,image_2_id`` and
images in ``DIR/test_images/<batch_id>/<image_id>.png``. Matches are cached per batch in
``WORK/<batch_id>/matches-*.h5`` (resumable); F is estimated with USAC_MAGSAC on the raw matches in
original-image pixels. A pair with fewer than 8 matches, or without a model, gets the zero matrix.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from pipeline.infra.failures import InputError
from pipeline.infra.paths import is_within
from pipeline.infra.runtime import seed_everything
from pipeline.io.atomic import write_csv_atomic
from pipeline.io.digest import stage_key
from pipeline.io.images import IMAGE_EXTENSIONS
from pipeline.io.matches_h5 import read_matches
from pipeline.layout import read_csv_rows
from pipeline.matchers.provider import MatcherProvider
from pipeline.sfm.geometry import estimate_fundamental
from pipeline.stages.matches import match_locally

logger = logging.getLogger(__name__)

TEST_COLUMNS = ("sample_id", "batch_id", "image_1_id", "image_2_id")


class FmatrixInputError(InputError):
    """test.csv or its images cannot be used; the message names the file."""


def read_test_csv(path: Path) -> list[dict[str, str]]:
    """Read IMC2022 ``test.csv``, checking its columns and that its batch and image ids are plain names (a
    LayoutError naming the file and line otherwise)."""
    if not path.is_file():
        raise FmatrixInputError(f"{path}: test.csv not found (IMC2022 layout: DIR/test.csv, DIR/test_images/<batch>/)")

    def check_header(columns: list[str]) -> None:
        missing = [c for c in TEST_COLUMNS if c not in columns]
        if missing:
            raise FmatrixInputError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(TEST_COLUMNS)}")

    names = {c: str for c in ("batch_id", "image_1_id", "image_2_id")}  # they become folder and file names
    return [dict(zip(TEST_COLUMNS, values)) for values in read_csv_rows(path, TEST_COLUMNS, "test.csv", check_header, names)]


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
        path = work / batch / f"matches-{matcher.name}-{stage_key(matcher.signature())}.h5"  # one per matcher
        match_locally(matcher, folder, pairs, path)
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
