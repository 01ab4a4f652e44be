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

Runs the `topicfm-sfm-pipeline` package on the competition data (IMC2023, IMC2024 or IMC2025), scene by
scene (IMC2025: dataset by dataset), stage by stage: pairs -> matches (with a picture of one pair, and
TopicFM's topics when TopicFM is used) -> full reconstruction under a time budget -> camera plots (or
cluster graphs) -> a validated `submission.csv`. The submission is rewritten after every scene with
earlier or fallback rows for the ones not done, so a valid file exists even if a scene fails or the
notebook is stopped; the budget gives every scene its share of the time and cuts it short at its end.

Attach as Kaggle inputs: the competition data, the wheelhouse dataset (built with
`notebooks/build_wheelhouse.sh`) and TopicFM weights (`topicfm_fast` or `topicfm_plus`, `.ckpt` or
`.safetensors`, as a dataset or a Kaggle Model: they are found anywhere under `/kaggle/input`). Without
weights the run falls back to SIFT with a loud warning. Every path and switch is in the next cell;
locally, override them with `PIPELINE_*` environment variables."""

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
# TopicFM weights: "" finds them under KAGGLE_INPUT (datasets and Kaggle Models; the rule is printed below).
WEIGHTS = os.environ.get("PIPELINE_WEIGHTS", "")
VARIANT = os.environ.get("PIPELINE_VARIANT", "fast")  # fast | plus: which TopicFM to prefer when both are attached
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
BUDGET_HOURS = os.environ.get("PIPELINE_BUDGET_HOURS", "8.5")  # Kaggle's limit is 9 h: keep a margin (checked below)

print(f"data: {DATA or 'NOT FOUND'}\\nconfig: {CONFIG}\\nwork: {WORK}\\nout: {OUT}\\nbudget: {BUDGET_HOURS} h")
print(f"wheels: {WHEELS} ({'found' if WHEELS.is_dir() else 'absent'})")
'''

INSTALL = '''\
# Offline install from the attached wheelhouse (it keeps Kaggle's torch and OpenCV); locally, import the checkout.
# Then the weights the run uses and what it runs on.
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
from pipeline.infra import hardware
from pipeline.topicfm.discovery import discover

print("pipeline from", pipeline.__file__)
found = None if WEIGHTS else discover([KAGGLE_INPUT], VARIANT)
weights = Path(WEIGHTS) if WEIGHTS else found.path
print(f"TopicFM weights: {WEIGHTS} (PIPELINE_WEIGHTS)" if WEIGHTS else found.describe())
print("hardware:", hardware.describe())
'''

SETUP = '''\
# Logging (progress goes to the cell output), the config, the scenes found, and how the matching is spread.
import pycolmap
from IPython.display import Image, Markdown, display

from pipeline.cli import setup_logging
from pipeline.config import load_config, with_values
from pipeline.imc2025.picture import draw_dataset_graph
from pipeline.io.models import load_models
from pipeline.matchers.provider import MatcherProvider
from pipeline.outputs.visualize import plot_cameras, plot_model_3d, preview_pair
from pipeline.run.budget import TimeBudget, budget_seconds
from pipeline.run.cost import unit_megapixels
from pipeline.run.runner import plan_run, run

setup_logging()
BUDGET_SECONDS = budget_seconds(BUDGET_HOURS, "PIPELINE_BUDGET_HOURS")  # nan, inf, 0 or text: one clear error here
if not DATA:
    raise FileNotFoundError(f"no image-matching-challenge-* folder with a sample_submission.csv under {KAGGLE_INPUT}; set PIPELINE_DATA")
overrides = [f"matcher.topicfm.weights={weights}"] if weights else []
if weights and not WEIGHTS and found.variant:
    overrides.append(f"matcher.topicfm.variant={found.variant}")
gpus = hardware.cuda_count()
if gpus >= 2 and hardware.ray_available():  # one matcher actor per GPU
    overrides += ["run.executor=ray", f"run.ray.num_workers={gpus}", "run.ray.gpus_per_worker=1"]
    print(f"{gpus} GPUs: matching on Ray, one actor per GPU")
elif gpus >= 2:
    print(f"{gpus} GPUs but Ray is not installed (wheelhouse built without WITH_RAY=1): matching uses one GPU")
else:
    print("matching on", "the GPU" if gpus else "the CPU")
config = load_config(CONFIG, overrides + OVERRIDES)
if MATCHER:  # a notebook parameter, set as a config file would set it: TopicFM without weights falls back to SIFT
    config = with_values(config, {"matcher.name": MATCHER}, given=True)
plan = plan_run(DATA, WORK)
IMC2025 = plan.kind == "imc2025"  # flat mixed folders: scenes are found by clustering
PICTURES.mkdir(parents=True, exist_ok=True)
print(plan.describe)
print("matcher:", config["matcher"]["name"], f"(PIPELINE_MATCHER={MATCHER})" if MATCHER else "", "| overrides:",
      overrides + OVERRIDES)
'''

PAIRS_MD = """\
## 1. Pairs
Pair selection for every scene (IMC2025: dataset), cheap. This run also writes `submission.csv` with
fallback rows for every image, so a valid file exists from here on."""

PAIRS = '''\
pairs_run = run(DATA, OUT, config, WORK, stop_after="pairs")
pair_counts = [(u.key, u.images, (u.scenes[0].pairs if IMC2025 and u.scenes else getattr(u, "pairs", 0))) for u in pairs_run.units]
display(Markdown("\\n".join(["| scene | images | pairs |", "|---|---|---|"] + [f"| {k} | {n} | {p} |" for k, n, p in pair_counts])))
'''

MATCHES_MD = """\
## 2. Matches of one pair
A look at the matcher: a few pairs of the first scene (IMC2025: dataset) matched in memory, seconds
whatever the size of the data, and a picture of the one with the most matches."""

MATCHES = '''\
demo = next((u for u in plan.units if u.image_dir.is_dir() and len(u.names) >= 2), None)
demo_pair, matchers = None, MatcherProvider(config)
if demo is None:
    print("no scene with two images: nothing to match")
else:
    demo_work = demo.folder / "all" if IMC2025 else demo.folder
    demo_pair, n_matches = preview_pair(matchers.get(), demo.image_dir, demo_work / "pairs.txt", PICTURES / "matches.png")
    print(f"{demo.key}: matcher {matchers.name}; drawn {demo_pair} ({n_matches} matches)")
    display(Image(filename=str(PICTURES / "matches.png")))
'''

TOPICS = '''\
# TopicFM's covisible topics on the same pair: only when TopicFM is used (not after a SIFT fallback).
if demo_pair is not None and matchers.name == "topicfm":
    from pipeline.io.images import read_image
    from pipeline.topicfm.topic_picture import save_topic_picture

    image0, image1 = (read_image(demo.image_dir / name) for name in demo_pair)
    result = matchers.get().match(image0, image1, with_topics=True)
    shown = save_topic_picture(image0, image1, result, PICTURES / "topics.png")
    print(f"{demo_pair}: covisible topics {shown}")
    display(Image(filename=str(PICTURES / "topics.png")))
elif demo_pair is not None:
    print(f"no topic picture: matcher {matchers.name} ({matchers.fallback or 'as configured'})")
'''

RUN_MD = """\
## 3. Full reconstruction under the time budget
Every scene (IMC2025: dataset), every stage (cached stages are reused). The budget gives each its
share of the time left; one that would overrun it gets lower resolution / fewer keypoints and pairs,
and when nearly out of time the cheapest config (low-resolution SIFT); at the end of its share its
matching, verification and mapping stop with what they have. Decisions are logged and tabulated, each
unit's predicted time next to what it took; the scores are printed when the data has labels."""

