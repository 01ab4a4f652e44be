"""The Kaggle notebook under a time budget that runs out, on real images laid out as an IMC2025 competition.

Builds ``WORK/kaggle/input/image-matching-challenge-2025/`` from ``../shared``: two flat datasets,
``real_a`` (Strecha fountain-P11 and herzjesu-P8, 3072x2048, with the ScanNet pair images as distractors)
and ``real_b`` (Middlebury templeSparseRing, 640x480, with the homography pair images as distractors),
``sample_submission.csv``, ``train_labels.csv`` and ``train_thresholds.csv`` at the root, as Kaggle puts
them (file names hashed: they reveal nothing). The input folder is made read-only. Then the notebook
(``notebooks/kaggle_submission.ipynb``, executed with nbclient as Kaggle runs it) with ``--budget-hours``
and ``--matcher``, and reports: the notebook's wall time against the budget, whether every row is there,
the IMC2025 score of the submission, the size of the executed notebook and its number of output chunks,
and whether COLMAP's log lines or ANSI escapes reached it.

    python bench/bench_budget.py --budget-hours 0.05 --matcher sift --json budget.json
"""

from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import json
import logging
import os
import platform
import re
import shutil
import stat
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pipeline.infra.hardware import describe  # noqa: E402
from pipeline.io.atomic import write_csv_atomic  # noqa: E402
from pipeline.io.images import list_images  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.metrics.imc2025 import OUTLIERS  # noqa: E402
from pipeline.synth.imc2025 import IMC2025_LABEL_COLUMNS, IMC2025_THRESHOLD_COLUMNS, NAN_ROTATION, NAN_TRANSLATION  # noqa: E402

logger = logging.getLogger("bench_budget")

SHARED = REPO.parent / "shared" / "data"
DATASETS = {  # dataset -> (IMC2023 dataset/scene folders, distractor pair sets)
    "real_a": (["strecha/fountain-P11", "strecha/herzjesu-P8"], ["scannet"]),
    "real_b": (["middlebury/templeSparseRing"], ["homography"]),
}
GLOG = re.compile(r"^[IWEF]\d{4,8} \d\d:\d\d:\d\d", re.M)


