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
    total = pycolmap.Reconstruction(str(base / "model" / "sparse" / "0")).num_points3D()
    assert f"{N_IMAGES} cameras, {total:,} points" in page  # the model's count, not the drawn sample's
    assert total == len(data["points"]) or f"({len(data['points']):,} drawn" in page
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


def test_the_page_draws_the_points_and_cameras_in_a_real_browser(model_run, tmp_path: Path) -> None:
    """view.html opened in headless Chromium (Debian's package; .ci/run installs it): the screenshot holds the
    red camera frusta and the coloured points on the dark background, and the title gives the model's counts."""
    import os

    import cv2

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed: .ci/run installs it (apt-get install chromium)")
        pytest.skip("chromium is not installed: the page was not opened in a browser (apt-get install chromium)")
    _, base = model_run
    shot = tmp_path / "shot.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile'}",
                    f"--screenshot={shot}", "--window-size=800,600", (base / "model" / "view.html").as_uri()],
                   capture_output=True, timeout=120, check=True)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (600, 800)
    b, g, r = (image[60:, :, k].astype(int) for k in range(3))  # below the title line
    frusta = (r > 150) & (g < 110) & (b < 110)
    background = (abs(r - 17) < 6) & (abs(g - 17) < 6) & (abs(b - 17) < 6)
    points = ~background & ~frusta
    assert frusta.sum() > 200, frusta.sum()  # N_IMAGES red frusta, a few hundred pixels of lines
    assert points.sum() > 500, points.sum()  # the coloured points
    assert background.mean() > 0.5  # on the dark page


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


def test_dense_out_is_a_workspace_pycolmap_reads_with_the_models_poses(photos: Path, model_run, tmp_path: Path) -> None:
    """--dense-out: COLMAP's undistorted workspace of the largest model (images/, sparse/ with pinhole cameras,
    stereo/), the poses those of the model; refused inside the input and over --model-out."""
    _, base = model_run
    dense = tmp_path / "dense"
    assert main(["reconstruct", str(photos), "--work", str(base / "work"), "--dense-out", str(dense), *FAST]) == 0
    rec = pycolmap.Reconstruction(str(dense / "sparse"))
    model = pycolmap.Reconstruction(str(base / "model" / "sparse" / "0"))
    assert rec.num_reg_images() == model.num_reg_images() == N_IMAGES
    assert {c.model for c in rec.cameras.values()} == {pycolmap.CameraModelId.PINHOLE}
    for image in rec.images.values():
        assert (dense / "images" / image.name).is_file()
        other = model.find_image_with_name(image.name)
        np.testing.assert_allclose(image.cam_from_world().matrix(), other.cam_from_world().matrix(), atol=1e-9)
    assert (dense / "stereo" / "patch-match.cfg").is_file()
    assert main(["reconstruct", str(photos), "--work", str(base / "work"), "--dense-out", str(photos / "d"), *FAST]) == 2
    assert main(["reconstruct", str(photos), "--work", str(base / "work"), "--model-out", str(tmp_path / "m"),
                 "--dense-out", str(tmp_path / "m" / "dense"), *FAST]) == 2


def test_masked_regions_have_no_keypoints_and_a_wrong_mask_is_named(photos: Path, tmp_path: Path, caplog) -> None:
    """--masks: COLMAP's DIR/<image name>.png, black = masked. With the left half of every image masked, no
    keypoint of keypoints.h5 or of the COLMAP database lies there, and the scene still registers."""
    import cv2

    from pipeline.io.keypoints_h5 import read_keypoints

    masks = tmp_path / "masks"
    masks.mkdir()
    width, height = 640, 480
    for image in sorted(photos.iterdir()):
        mask = np.full((height, width), 255, np.uint8)
        mask[:, : width // 2] = 0
        cv2.imwrite(str(masks / f"{image.name}.png"), mask)
    work = tmp_path / "work"
    assert main(["reconstruct", str(photos), "--work", str(work), "--masks", str(masks), *FAST]) == 0
    (scene,) = [p.parent for p in work.rglob("keypoints.h5")]
    keypoints = read_keypoints(scene / "keypoints.h5")
    assert len(keypoints) == N_IMAGES and all(len(k) > 100 and np.rint(k[:, 0]).min() >= width // 2
                                               for k in keypoints.values())
    db = pycolmap.Database.open(str(scene / "database.db"))
    try:
        for image in db.read_all_images():
            xy = db.read_keypoints(image.image_id)[:, :2]
            assert len(xy) and xy[:, 0].min() >= width // 2  # COLMAP's corner origin: +0.5
    finally:
        db.close()
    assert pycolmap.Reconstruction(str(scene / "sparse" / "0")).num_reg_images() == N_IMAGES
    first = sorted(photos.iterdir())[0].name
    cv2.imwrite(str(masks / f"{first}.png"), np.zeros((10, 10), np.uint8))
    with caplog.at_level("ERROR"):
        assert main(["reconstruct", str(photos), "--work", str(work), "--masks", str(masks), *FAST]) != 0
    assert f"{first}.png: mask of 10x10 pixels for an image of 640x480" in caplog.text


def test_added_photos_are_registered_into_the_model_and_the_old_cameras_barely_move(tmp_path: Path, caplog) -> None:
    """The photos command run again after new photos appear in the folder: only the new pairs are matched, the
    new images are registered into the model (its frame kept), the old cameras move by under 1% of the scene."""
    scene = make_scene(tmp_path / "data", n_images=12, seed=5)
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in scene.names[:8]:
        shutil.copy(scene.image_dir / name, photos / name)
    model, work = tmp_path / "model", tmp_path / "work"
    assert main(["reconstruct", str(photos), "--work", str(work), "--model-out", str(model), *FAST]) == 0
    from pipeline.io.models import poses_by_name

    before = poses_by_name(pycolmap.Reconstruction(str(model / "sparse" / "0")))
    for name in scene.names[8:]:
        shutil.copy(scene.image_dir / name, photos / name)
    with caplog.at_level("INFO"):
        assert main(["reconstruct", str(photos), "--work", str(work), "--model-out", str(model), *FAST]) == 0
    assert "resuming: 28 of 66 pairs already matched" in caplog.text  # the 8 old images' pairs are not matched again
    from pipeline.stages.cache import done_info

    (mapped,) = work.rglob("mapped")
    assert done_info(mapped)["grew"] == {"model": 8, "registered": 12, "images": 12}  # 8 kept, 4 registered into it
    after = poses_by_name(pycolmap.Reconstruction(str(model / "sparse" / "0")))
    assert set(after) == set(scene.names)
    centres = {n: -R.T @ t for n, (R, t) in before.items()}
    extent = np.ptp(np.array(list(centres.values())), axis=0).max()
    moved = max(np.linalg.norm(-after[n][0].T @ after[n][1] - c) for n, c in centres.items())
    assert moved < 0.01 * extent, moved / extent
    # the new images sit where the ground truth says, in the model's frame (fitted on the old cameras)
    labels = tmp_path / "data" / "train" / "train_labels.csv"
    import pandas as pd

    gt = {Path(r.image_path).name: np.array([float(v) for v in r.rotation_matrix.split(";")]).reshape(3, 3)
          for r in pd.read_csv(labels).itertuples()}
    ref = scene.names[0]
    for name in scene.names[8:]:
        rel = (after[name][0] @ after[ref][0].T) @ (gt[name] @ gt[ref].T).T
        assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < 1.0, name