RUN = '''\
seconds_left = BUDGET_SECONDS - (time.monotonic() - NOTEBOOK_START)
budget = TimeBudget(seconds_left, {u.key: len(u.names) for u in plan.units}, megapixels=unit_megapixels(plan.units),
                    device="cuda" if gpus else "cpu")
summary = run(DATA, OUT, config, WORK, budget=budget)
display(Markdown(summary.report()))
# each unit's predicted time (from its image count, image sizes and the measured rates) next to what it took
display(Markdown(budget.table()))
print(f"{summary.total_time:.0f}s; notebook at {time.monotonic() - NOTEBOOK_START:.0f}s of {BUDGET_SECONDS:.0f}s")
'''

CAMERAS_MD = """\
## 4. Reconstructed cameras and points
Per scene, a top-down view of the best model's camera centres and viewing directions, then a 3D view of
its cameras (frusta) and sparse points; for IMC2025, each dataset's verified pair graph coloured by
cluster, then a 3D view of every cluster's model."""

CAMERAS = '''\
if IMC2025:  # the verified pair graph of each dataset, coloured by cluster (outliers grey)
    for d in summary.units:
        if d.clustering is not None:
            picture = PICTURES / f"clusters-{d.dataset}.png"
            draw_dataset_graph(WORK / d.dataset, d.clustering.labels(), picture)
            display(Image(filename=str(picture)))
        for run_ in d.scenes:  # the whole folder and, split by components, each component: one model per cluster
            if run_.model_dir:
                for k, rec in sorted(load_models(Path(run_.model_dir).parent).items()):
                    picture = PICTURES / f"model3d-{run_.key.replace('/', '-')}-{k}.png"
                    plot_model_3d(rec, picture, title=f"{run_.key} model {k}: {rec.num_reg_images()} cameras")
                    display(Image(filename=str(picture)))
else:
    for res in summary.units:
        if res.poses:
            picture = PICTURES / f"cameras-{res.key.replace('/', '-')}.png"
            plot_cameras(res.poses, picture, title=f"{res.key}: {res.registered}/{res.images} registered")
            display(Image(filename=str(picture)))
            picture = PICTURES / f"model3d-{res.key.replace('/', '-')}.png"
            plot_model_3d(pycolmap.Reconstruction(res.model_dir), picture, title=f"{res.key}: cameras and points")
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

sample = Path(DATA) / "sample_submission.csv"
key_columns = ("image_id", "dataset", "image") if IMC2025 else ("image_path", "dataset", "scene")
with open(sample, newline="", encoding="utf-8-sig") as fh:
    expected = [tuple(r[c] for c in key_columns) for r in csv.DictReader(fh)]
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
print(f"notebook done at {time.monotonic() - NOTEBOOK_START:.0f}s of a {BUDGET_SECONDS:.0f}s budget")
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
