"""IMC2025 end to end: flat mixed folders are clustered by reconstruction and written in the IMC2025 format."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import load_config
from pipeline.imc2025 import IMC2025_COLUMNS, OUTLIERS, cluster_models, detect_imc2025, graph_components
from pipeline.imc2025.picture import draw_cluster_graph, draw_dataset_graph
from pipeline.imc2025.submission import NAN_ROTATION, NAN_TRANSLATION, submission_rows
from pipeline.layout import LayoutError, imc2025_split
from pipeline.metrics.evaluate import evaluate
from pipeline.pairing.similarity import pairs_from_similarity
from pipeline.run.datasets import dataset_config
from pipeline.synth import make_imc2025

FAST = ["--config", "configs/fast_cpu.yaml", "--matcher", "sift",
        "--set", "matcher.sift.max_keypoints=1000", "--set", "pairs.retrieval.top_k=5",
        "--set", "pairs.retrieval.min_pairs_per_image=4", "--set", "pairs.retrieval.max_size=320",
        "--set", "pairs.retrieval.max_keypoints=600"]
N_SCENES, N_DISTRACTORS, PER_SCENE = 3, 5, 8


def _img(path: Path, value: int = 128) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((32, 32), value, np.uint8))


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _reconstruct(data: Path, out: Path, work: Path, *extra: str) -> int:
    return main(["reconstruct", "--data", str(data), "--out", str(out), "--work", str(work), *FAST, *extra])


def _one_line_errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The warning and error messages logged, checking none spans lines or carries a traceback."""
    messages = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not any("\n" in m or "Traceback" in m for m in messages), messages
    return messages


# ---------------------------------------------------------------- layout
def test_flat_folders_without_sample_submission_list_every_image(tmp_path: Path) -> None:
    for dataset, names in (("b_set", ["2.png", "1.png"]), ("a_set", ["z.jpg"])):
        for name in names:
            _img(tmp_path / "train" / dataset / name)
    assert imc2025_split(tmp_path) == "train"
    layout = detect_imc2025(tmp_path)
    assert layout.split == "train" and layout.sample_submission is None
    assert [d.dataset for d in layout.datasets] == ["a_set", "b_set"]
    assert [(r.image_id, r.dataset, r.image) for r in layout.rows] == [
        ("a_set_z.jpg", "a_set", "z.jpg"), ("b_set_1.png", "b_set", "1.png"), ("b_set_2.png", "b_set", "2.png")]
    assert layout.datasets[1].names == ["1.png", "2.png"] and not layout.datasets[1].problems
    assert [r.image for r in detect_imc2025(tmp_path, datasets=["b_set"]).rows] == ["1.png", "2.png"]
    with pytest.raises(LayoutError, match="unknown dataset"):
        detect_imc2025(tmp_path, datasets=["nope"])


def test_sample_submission_decides_rows_order_and_split(tmp_path: Path) -> None:
    for name in ("a.png", "b.png"):
        _img(tmp_path / "test" / "ds" / name)
    _img(tmp_path / "train" / "other" / "x.png")
    (tmp_path / "sample_submission.csv").write_text(
        "image_id,dataset,scene,image,rotation_matrix,translation_vector\n"
        "id-b,ds,cluster0,b.png,1;0;0;0;1;0;0;0;1,0;0;0\n"
        "id-gone,ds,cluster0,gone.png,1;0;0;0;1;0;0;0;1,0;0;0\n"
        "id-a,ds,cluster0,a.png,1;0;0;0;1;0;0;0;1,0;0;0\n"
        "id-ghost,ghost,cluster0,g.png,1;0;0;0;1;0;0;0;1,0;0;0\n")
    assert imc2025_split(tmp_path) == "test"
    layout = detect_imc2025(tmp_path)
    assert layout.split == "test" and layout.sample_submission is not None
    assert [r.image_id for r in layout.rows] == ["id-b", "id-gone", "id-a", "id-ghost"]
    ds, ghost = layout.datasets
    assert ds.names == ["a.png", "b.png"]
    assert len(ds.problems) == 1 and "gone.png" in ds.problems[0] and "not there" in ds.problems[0]
    assert ghost.names == [] and "does not exist" in ghost.problems[0]


def test_other_layouts_are_not_imc2025_and_bad_samples_are_clear_errors(tmp_path: Path) -> None:
    _img(tmp_path / "imc2023" / "train" / "ds" / "scene" / "images" / "a.png")
    assert imc2025_split(tmp_path / "imc2023") is None
    _img(tmp_path / "plain" / "a.png")
    assert imc2025_split(tmp_path / "plain") is None
    _img(tmp_path / "flat" / "train" / "ds" / "a.png")
    sample = tmp_path / "flat" / "sample_submission.csv"
    sample.write_text("image_path,dataset,scene,rotation_matrix,translation_vector\nds/a.png,ds,s,1,0\n")
    with pytest.raises(LayoutError, match="IMC2023/2024 sample submission.*missing column.*image_id"):
        detect_imc2025(tmp_path / "flat")
    sample.write_text("image_id,dataset,scene,image,rotation_matrix,translation_vector\nx,ds,s,,1,0\n")
    with pytest.raises(LayoutError, match="line 2 has an empty"):
        detect_imc2025(tmp_path / "flat")


