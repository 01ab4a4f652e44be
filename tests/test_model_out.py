"""``reconstruct PHOTOS --model-out MODEL``: one command from a folder of photos to a model a user can open."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from pipeline.cli import main
from pipeline.outputs.model_out import write_model, write_models
from pipeline.outputs.viewer_html import viewer_data
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

N_IMAGES = 8
FAST = ["--config", "configs/fast_cpu.yaml", "--set", "matcher.sift.max_keypoints=2000"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A plain folder of photos (no CSV, no labels): the synthetic scene's images."""
    root = tmp_path_factory.mktemp("scene")
    make_scene(root / "data", n_images=N_IMAGES, seed=0)
    folder = root / "photos"
    shutil.copytree(root / "data" / "train" / "synthetic" / "box-scene" / "images", folder)
    return folder


@pytest.fixture(scope="module")
def model_run(photos: Path, tmp_path_factory: pytest.TempPathFactory):
    base = tmp_path_factory.mktemp("run")
    code = main(["reconstruct", str(photos), "--work", str(base / "work"), "--model-out", str(base / "model"), *FAST])
    return code, base


def test_one_command_writes_the_model_and_the_submission(model_run) -> None:
    code, base = model_run
    assert code == 0
    assert len((base / "work" / "submission.csv").read_text().splitlines()) == 1 + N_IMAGES  # --out defaults into --work
    model = base / "model"
    for name in ("cameras", "images", "points3D"):
        assert (model / "sparse" / "0" / f"{name}.bin").is_file() and (model / "sparse" / "0" / f"{name}.txt").is_file()
    rec = pycolmap.Reconstruction(str(model / "sparse" / "0"))
    summary = json.loads((model / "summary.json").read_text())
    best = summary["models"][0]
    assert best["index"] == 0 and best["registered"] == rec.num_reg_images() == N_IMAGES
    assert best["points"] == rec.num_points3D() > 100 and 0 < best["mean_reprojection_error_px"] < 1.0
    header = (model / "points.ply").read_bytes()[:400].decode("ascii", "replace")
    assert header.startswith("ply") and f"element vertex {rec.num_points3D()}" in header
    assert (model / "view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"{N_IMAGES}/{N_IMAGES} images registered" in (model / "summary.txt").read_text()
    assert not list(model.glob(".model-partial-*"))


def test_the_page_embeds_every_camera_and_is_drawn_by_its_script(model_run, tmp_path: Path) -> None:
    _, base = model_run
    page = (base / "model" / "view.html").read_text()
    start = page.index('<script id="model" type="application/json">') + len('<script id="model" type="application/json">')
    data = json.loads(page[start:page.index("</script>", start)])
    assert len(data["centres"]) == len(data["corners"]) == N_IMAGES and len(data["points"]) == len(data["colors"]) > 100
    assert "http" not in page.replace("http-equiv", "")  # nothing fetched: the page works offline
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the page's script was not executed (its data was checked above)")
    script = page[page.index("<script>") + len("<script>"):page.rindex("</script>")]
    # A canvas that counts what is drawn: one square per point, one stroke per camera frustum.
    harness = tmp_path / "harness.js"
    harness.write_text("""
const fs = require("fs");
const page = fs.readFileSync(process.argv[2], "utf8");
const json = page.split('<script id="model" type="application/json">')[1].split("</script>")[0];
let squares = 0, strokes = 0, listeners = 0;
const ctx = {fillRect: () => squares++, beginPath() {}, moveTo() {}, lineTo() {}, stroke: () => strokes++};
const canvas = {clientWidth: 800, clientHeight: 600, getContext: () => ctx,
                addEventListener: () => listeners++, setPointerCapture() {}};
global.devicePixelRatio = 1; global.addEventListener = () => {};
global.document = {getElementById: id => id === "model" ? {textContent: json} : canvas};
eval(fs.readFileSync(process.argv[3], "utf8"));
console.log(JSON.stringify({squares, strokes, listeners}));
""")
    (tmp_path / "page.js").write_text(script)
    out = subprocess.run([node, str(harness), str(base / "model" / "view.html"), str(tmp_path / "page.js")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    drawn = json.loads(out.stdout)
    assert drawn == {"squares": 1 + len(data["points"]), "strokes": N_IMAGES, "listeners": 4}  # 1: the background


def test_viewer_geometry_is_up_aligned_and_near_the_cameras(model_run) -> None:
    _, base = model_run
    rec = pycolmap.Reconstruction(str(base / "model" / "sparse" / "0"))
    data = viewer_data(rec, max_points=500)
    points, centres = np.array(data["points"]), np.array(data["centres"])
    assert len(points) <= 500 and sorted(data["names"]) == sorted(i.name for i in rec.images.values())
    # the synthetic cameras orbit above the object: in the drawing frame they are above the points' median
    assert np.median(centres[:, 2]) > np.median(points[:, 2])
    frustum = np.linalg.norm(np.array(data["corners"]) - centres[:, None, :], axis=2)
    extent = np.ptp(np.concatenate([points, centres]), axis=0).max()
    assert np.all(frustum > 0.01 * extent) and np.all(frustum < 0.2 * extent)


def test_no_model_leaves_the_folder_as_it_was_and_several_scenes_get_folders(model_run, photos: Path, tmp_path: Path) -> None:
    _, base = model_run
    out = tmp_path / "model"
    out.mkdir()
    (out / "summary.txt").write_text("an earlier run\n")
    (tmp_path / "empty-sparse").mkdir()
    assert write_model(tmp_path / "empty-sparse", tmp_path, out, N_IMAGES, "x/y") == []
    assert (out / "summary.txt").read_text() == "an earlier run\n" and sorted(p.name for p in out.iterdir()) == ["summary.txt"]
    sparse = tmp_path / "sparse"
    shutil.copytree(base / "model" / "sparse", sparse)
    found = write_models([("d/a", sparse, photos, N_IMAGES), ("d/b", sparse, photos, N_IMAGES)], out)
    assert sorted(found) == ["d/a", "d/b"] and all(s[0].registered == N_IMAGES for s in found.values())
    assert (out / "d" / "a" / "sparse" / "0" / "cameras.bin").is_file() and (out / "d" / "b" / "view.html").is_file()
    assert sum(1 for line in (out / "summary.txt").read_text().splitlines() if line.startswith("d/")) == 2


def test_model_out_inside_the_photos_is_refused(photos: Path, tmp_path: Path, capsys) -> None:
    code = main(["reconstruct", str(photos), "--work", str(tmp_path / "work"), "--model-out", str(photos / "model"), *FAST])
    assert code == 2
    assert not (photos / "model").exists() and not (tmp_path / "work" / "submission.csv").exists()