def build_competition(root: Path) -> Path:
    """Write the competition folder under ``root``; returns it."""
    comp = root / "kaggle" / "input" / "image-matching-challenge-2025"
    with open(SHARED / "imc" / "train" / "train_labels.csv", newline="") as fh:
        poses = {r["image_path"]: (r["rotation_matrix"], r["translation_vector"]) for r in csv.DictReader(fh)}
    with open(SHARED / "imc" / "train" / "train_thresholds.csv", newline="") as fh:
        scene_thresholds = {r["scene"]: r["thresholds"] for r in csv.DictReader(fh)}
    labels, thresholds, sample = [], [], []
    for dataset, (scenes, distractors) in DATASETS.items():
        folder = comp / "train" / dataset
        folder.mkdir(parents=True)
        sources = []
        for key in scenes:
            scene = key.split("/")[1]
            thresholds.append([dataset, scene, scene_thresholds[scene]])
            sources += [(f"{key}/images/{p.name}", scene, p) for p in list_images(SHARED / "imc" / "train" / key / "images")]
        for pair_set in distractors:
            sources += [(f"pairs/{pair_set}/{p.name}", OUTLIERS, p) for p in list_images(SHARED / "pairs" / pair_set / "images")]
        for key, scene, path in sources:
            name = hashlib.sha1(key.encode()).hexdigest()[:16] + path.suffix.lower()
            shutil.copyfile(path, folder / name)
            R, t = poses[key] if scene != OUTLIERS else (NAN_ROTATION, NAN_TRANSLATION)
            labels.append([dataset, scene, name, R, t])
            sample.append([f"{dataset}_{name}", dataset, "cluster0", name, NAN_ROTATION, NAN_TRANSLATION])
    write_csv_atomic(comp / "train_labels.csv", IMC2025_LABEL_COLUMNS, sorted(labels, key=lambda r: (r[0], r[1], r[2])))
    write_csv_atomic(comp / "train_thresholds.csv", IMC2025_THRESHOLD_COLUMNS, thresholds)
    write_csv_atomic(comp / "sample_submission.csv", ["image_id", "dataset", "scene", "image", "rotation_matrix",
                                                      "translation_vector"], sorted(sample))
    for path in [comp, *comp.rglob("*")]:  # read-only, as /kaggle/input is
        path.chmod(path.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return comp


def run_notebook(root: Path, budget_hours: float, matcher: str) -> dict:
    """Execute the notebook on ``root/kaggle`` and measure it."""
    import nbformat
    from nbclient import NotebookClient

    env = {"PIPELINE_KAGGLE_INPUT": str(root / "kaggle" / "input"), "PIPELINE_WHEELS": str(root / "no-wheelhouse"),
           "PIPELINE_REPO": str(REPO), "PIPELINE_MATCHER": matcher, "PIPELINE_WORK": str(root / "work"),
           "PIPELINE_OUT": str(root / "kaggle" / "working" / "submission.csv"), "PIPELINE_BUDGET_HOURS": str(budget_hours)}
    (root / "kaggle" / "working").mkdir(parents=True, exist_ok=True)
    saved = {k: os.environ.get(k) for k in [*env, "PIPELINE_DATA", "PIPELINE_WEIGHTS", "PIPELINE_CONFIG"]}
    os.environ.update(env)
    for key in ("PIPELINE_DATA", "PIPELINE_WEIGHTS", "PIPELINE_CONFIG"):
        os.environ.pop(key, None)
    nb = nbformat.read(REPO / "notebooks" / "kaggle_submission.ipynb", as_version=4)
    t0 = time.monotonic()
    error = None
    try:
        NotebookClient(nb, timeout=3 * 3600, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    except Exception as exc:  # a cell failed: measured and reported
        error = f"{type(exc).__name__}: {str(exc)[:300]}"
    wall = time.monotonic() - t0
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    executed = root / "executed.ipynb"
    nbformat.write(nb, executed)
    streams = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "stream"]
    text = "".join(o.text for o in streams)
    return {"wall_s": round(wall, 1), "error": error, "notebook_kB": round(executed.stat().st_size / 1e3, 1),
            "text_kB": round(len(text) / 1e3, 1), "stream_chunks": len(streams),
            "colmap_lines": len(GLOG.findall(text)), "ansi_escapes": text.count("\x1b")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--budget-hours", type=float, default=0.05)
    p.add_argument("--matcher", default="sift", choices=["sift", "topicfm"])
    p.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one, removed)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    root = args.work or Path(tempfile.mkdtemp(prefix="bench_budget_"))
    try:
        comp = build_competition(root)
        result = run_notebook(root, args.budget_hours, args.matcher)
        out = root / "kaggle" / "working" / "submission.csv"
        with open(comp / "sample_submission.csv", newline="") as fh:
            expected = [r["image_id"] for r in csv.DictReader(fh)]
        written = []
        if out.is_file():
            with open(out, newline="") as fh:
                written = [r["image_id"] for r in csv.DictReader(fh)]
        score = evaluate(comp / "train_labels.csv", comp / "train_thresholds.csv", out, metric="imc2025") if written else None
        result.update({"budget_s": args.budget_hours * 3600, "matcher": args.matcher, "rows": len(written),
                       "rows_expected": len(expected), "every_row": written == expected,
                       "score": None if score is None else round(score["mean"], 4),
                       "datasets": None if score is None else {k: round(v, 4) for k, v in score["datasets"].items()},
                       "machine": {"cpu": describe(), "python": platform.python_version()},
                       "date": datetime.date.today().isoformat()})
        print(json.dumps(result, indent=1))
        if args.json:
            args.json.write_text(json.dumps(result, indent=1) + "\n")
    finally:
        if args.work is None:
            for path in [root, *root.rglob("*")]:
                if path.is_dir() and not path.is_symlink():
                    path.chmod(path.stat().st_mode | stat.S_IWUSR)
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
