"""The Kaggle notebook: it matches its generator, and it runs end to end (nbclient, kernel python3) on
a synthetic scene laid out like /kaggle/input, writing a complete, correct submission and its pictures."""

from __future__ import annotations

import csv
import importlib.util
import re
import shutil
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from pipeline.metrics.evaluate import evaluate
from pipeline.outputs.visualize import camera_centres, plot_cameras, top_down_basis
from pipeline.synth import load_scene, make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "kaggle_submission.ipynb"
N_IMAGES = 8
MISSING_SCENE_ROWS = 2  # rows naming a scene folder that does not exist: they must get fallback rows


def _generator():
    spec = importlib.util.spec_from_file_location("build_notebook", REPO / "notebooks" / "build_notebook.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_notebook_is_the_generator_output() -> None:
    assert NOTEBOOK.read_text(encoding="utf-8") == _generator().render(), "run python notebooks/build_notebook.py"


def test_first_code_cell_holds_the_parameters() -> None:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code[0].metadata.get("tags") == ["parameters"]
    for name in ("DATA", "WEIGHTS", "MATCHER", "CONFIG", "WORK", "OUT", "BUDGET_HOURS", "WHEELS", "REPO"):
        assert f"\n{name} = " in code[0].source, name
    assert "/kaggle/working/submission.csv" in code[0].source


@pytest.fixture(scope="module")
def kaggle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """tmp/kaggle/input/image-matching-challenge-2023/{test/<dataset>/<scene>/images, sample_submission.csv}."""
    root = tmp_path_factory.mktemp("kaggle")
    synth = make_scene(root / "synth", n_images=N_IMAGES, seed=0)
    competition = root / "kaggle" / "input" / "image-matching-challenge-2023"
    shutil.copytree(synth.root / "train" / synth.dataset, competition / "test" / synth.dataset)
    rows = [(path, synth.dataset, synth.scene) for path in synth.labels_image_path.values()]
    rows += [(f"{synth.dataset}/missing-scene/images/{i:04d}.png", synth.dataset, "missing-scene") for i in range(MISSING_SCENE_ROWS)]
    with open(competition / "sample_submission.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"])
        writer.writerows([*r, "1;0;0;0;1;0;0;0;1", "0;0;0"] for r in rows)
    (root / "kaggle" / "working").mkdir()
    return root


@pytest.fixture(scope="module")
def executed(kaggle: Path) -> nbformat.NotebookNode:
    """The notebook run with PIPELINE_* pointing at the fake /kaggle tree (data and weights auto-detected)."""
    env = {
        "PIPELINE_KAGGLE_INPUT": str(kaggle / "kaggle" / "input"),
        "PIPELINE_WHEELS": str(kaggle / "no-wheelhouse"),
        "PIPELINE_REPO": str(REPO),
        "PIPELINE_CONFIG": str(REPO / "configs" / "fast_cpu.yaml"),
        "PIPELINE_MATCHER": "topicfm",  # no weights anywhere: exercises the SIFT fallback
        "PIPELINE_OVERRIDES": "matcher.sift.max_keypoints=2000",
        "PIPELINE_WORK": str(kaggle / "work"),
        "PIPELINE_OUT": str(kaggle / "kaggle" / "working" / "submission.csv"),
        "PIPELINE_BUDGET_HOURS": "1",
    }
    with pytest.MonkeyPatch.context() as mp:
        for key, value in env.items():
            mp.setenv(key, value)
        mp.delenv("PIPELINE_DATA", raising=False)
        mp.delenv("PIPELINE_WEIGHTS", raising=False)
        mp.delenv("PIPELINE_PICTURES", raising=False)
        nb = nbformat.read(NOTEBOOK, as_version=4)
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(kaggle)}}).execute()
    return nb


def test_every_cell_ran_without_error(executed: nbformat.NotebookNode) -> None:
    code = [c for c in executed.cells if c.cell_type == "code"]
    assert all(c.execution_count is not None for c in code)
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors, errors


def _text(cell: nbformat.NotebookNode) -> str:
    return "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")


def test_submission_has_every_row_and_correct_poses(kaggle: Path, executed: nbformat.NotebookNode) -> None:
    out = kaggle / "kaggle" / "working" / "submission.csv"
    with open(out, newline="", encoding="utf-8") as fh:
        written = list(csv.DictReader(fh))
    with open(kaggle / "kaggle" / "input" / "image-matching-challenge-2023" / "sample_submission.csv", newline="") as fh:
        expected = [(r["image_path"], r["dataset"], r["scene"]) for r in csv.DictReader(fh)]
    assert [(r["image_path"], r["dataset"], r["scene"]) for r in written] == expected
    fallback = [r for r in written if r["scene"] == "missing-scene"]
    assert len(fallback) == MISSING_SCENE_ROWS
    assert all(r["translation_vector"] == "0.0;0.0;0.0" for r in fallback)
    labels, thresholds = kaggle / "synth" / "train" / "train_labels.csv", kaggle / "synth" / "train" / "train_thresholds.csv"
    result = evaluate(labels, thresholds, out, metric="imc2023")
    assert result["mean"] >= 0.9, result
    cells = {c.id: c for c in executed.cells}
    assert f"all {N_IMAGES + MISSING_SCENE_ROWS} rows present and well-formed" in _text(cells["validate"])


