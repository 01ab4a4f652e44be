"""Quick checks of the benchmark scripts: the two-view core on real homography pairs, and the
COLMAP baseline's submission writer on a tiny synthetic scene."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.outputs.submission import write_submission

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import bench_multiview  # noqa: E402
import bench_twoview  # noqa: E402

from pipeline.layout import detect_layout  # noqa: E402
from pipeline.matchers import load_matcher  # noqa: E402
from pipeline.metrics.evaluate import evaluate  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop


def test_twoview_homography_with_sift_gives_positive_auc(pairs_data: Path) -> None:
    matcher = load_matcher("sift", max_size=1024, max_keypoints=4000)
    out = bench_twoview.evaluate_matcher(matcher, pairs_data, "homography")
    n_pairs = sum(1 for _ in open(pairs_data / "homography" / "pairs_gt.csv")) - 1
    assert out["kind"] == "homography"
    assert list(out["auc"]) == ["auc@3px", "auc@5px", "auc@10px"]
    values = list(out["auc"].values())
    assert all(0.0 <= v <= 1.0 for v in values), out["auc"]
    assert values == sorted(values), "AUC must not decrease with a larger threshold"
    assert out["auc"]["auc@10px"] > 0.0, out
    assert len(out["pairs"]) == n_pairs
    assert all(p["matches"] > 0 and p["time_s"] > 0 for p in out["pairs"])
    assert any(math.isfinite(p["error"]) and p["error"] < 10.0 for p in out["pairs"]), out["pairs"]
    assert out["mean_matches"] == pytest.approx(np.mean([p["matches"] for p in out["pairs"]]))
    table = bench_twoview.markdown({"sift": {"homography": out}}, {"topicfm": "weights not available"})
    assert "| sift |" in table and "weights not available" in table


@pytest.fixture(scope="module")
def synth6(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth6")
    make_scene(root, n_images=6, seed=0)
    return root


def _read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_pipeline_submission_writer_fills_unregistered_images_with_identity(synth6: Path, tmp_path: Path) -> None:
    layout = detect_layout(synth6, split="train")
    rows = layout.rows
    assert len(rows) == 6
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([1.5, -2.0, 0.25])
    poses = {(r.dataset, r.scene, r.name): (R, t) for r in rows[:4]}  # two images "unregistered"
    out = tmp_path / "sub.csv"
    write_submission(out, rows, poses)
    written = _read_rows(out)
    assert list(written[0]) == ["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"]
    assert [w["image_path"] for w in written] == [r.image_path for r in rows]
    assert all(w["image_path"] == f"synthetic/box-scene/images/{r.name}" for w, r in zip(written, rows))
    for w in written[:4]:
        assert np.allclose(np.array(w["rotation_matrix"].split(";"), float).reshape(3, 3), R)
        assert np.allclose(np.array(w["translation_vector"].split(";"), float), t)
    for w in written[4:]:
        assert np.allclose(np.array(w["rotation_matrix"].split(";"), float).reshape(3, 3), np.eye(3))
        assert np.allclose(np.array(w["translation_vector"].split(";"), float), 0.0)


def test_colmap_baseline_on_synthetic_scene_writes_every_row(synth6: Path, tmp_path: Path) -> None:
    layout = detect_layout(synth6, split="train")
    poses, results = bench_multiview.run_colmap(layout, tmp_path / "colmap", seed=0, num_threads=2)
    (res,) = results
    assert set(res.times) == {"extract", "match+verify", "mapping"}
    assert res.registered >= 3, res
    out = tmp_path / "sub.csv"
    write_submission(out, layout.rows, poses)
    written = _read_rows(out)
    identity = "1.0;0.0;0.0;0.0;1.0;0.0;0.0;0.0;1.0"
    assert sum(w["rotation_matrix"] != identity for w in written) == res.registered
    assert sorted(w["image_path"] for w in written) == sorted(r.image_path for r in layout.rows)
    score = evaluate(synth6 / "train" / "train_labels.csv", synth6 / "train" / "train_thresholds.csv", out,
                     metric="imc2023")
    assert score["mean"] > 0.5, score