# ---------------------------------------------------------------- clustering, pairs, submission, picture
def _pose(x: float) -> tuple[np.ndarray, np.ndarray]:
    return np.eye(3), np.array([x, 0.0, 0.0])


def test_each_image_goes_to_the_largest_model_and_small_clusters_are_outliers() -> None:
    small = {"b": _pose(9), "c": _pose(9), "x": _pose(9)}
    large = {n: _pose(i) for i, n in enumerate("abcde")}
    other = {n: _pose(1) for n in "pqrs"}
    tiny = {n: _pose(2) for n in "uv"}
    c = cluster_models(list("abcdepqrsuvxyz"), [small, other, tiny, large], min_cluster_size=3)
    assert c.clusters == [list("abcde"), list("pqrs")]
    assert c.outliers == list("uvxyz")  # x: only model left with 1 image; u, v: below the minimum; y, z: no model
    assert c.poses["b"][1][0] == 1.0  # the pose of the model it was assigned to
    assert c.labels()["a"] == "cluster0" and c.labels()["s"] == "cluster1" and c.labels()["y"] == OUTLIERS
    tie = cluster_models(list("abcd"), [{n: _pose(0) for n in "cd"}, {n: _pose(0) for n in "ab"}], 2)
    assert tie.clusters == [["a", "b"], ["c", "d"]]  # equal sizes: smallest image name first


def test_graph_components_use_only_strong_edges() -> None:
    edges = {("a", "b"): 40, ("b", "c"): 20, ("c", "d"): 5, ("e", "f"): 30}
    assert graph_components("abcdefg", edges, 15) == [["a", "b", "c"], ["e", "f"], ["d"], ["g"]]


def test_retrieval_connect_flag_keeps_or_joins_separate_groups() -> None:
    sim = np.kron(np.eye(2), np.ones((3, 3))) * 0.9 + 0.05
    names = list("abcdef")
    assert not [p for p in pairs_from_similarity(names, sim, top_k=2, connect=False) if (p[0] < "d") != (p[1] < "d")]
    assert len([p for p in pairs_from_similarity(names, sim, top_k=2) if (p[0] < "d") != (p[1] < "d")]) == 1


def test_the_imc2025_profile_applies_where_the_config_keeps_the_defaults() -> None:
    config = load_config(None, ["mapping.multiple_models=false"])  # a default the profile also sets
    conf = dataset_config(config)
    assert conf["pairs"]["retrieval"]["connect"] is False and config["pairs"]["retrieval"]["connect"] is True
    assert conf["mapping"]["multiple_models"] is False  # set by the user: kept
    assert dataset_config(load_config(None, []))["mapping"]["multiple_models"] is True
    assert dataset_config(load_config(None, ["mapping.min_model_size=4"]))["mapping"]["min_model_size"] == 4
    # scenes get the relaxed mapping pass, mixed IMC2025 folders do not (tests/test_mapping_robust.py says why)
    assert config["mapping"]["relaxed_pass"] is True and conf["mapping"]["relaxed_pass"] is False


def test_submission_rows_write_nan_for_outliers_and_every_row(tmp_path: Path) -> None:
    _img(tmp_path / "train" / "ds" / "a.png")
    _img(tmp_path / "train" / "ds" / "b.png")
    rows = detect_imc2025(tmp_path).rows
    out = submission_rows(rows, {("ds", "a.png"): ("cluster0", _pose(0.5))})
    assert out[0][:4] == ["ds_a.png", "ds", "cluster0", "a.png"] and out[0][5] == "0.5;0.0;0.0"
    assert out[1] == ["ds_b.png", "ds", OUTLIERS, "b.png", NAN_ROTATION, NAN_TRANSLATION]
    assert NAN_ROTATION.split(";") == ["nan"] * 9 and NAN_TRANSLATION.split(";") == ["nan"] * 3


def test_cluster_picture_writes_a_png(tmp_path: Path) -> None:
    labels = {"a": "cluster0", "b": "cluster0", "c": "cluster0", "d": "cluster1", "e": "cluster1", "f": OUTLIERS}
    edges = {("a", "b"): 200, ("b", "c"): 50, ("d", "e"): 80, ("c", "f"): 16}
    out = draw_cluster_graph(edges, labels, tmp_path / "graph.png")
    assert out == tmp_path / "graph.png" and cv2.imread(str(out)).shape[0] > 100