def test_pictures_written_and_displayed(kaggle: Path, executed: nbformat.NotebookNode) -> None:
    pictures = kaggle / "kaggle" / "working" / "pictures"
    for name in ("matches.png", "cameras-synthetic-box-scene.png", "model3d-synthetic-box-scene.png"):
        assert (pictures / name).stat().st_size > 10_000, name
    assert not (pictures / "topics.png").exists()  # TopicFM fell back to SIFT: no topic picture
    cells = {c.id: c for c in executed.cells}
    for cell_id in ("matches", "cameras"):
        assert any("image/png" in o.get("data", {}) for o in cells[cell_id].outputs), cell_id
    assert "no topic picture: matcher sift (TopicFM weights not found" in _text(cells["topics"])
    assert "synthetic/box-scene: level full" in "".join(
        o.get("data", {}).get("text/markdown", "") for o in cells["run"].outputs
    )


def test_top_down_view_is_perpendicular_to_the_cameras_up_direction(kaggle: Path) -> None:
    scene = load_scene(kaggle / "synth")
    poses = {n: (scene.R[n], scene.t[n]) for n in scene.names}
    names, centres, views, ups = camera_centres(poses)
    assert names == sorted(scene.names)
    basis = top_down_basis(ups)  # synthetic world: z up, cameras upright
    assert np.allclose(basis @ basis.T, np.eye(2)) and np.allclose(basis[:, 2], 0.0, atol=0.05)
    assert np.allclose(centres[0], -scene.R[names[0]].T @ scene.t[names[0]])
    assert np.all(np.einsum("ij,ij->i", views, -centres) > 0)  # every camera looks towards the tower at the origin
    assert plot_cameras(poses, kaggle / "gt-cameras.png").stat().st_size > 10_000


def _kaggle_2025(root: Path) -> Path:
    """A Kaggle input tree as IMC2025 ships it, read-only: image-matching-challenge-2025/{test/<dataset>/*.png,
    sample_submission.csv, train_labels.csv, train_thresholds.csv} (labels at the root), and TopicFM weights
    mounted as a Kaggle Model (topicfm/pytorch/fast/1/topicfm_fast.safetensors). Returns /kaggle/input."""
    from safetensors.numpy import save_file

    from pipeline.synth import make_imc2025

    made = make_imc2025(root / "made", n_scenes=2, n_distractors=3, images_per_scene=6, seed=0, sample_submission=True)
    kaggle_input = root / "kaggle" / "input"
    competition = kaggle_input / "image-matching-challenge-2025"
    shutil.copytree(made.root / "train" / made.dataset, competition / "test" / made.dataset)
    for name in ("sample_submission.csv", "train_labels.csv", "train_thresholds.csv"):
        source = made.root / name if (made.root / name).is_file() else made.root / "train" / name
        shutil.copy(source, competition / name)
    model = kaggle_input / "topicfm" / "pytorch" / "fast" / "1"
    model.mkdir(parents=True)
    save_file({"unused": np.zeros(1, np.float32)}, str(model / "topicfm_fast.safetensors"))
    (root / "kaggle" / "working").mkdir()
    for path in sorted(kaggle_input.rglob("*"), reverse=True):  # inputs are read-only on Kaggle
        path.chmod(0o555 if path.is_dir() else 0o444)
    return kaggle_input


