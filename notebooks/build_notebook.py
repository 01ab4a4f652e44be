"""Generate ``notebooks/kaggle_submission.ipynb``, the Kaggle notebook that drives the pipeline.

The notebook is written from the cell sources below so it stays reviewable (edit this file, not the
.ipynb) and reproducible (``tests/test_notebook.py`` checks the committed .ipynb is this output)::

    python notebooks/build_notebook.py            # rewrite notebooks/kaggle_submission.ipynb
    python notebooks/build_notebook.py --check    # exit 1 when the .ipynb is out of date

Every cell calls the same package functions as ``python -m pipeline reconstruct``; the notebook adds
only paths, progress display and pictures.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

import nbformat

NOTEBOOK = Path(__file__).resolve().with_name("kaggle_submission.ipynb")

INTRO = """\
# TopicFM + COLMAP: Image Matching Challenge submission

Runs the `topicfm-sfm-pipeline` package scene by scene, stage by stage: pairs -> matches (with a
picture of one pair, and TopicFM's topics when TopicFM is used) -> full reconstruction under a time
budget -> camera plots -> a validated `submission.csv`. The submission is rewritten after every
scene with fallback rows for scenes not done, so a valid file exists even if a scene fails or the
notebook is stopped.

Attach as Kaggle inputs: the competition data, the wheelhouse dataset (built with
`notebooks/build_wheelhouse.sh`) and a dataset holding `topicfm_fast.ckpt` (or `topicfm_plus.ckpt`).
Without weights the run falls back to SIFT with a loud warning. Every path and switch is in the next
cell; locally, override them with `PIPELINE_*` environment variables."""

PARAMETERS = '''\
# Parameters: every path and switch. Kaggle defaults; PIPELINE_* environment variables override them.
import os
import time
from pathlib import Path

NOTEBOOK_START = time.monotonic()
KAGGLE_INPUT = Path(os.environ.get("PIPELINE_KAGGLE_INPUT", "/kaggle/input"))

# Competition data: the first /kaggle/input/image-matching-challenge-* folder with a sample_submission.csv.
DATA = os.environ.get("PIPELINE_DATA") or next(
    (str(p.parent) for p in sorted(KAGGLE_INPUT.glob("image-matching-challenge-*/sample_submission.csv"))), ""
)
# TopicFM checkpoint: the first topicfm*.ckpt one or two folders deep in the inputs ("" -> SIFT fallback).
WEIGHTS = os.environ.get("PIPELINE_WEIGHTS") or next(
    (str(p) for pattern in ("*/topicfm*.ckpt", "*/*/topicfm*.ckpt") for p in sorted(KAGGLE_INPUT.glob(pattern))), ""
)
# Offline wheels of the package and its dependencies (a Kaggle dataset); absent locally.
WHEELS = Path(os.environ.get("PIPELINE_WHEELS", str(KAGGLE_INPUT / "topicfm-sfm-wheelhouse")))
# A source checkout to import instead of installing (local runs); "" on Kaggle.
REPO = os.environ.get("PIPELINE_REPO", "")
# Config file: the wheelhouse's copy of configs/kaggle.yaml (build_wheelhouse.sh puts it there), else the checkout's.
CONFIG = os.environ.get("PIPELINE_CONFIG") or str(
    WHEELS / "kaggle.yaml" if (WHEELS / "kaggle.yaml").is_file() else Path(REPO or ".") / "configs" / "kaggle.yaml"
)
MATCHER = os.environ.get("PIPELINE_MATCHER", "")  # topicfm | sift; "" keeps the config file's choice
OVERRIDES = os.environ.get("PIPELINE_OVERRIDES", "").split()  # extra section.key=value settings
WORK = Path(os.environ.get("PIPELINE_WORK", "/tmp/pipeline-work"))  # stage caches (not kept as output)
OUT = Path(os.environ.get("PIPELINE_OUT", "/kaggle/working/submission.csv"))
PICTURES = Path(os.environ.get("PIPELINE_PICTURES", str(OUT.parent / "pictures")))
BUDGET_HOURS = float(os.environ.get("PIPELINE_BUDGET_HOURS", "8.5"))  # Kaggle's limit is 9 h: keep a margin

print(f"data: {DATA or 'NOT FOUND'}\\nweights: {WEIGHTS or 'none (SIFT fallback)'}\\nconfig: {CONFIG}")
print(f"work: {WORK}\\nout: {OUT}\\nbudget: {BUDGET_HOURS} h\\nwheels: {WHEELS} ({'found' if WHEELS.is_dir() else 'absent'})")
'''

INSTALL = '''\
# Offline install from the attached wheelhouse; locally, import the checkout (or an installed package).
import importlib
import subprocess
import sys

if WHEELS.is_dir():
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-index", "--find-links", str(WHEELS), "topicfm-sfm-pipeline"],
        check=True,
    )
    importlib.invalidate_caches()  # the package appeared after this kernel started
elif REPO:
    sys.path.insert(0, str(Path(REPO).resolve()))

import pipeline

print("pipeline from", pipeline.__file__)
'''

SETUP = '''\
# Logging (progress goes to the cell output), the config, and the scenes found in the data.
from IPython.display import Image, Markdown, display

from pipeline.budget import TimeBudget
from pipeline.cli import setup_logging
from pipeline.config import load_config
from pipeline.imc2025.layout import detect_imc2025
from pipeline.imc2025.picture import draw_dataset_graph
from pipeline.imc2025.run import report, run_imc2025
from pipeline.layout import detect_layout, imc2025_split, read_sample_submission
from pipeline.reconstruct import run
from pipeline.visualize import draw_scene_pair, plot_cameras

setup_logging()
if not DATA:
    raise FileNotFoundError(f"no image-matching-challenge-* folder with a sample_submission.csv under {KAGGLE_INPUT}; set PIPELINE_DATA")
overrides = ([f"matcher.name={MATCHER}"] if MATCHER else []) + ([f"matcher.topicfm.weights={WEIGHTS}"] if WEIGHTS else []) + OVERRIDES
config = load_config(CONFIG, overrides)
IMC2025 = imc2025_split(DATA, None) is not None  # flat mixed folders: scenes are found by clustering
layout = detect_imc2025(DATA) if IMC2025 else detect_layout(DATA)
PICTURES.mkdir(parents=True, exist_ok=True)
print(layout.describe())
print("matcher:", config["matcher"]["name"], "| overrides:", overrides)
'''

PAIRS_MD = """\
## 1. Pairs
Pair selection for every scene (cheap). This run also writes `submission.csv` with fallback rows for
every image, so a valid file exists from here on."""

PAIRS = '''\
if IMC2025:
    print("IMC2025: each dataset's pairs come from retrieval over the whole folder, in the full run below")
else:
    pairs_run = run(DATA, OUT, config, WORK, stop_after="pairs")
    display(Markdown("\\n".join(
        ["| scene | images | pairs | status |", "|---|---|---|---|"]
        + [f"| {s.key} | {s.images} | {s.pairs} | {s.status.get('pairs', s.error or '; '.join(s.problems))} |"
           for s in pairs_run.scenes]
    )))
'''

MATCHES_MD = """\
## 2. Matches of one pair
Matching for the first scene only (its matches are reused by the full run below), and a picture of
its pair with the most matches."""

MATCHES = '''\
demo = None if IMC2025 else next((s for s in layout.scenes if s.image_dir.is_dir() and len(s.names) >= 2), None)
demo_run, demo_pair = None, None
if demo is None:
    print("no scene with two images: nothing to match")
else:
    demo_run = run(DATA, WORK / "demo-submission.csv", config, WORK, scenes=[demo.key], stop_after="matches")
    demo_pair, n_matches = draw_scene_pair(demo.image_dir, WORK / demo.dataset / demo.scene, PICTURES / "matches.png")
    print(f"{demo.key}: matcher {demo_run.matcher}, {demo_run.scenes[0].pairs_matched} pairs matched; "
          f"drawn {demo_pair} ({n_matches} matches)")
    display(Image(filename=str(PICTURES / "matches.png")))
'''

TOPICS = '''\
# TopicFM's covisible topics on the same pair: only when TopicFM was actually used (not after a SIFT fallback).
if demo_run is not None and demo_run.matcher == "topicfm":
    from pipeline.images import read_image
    from pipeline.matchers.provider import MatcherProvider
    from pipeline.topicfm.topic_picture import save_topic_picture

    image0, image1 = (read_image(demo.image_dir / name) for name in demo_pair)
    result = MatcherProvider(config).get().match(image0, image1, with_topics=True)
    shown = save_topic_picture(image0, image1, result, PICTURES / "topics.png")
    print(f"{demo_pair}: covisible topics {shown}")
    display(Image(filename=str(PICTURES / "topics.png")))
elif demo_run is not None:
    print(f"no topic picture: matcher {demo_run.matcher} ({demo_run.matcher_fallback or 'as configured'})")
'''

RUN_MD = """\
## 3. Full reconstruction under the time budget
Every scene, every stage (cached stages are reused). The budget gives each scene its share of the
time left; a scene that would overrun it gets lower resolution / fewer keypoints and pairs, and when
nearly out of time the cheapest config (low-resolution SIFT). Decisions are logged and tabulated."""

RUN = '''\
if IMC2025:  # every dataset clustered into scenes and outliers (no per-scene budget: one scene per dataset)
    summary = run_imc2025(DATA, OUT, config, WORK)
    display(Markdown(report(summary, DATA)))
else:
    seconds_left = BUDGET_HOURS * 3600 - (time.monotonic() - NOTEBOOK_START)
    budget = TimeBudget(seconds_left, {s.key: len(s.names) for s in layout.scenes})
    if demo_run is not None:
        budget.record(demo.key, demo_run.total_time)  # its matching was done above: count it in the measured rate
    summary = run(DATA, OUT, config, WORK, plan=budget.plan)
    display(Markdown(summary.table()))
    display(Markdown(budget.table()))
    print(f"{sum(s.registered for s in summary.scenes)}/{sum(s.images for s in summary.scenes)} images registered "
          f"in {summary.total_time:.0f}s")
if summary.matcher_fallback:
    print("NOTE:", summary.matcher_fallback)
'''

CAMERAS_MD = """\
## 4. Reconstructed cameras
Top-down view (perpendicular to the cameras' mean up direction) of the camera centres and viewing
directions of each scene's best model."""

CAMERAS = '''\
if IMC2025:  # the verified pair graph of each dataset, coloured by cluster (outliers grey)
    for d in summary.datasets:
        if d.clustering is not None:
            picture = PICTURES / f"clusters-{d.dataset}.png"
            draw_dataset_graph(WORK / d.dataset, d.clustering.labels(), picture)
            display(Image(filename=str(picture)))
else:
    for res in summary.scenes:
        if res.poses:
            picture = PICTURES / f"cameras-{res.key.replace('/', '-')}.png"
            plot_cameras(res.poses, picture, title=f"{res.key}: {res.registered}/{res.images} registered")
            display(Image(filename=str(picture)))
        else:
            print(f"{res.key}: no model ({res.error or '; '.join(res.problems) or 'no registered images'})")
'''

VALIDATE_MD = """\
## 5. Check the submission
Every row of `sample_submission.csv` must be present with a 3x3 rotation and a 3-vector translation
(IMC2025: `nan` values for images in no cluster)."""

VALIDATE = '''\
import csv

if IMC2025:
    key_columns = ("image_id", "dataset", "image")
    expected = [(r.image_id, r.dataset, r.image) for r in layout.rows]
else:
    key_columns = ("image_path", "dataset", "scene")
    expected = (
        read_sample_submission(layout.sample_submission) if layout.sample_submission
        else [(r.image_path, r.dataset, r.scene) for r in layout.rows]
    )
with open(OUT, newline="", encoding="utf-8") as fh:
    written = {tuple(r[c] for c in key_columns): r for r in csv.DictReader(fh)}
missing = [key for key in expected if key not in written]
malformed = [
    key for key, r in written.items()
    if len(r["rotation_matrix"].split(";")) != 9 or len(r["translation_vector"].split(";")) != 3
]
assert not missing, f"{len(missing)} sample_submission rows missing from {OUT}, e.g. {missing[:3]}"
assert not malformed, f"{len(malformed)} malformed rows in {OUT}, e.g. {malformed[:3]}"
print(f"{OUT}: all {len(expected)} rows present and well-formed")
'''


def _cell(kind: str, cell_id: str, source: str, **metadata: object) -> nbformat.NotebookNode:
    """A cell with a fixed id (so the output is byte-for-byte reproducible)."""
    make = nbformat.v4.new_code_cell if kind == "code" else nbformat.v4.new_markdown_cell
    cell = make(source=textwrap.dedent(source).rstrip("\n"), id=cell_id)
    cell.metadata.update(metadata)
    return cell


def build() -> nbformat.NotebookNode:
    """The notebook, cells in order (first code cell: parameters, tagged for papermill)."""
    nb = nbformat.v4.new_notebook()
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    nb.cells = [
        _cell("markdown", "intro", INTRO),
        _cell("code", "parameters", PARAMETERS, tags=["parameters"]),
        _cell("code", "install", INSTALL),
        _cell("code", "setup", SETUP),
        _cell("markdown", "pairs-md", PAIRS_MD),
        _cell("code", "pairs", PAIRS),
        _cell("markdown", "matches-md", MATCHES_MD),
        _cell("code", "matches", MATCHES),
        _cell("code", "topics", TOPICS),
        _cell("markdown", "run-md", RUN_MD),
        _cell("code", "run", RUN),
        _cell("markdown", "cameras-md", CAMERAS_MD),
        _cell("code", "cameras", CAMERAS),
        _cell("markdown", "validate-md", VALIDATE_MD),
        _cell("code", "validate", VALIDATE),
    ]
    nbformat.validate(nb)
    return nb


def render() -> str:
    """The notebook file's text."""
    return nbformat.writes(build()) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write the notebook, or with ``--check`` report whether the committed one is up to date."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the .ipynb differs from the generator output")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = NOTEBOOK.read_text(encoding="utf-8") if NOTEBOOK.exists() else ""
        if current != text:
            print(f"{NOTEBOOK} is out of date: run python notebooks/build_notebook.py", file=sys.stderr)
            return 1
        return 0
    NOTEBOOK.write_text(text, encoding="utf-8")
    print(f"wrote {NOTEBOOK}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