# ---------------------------------------------------------------- end to end on the synthetic IMC2025 set
@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory):
    return make_imc2025(tmp_path_factory.mktemp("imc2025"), n_scenes=N_SCENES, n_distractors=N_DISTRACTORS,
                        images_per_scene=PER_SCENE, seed=0, size=(320, 240))


@pytest.fixture(scope="module")
def first_run(synth, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    folder = tmp_path_factory.mktemp("run")
    out, work = folder / "submission.csv", folder / "work"
    assert _reconstruct(synth.root, out, work) == 0
    return out, work, out.read_text()


def _clusters(path: Path) -> dict[str, str]:
    return {r["image"]: r["scene"] for r in _rows(path)}


@pytest.mark.slow
def test_every_scene_is_one_cluster_and_every_distractor_an_outlier(synth, first_run) -> None:
    out, _, _ = first_run
    rows = _rows(out)
    assert list(rows[0]) == IMC2025_COLUMNS and len(rows) == N_SCENES * PER_SCENE + N_DISTRACTORS
    labels = _clusters(out)
    found = {scene: {labels[n] for n in gt.names} for scene, gt in synth.scenes.items()}
    assert all(len(v) == 1 for v in found.values()), found
    assert len({next(iter(v)) for v in found.values()}) == N_SCENES and OUTLIERS not in set().union(*found.values())
    assert {labels[n] for n in synth.outliers} == {OUTLIERS}
    assert {labels[n] for n in synth.scenes["scene0"].names} <= {"cluster0", "cluster1", "cluster2"}
    for r in rows:
        if r["scene"] == OUTLIERS:
            assert (r["rotation_matrix"], r["translation_vector"]) == (NAN_ROTATION, NAN_TRANSLATION)
        else:
            assert np.isfinite(np.array(r["rotation_matrix"].split(";"), float)).all()


@pytest.mark.slow
def test_evaluate_command_scores_the_submission(synth, first_run, tmp_path: Path, capsys) -> None:
    out, _, _ = first_run
    scores = tmp_path / "scores.json"
    code = main(["evaluate", "--metric", "imc2025", "--labels", str(synth.labels_csv), "--thresholds",
                 str(synth.thresholds_csv), "--submission", str(out), "--json", str(scores)])
    assert code == 0 and "clusterness 1.0000" in capsys.readouterr().out
    result = json.loads(scores.read_text())
    assert result["mean"] >= 0.9 and result["clusterness"]["synthetic"] == 1.0, result


@pytest.mark.slow
def test_two_runs_are_byte_identical_and_a_rerun_reuses_every_stage(synth, first_run, tmp_path: Path, capsys) -> None:
    out, work, text = first_run
    assert _reconstruct(synth.root, tmp_path / "again.csv", tmp_path / "work") == 0
    assert (tmp_path / "again.csv").read_text() == text
    assert _reconstruct(synth.root, out, work) == 0
    printed = capsys.readouterr().out
    assert "| synthetic | 29 |" in printed and "| synthetic | 1.0000 |" in printed  # table, then the IMC2025 score
    assert out.read_text() == text
    (dataset,) = json.loads((work / "summary.json").read_text())["datasets"]
    assert len(dataset["scenes"]) == 1 + N_SCENES  # the whole dataset up to verification, then each scene's component
    assert {v for s in dataset["scenes"] for v in s["status"].values()} == {"cached"}


@pytest.mark.slow
def test_one_scene_path_gives_the_same_clusters(synth, first_run, tmp_path: Path) -> None:
    out, work, _ = first_run
    (dataset,) = json.loads((work / "summary.json").read_text())["datasets"]
    assert dataset["components"] == N_SCENES + N_DISTRACTORS and dataset["clusters"] == [PER_SCENE] * N_SCENES
    assert "mapping" not in dataset["scenes"][0]["status"]  # split_components (the default) maps each component
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    whole = tmp_path / "whole.csv"
    assert _reconstruct(synth.root, whole, copy, "--set", "imc2025.split_components=false") == 0
    (dataset,) = json.loads((copy / "summary.json").read_text())["datasets"]
    assert dataset["scenes"][0]["status"]["verification"] == "cached" and dataset["scenes"][0]["status"]["mapping"] == "computed"
    assert dataset["components"] is None and dataset["clusters"] == [PER_SCENE] * N_SCENES
    first, second = _clusters(out), _clusters(whole)
    partition = {frozenset(n for n in first if first[n] == c) for c in set(first.values())}
    assert partition == {frozenset(n for n in second if second[n] == c) for c in set(second.values())}
    result = evaluate(synth.labels_csv, synth.thresholds_csv, whole, metric="imc2025")
    assert result["mean"] >= 0.9, result
    picture = draw_dataset_graph(copy / "synthetic", second, tmp_path / "graph.png")
    assert cv2.imread(str(picture)) is not None


@pytest.mark.slow
def test_a_run_stopped_early_keeps_the_earlier_clusters(synth, first_run, tmp_path: Path, caplog) -> None:
    out, work, text = first_run
    shutil.copytree(work, tmp_path / "work")
    earlier = tmp_path / "sub.csv"
    earlier.write_text(text)
    with caplog.at_level(logging.WARNING):
        assert _reconstruct(synth.root, earlier, tmp_path / "work", "--stop-after", "pairs") == 0
    assert earlier.read_text() == text
    assert any("was not finished: keeping its 24 row(s)" in m for m in _one_line_errors(caplog))


# ---------------------------------------------------------------- bad input
@pytest.mark.slow
def test_a_flat_folder_with_one_image_writes_its_row(synth, tmp_path: Path, caplog) -> None:
    folder = tmp_path / "data" / "train" / "solo"
    folder.mkdir(parents=True)
    shutil.copy(synth.image_dir / synth.scenes["scene0"].names[0], folder / "only.png")
    out = tmp_path / "sub.csv"
    with caplog.at_level(logging.INFO):
        assert _reconstruct(tmp_path / "data", out, tmp_path / "work") == 0
    assert _rows(out) == [{"image_id": "solo_only.png", "dataset": "solo", "scene": OUTLIERS, "image": "only.png",
                           "rotation_matrix": NAN_ROTATION, "translation_vector": NAN_TRANSLATION}]
    assert any("1 usable image(s)" in m for m in _one_line_errors(caplog))


@pytest.mark.slow
def test_a_dataset_of_only_distractors_is_all_outliers(tmp_path: Path, caplog) -> None:
    data = make_imc2025(tmp_path / "data", n_scenes=1, n_distractors=6, images_per_scene=2, seed=1, size=(320, 240))
    for name in data.scenes["scene0"].names:
        (data.image_dir / name).unlink()
    out = tmp_path / "sub.csv"
    with caplog.at_level(logging.INFO):
        assert _reconstruct(data.root, out, tmp_path / "work") == 0
    rows = _rows(out)
    assert sorted(r["image"] for r in rows) == sorted(data.outliers)
    assert {r["scene"] for r in rows} == {OUTLIERS}
    _one_line_errors(caplog)


@pytest.mark.slow
def test_sample_submission_with_unknown_images_keeps_every_row(synth, first_run, tmp_path: Path, caplog) -> None:
    _, work, _ = first_run
    root = tmp_path / "data"
    shutil.copytree(synth.image_dir, root / "train" / "synthetic")
    names = sorted(synth.labels, reverse=True)
    lines = ["image_id,dataset,scene,image,rotation_matrix,translation_vector"]
    lines += [f"id{i},synthetic,x,{n},0,0" for i, n in enumerate([names[0], "missing.png", *names[1:]])]
    lines += ["idghost,ghost,x,ghost.png,0,0"]
    (root / "sample_submission.csv").write_text("\n".join(lines) + "\n")
    shutil.copytree(work, tmp_path / "work")  # same images and settings: every stage is reused
    out = tmp_path / "sub.csv"
    with caplog.at_level(logging.INFO):
        assert _reconstruct(root, out, tmp_path / "work") == 0
    rows = _rows(out)
    assert [r["image_id"] for r in rows] == [line.split(",")[0] for line in lines[1:]]
    by_image = {r["image"]: r for r in rows}
    for unknown in ("missing.png", "ghost.png"):
        assert by_image[unknown]["scene"] == OUTLIERS and by_image[unknown]["rotation_matrix"] == NAN_ROTATION
    assert by_image[synth.scenes["scene1"].names[0]]["scene"] != OUTLIERS
    messages = _one_line_errors(caplog)
    assert any("missing.png" in m and "not there" in m for m in messages)
    assert any("ghost" in m and "does not exist" in m for m in messages)
    first = _clusters(first_run[0])
    assert all(by_image[n]["scene"] == first[n] for n in synth.labels)  # the cached run's clusters


def test_a_malformed_sample_submission_exits_2_with_one_line(tmp_path: Path, caplog) -> None:
    _img(tmp_path / "train" / "ds" / "a.png")
    (tmp_path / "sample_submission.csv").write_text("image_id,dataset,scene\nx,ds,s\n")
    with caplog.at_level(logging.ERROR):
        assert _reconstruct(tmp_path, tmp_path / "o.csv", tmp_path / "work") == 2
    (message,) = _one_line_errors(caplog)
    assert "sample_submission.csv" in message and "missing column(s) image" in message