def _tree(root: Path) -> dict[str, tuple[int, str]]:
    """Every file under ``root`` with its size and SHA-1."""
    import hashlib

    return {str(p.relative_to(root)): (p.stat().st_size, hashlib.sha1(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run_2025(root: Path, budget_hours: str) -> tuple[Path, nbformat.NotebookNode, dict]:
    kaggle_input = _kaggle_2025(root)
    before = _tree(kaggle_input)
    env = {
        "PIPELINE_KAGGLE_INPUT": str(kaggle_input), "PIPELINE_WHEELS": str(root / "no-wheelhouse"),
        "PIPELINE_REPO": str(REPO), "PIPELINE_CONFIG": str(REPO / "configs" / "fast_cpu.yaml"), "PIPELINE_MATCHER": "sift",
        "PIPELINE_OVERRIDES": "matcher.sift.max_keypoints=2000", "PIPELINE_WORK": str(root / "work"),
        "PIPELINE_OUT": str(root / "kaggle" / "working" / "submission.csv"), "PIPELINE_BUDGET_HOURS": budget_hours,
    }
    with pytest.MonkeyPatch.context() as mp:
        for key, value in env.items():
            mp.setenv(key, value)
        for key in ("PIPELINE_DATA", "PIPELINE_WEIGHTS", "PIPELINE_PICTURES"):
            mp.delenv(key, raising=False)
        nb = nbformat.read(NOTEBOOK, as_version=4)
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    assert _tree(kaggle_input) == before  # nothing under /kaggle/input was written
    return root, nb, before


@pytest.fixture(scope="module")
def executed_imc2025(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, nbformat.NotebookNode]:
    """The Kaggle dry run: the notebook on an IMC2025 competition folder laid out as Kaggle mounts it."""
    root, nb, _ = _run_2025(tmp_path_factory.mktemp("kaggle2025"), "1")
    return root, nb


def test_imc2025_data_runs_through_the_notebook(executed_imc2025) -> None:
    root, nb = executed_imc2025
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert not [o for c in code for o in c.outputs if o.output_type == "error"]
    competition = root / "kaggle" / "input" / "image-matching-challenge-2025"
    out = root / "kaggle" / "working" / "submission.csv"
    result = evaluate(competition / "train_labels.csv", competition / "train_thresholds.csv", out, metric="imc2025")
    assert result["mean"] >= 0.9, result
    cells = {c.id: c for c in nb.cells}
    install = _text(cells["install"])  # the weights found in the Kaggle Models mount, and the rule, printed first
    assert "topicfm/pytorch/fast/1/topicfm_fast.safetensors" in install, install
    scores = "".join(o.get("data", {}).get("text/markdown", "") for o in cells["run"].outputs)
    assert "IMC2025 score" in scores and f"{result['datasets']['synthetic']:.4f}" in scores  # labels found at the root
    assert "rows present and well-formed" in _text(cells["validate"])
    pngs = [o for o in cells["cameras"].outputs if "image/png" in o.get("data", {})]
    pictures = root / "kaggle" / "working" / "pictures"
    clusters = sorted(pictures.glob("model3d-*.png"))  # a 3D view per cluster model: at least the two scenes
    assert len(clusters) >= 2 and len(pngs) == len(clusters) + len(list(pictures.glob("clusters-*.png")))


TIGHT_HOURS = 0.003  # 10.8 s: less than the full settings need here (the budget steps them down)
MARGIN_S = 10.0  # what the notebook may run past its budget: the cells after the run, and a minimal mapping


def test_a_budget_smaller_than_the_work_ends_in_time_with_every_row(tmp_path: Path) -> None:
    root, nb, _ = _run_2025(tmp_path, str(TIGHT_HOURS))
    cells = {c.id: c for c in nb.cells}
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    report = "".join(o.get("data", {}).get("text/markdown", "") for o in cells["run"].outputs)
    assert "synthetic: level" in report and "synthetic: level full" not in report  # cheaper settings were chosen
    validate = _text(cells["validate"])
    assert "all 15 rows present and well-formed" in validate
    done, budget = map(float, re.search(r"notebook done at (\d+)s of a (\d+)s budget", validate).groups())
    assert budget == round(TIGHT_HOURS * 3600) and done <= budget + MARGIN_S, validate
    # The output is a few lines per stage: no progress bars, no COLMAP log lines, no terminal colours.
    text = "".join(_text(c) for c in nb.cells if c.cell_type == "code")
    assert len(text) < 30_000 and "\x1b" not in text and "\r" not in text
    assert not re.search(r"^[IWEF]\d{4,8} \d\d:\d\d:\d\d", text, re.M), "COLMAP's log lines reached the notebook"


@pytest.mark.parametrize("max_pairs", [1, 3])
def test_the_demo_cell_matches_a_bounded_few_pairs(kaggle: Path, tmp_path: Path, max_pairs: int) -> None:
    from pipeline.io.pairs_file import exhaustive_pairs, write_pairs
    from pipeline.matchers import load_matcher
    from pipeline.outputs.visualize import preview_pair

    images = kaggle / "synth" / "train" / "synthetic" / "box-scene" / "images"
    names = sorted(p.name for p in images.glob("*.png"))
    write_pairs(tmp_path / "pairs.txt", exhaustive_pairs(names))  # 28 pairs: the demo must not match them all
    matcher = load_matcher("sift", max_keypoints=1000)
    calls = []
    original = matcher.match_features
    matcher.match_features = lambda *a, **k: calls.append(1) or original(*a, **k)
    pair, n = preview_pair(matcher, images, tmp_path / "pairs.txt", tmp_path / "m.png", max_pairs=max_pairs)
    assert len(calls) == max_pairs and pair[0] == names[0] and n > 100
    assert (tmp_path / "m.png").stat().st_size > 10_000
