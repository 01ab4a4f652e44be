"""End-to-end reconstruction on the synthetic scene and on a real shared scene, with SIFT."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.metrics.evaluate import evaluate
from pipeline.run.runner import run
from pipeline.synth import make_scene

pytestmark = pytest.mark.slow  # end-to-end: runs in CI, not in the fast loop

N_IMAGES = 8


def fast_config(*overrides: str) -> dict:
    """SIFT at the synthetic images' own size, few keypoints: seconds per scene."""
    return load_config("configs/fast_cpu.yaml", ["matcher.sift.max_keypoints=2000", *overrides])


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    make_scene(root, n_images=N_IMAGES, seed=0)
    return root


@pytest.fixture(scope="module")
def full_run(synth_root: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("run") / "submission.csv"
    summary = run(synth_root, out, fast_config(), work=out.parent / "work")
    return summary, out


def test_end_to_end_registers_every_image_with_high_maa(synth_root: Path, full_run) -> None:
    summary, out = full_run
    (scene,) = summary.scenes
    assert scene.error is None and not scene.problems
    assert scene.registered == N_IMAGES
    assert scene.model_dir and Path(scene.model_dir, "images.bin").exists()
    assert scene.pairs == N_IMAGES * (N_IMAGES - 1) // 2
    assert scene.pairs_verified >= N_IMAGES - 1
    labels = synth_root / "train" / "train_labels.csv"
    thresholds = synth_root / "train" / "train_thresholds.csv"
    result = evaluate(labels, thresholds, out, metric="imc2023")
    assert result["mean"] >= 0.9, result
    assert evaluate(labels, thresholds, out, metric="imc2024")["mean"] >= 0.9
    lines = out.read_text().splitlines()
    assert lines[0] == "image_path,dataset,scene,rotation_matrix,translation_vector"
    assert len(lines) == 1 + N_IMAGES


def test_every_stage_leaves_its_file(full_run) -> None:
    summary, out = full_run
    work = out.parent / "work" / "synthetic" / "box-scene"
    for name in ("images.json", "pairs.txt", "keypoints.h5", "verified.h5", "database.db", "sparse/0/images.bin"):
        assert (work / name).exists(), name
    assert (work / "matches.h5").is_file()
    assert (out.parent / "work" / "config.yaml").exists()
    assert (out.parent / "work" / "summary.json").exists()


def test_resume_after_matching_gives_same_submission_without_rematching(synth_root: Path, full_run, tmp_path: Path) -> None:
    _, reference = full_run
    out, work = tmp_path / "sub.csv", tmp_path / "work"
    first = run(synth_root, out, fast_config(), work=work, stop_after="matches")
    assert first.scenes[0].status["matches"] == "computed"
    assert first.scenes[0].registered == 0
    matches_file = work / "synthetic" / "box-scene" / "matches.h5"
    mtime = matches_file.stat().st_mtime_ns
    second = run(synth_root, out, fast_config(), work=work)
    assert second.scenes[0].status["matches"] == "cached"
    assert second.scenes[0].status["keypoints"] == "computed"
    assert matches_file.stat().st_mtime_ns == mtime
    assert out.read_bytes() == reference.read_bytes()
    third = run(synth_root, out, fast_config(), work=work)
    assert set(third.scenes[0].status.values()) == {"cached"}


def test_two_runs_give_byte_identical_submissions(synth_root: Path, full_run, tmp_path: Path) -> None:
    _, reference = full_run
    out = tmp_path / "again.csv"
    run(synth_root, out, fast_config(), work=tmp_path / "work")
    assert out.read_bytes() == reference.read_bytes()


def test_changed_setting_reruns_downstream_stages_only(synth_root: Path, full_run, tmp_path: Path) -> None:
    _, reference = full_run
    work = reference.parent / "work"
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    summary = run(synth_root, tmp_path / "sub.csv", fast_config("verification.threshold_px=1.5"), work=copy)
    status = summary.scenes[0].status
    assert status["matches"] == "cached" and status["keypoints"] == "cached"
    assert status["verification"] == "computed" and status["mapping"] == "computed"


def test_fountain_p11_all_images_registered_with_sift(imc_train: Path, tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "train").symlink_to(imc_train)
    config = load_config("configs/fast_cpu.yaml", ["matcher.sift.max_size=1024", "matcher.sift.max_keypoints=4000"])
    out = tmp_path / "sub.csv"
    summary = run(data, out, config, work=tmp_path / "work", scenes=["strecha/fountain-P11"])
    (scene,) = summary.scenes
    assert scene.registered == 11, scene
    result = evaluate(imc_train / "train_labels.csv", imc_train / "train_thresholds.csv", out, metric="imc2023", allow_missing=True)
    assert result["scenes"]["strecha/fountain-P11"] >= 0.8


def test_readme_main_command_without_data_uses_the_embedded_scene(tmp_path: Path, capsys) -> None:
    from pipeline.cli import main

    out = tmp_path / "submission.csv"
    code = main(["reconstruct", "--out", str(out), "--work", str(tmp_path / "work"), "--config", "configs/fast_cpu.yaml",
                 "--set", "matcher.sift.max_keypoints=2000"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| synthetic/box-scene | 12 |" in printed and "12/12" in printed
    assert "mAA imc2023" in printed
    assert (tmp_path / "work" / "synthetic-data" / "train" / "train_labels.csv").exists()
    assert len(out.read_text().splitlines()) == 13


def test_missing_topicfm_weights_fall_back_to_sift_loudly(synth_root: Path, tmp_path: Path, caplog) -> None:
    from pipeline.cli import main
    from pipeline.config import with_values

    missing = tmp_path / "nowhere" / "topicfm_fast.ckpt"
    # as a config file names them (the default one, or kaggle.yaml without the weights attached): SIFT instead
    config = with_values(load_config(None, ["matcher.sift.max_keypoints=1000", "matcher.sift.max_size=640"]),
                         {"matcher.topicfm.weights": str(missing)})
    assert config["matcher"]["name"] == "topicfm"
    with caplog.at_level("WARNING"):
        summary = run(synth_root, tmp_path / "s.csv", config, work=tmp_path / "work", stop_after="matches")
    assert summary.matcher == "sift"
    assert str(missing) in summary.matcher_fallback and "matcher.topicfm.weights" in summary.matcher_fallback
    assert sum(str(missing) in r.message for r in caplog.records if r.levelname == "WARNING") == 1
    assert (tmp_path / "work" / "synthetic" / "box-scene" / "matches.h5").is_file()
    import json

    recorded = json.loads((tmp_path / "work" / "summary.json").read_text())
    assert recorded["matcher_fallback"] == summary.matcher_fallback
    # asked for on the command line: one line naming the file, exit 2, nothing matched
    for asked in (["--matcher", "topicfm", "--set", f"matcher.topicfm.weights={missing}"],
                  ["--set", f"matcher.topicfm.weights={missing}"]):
        caplog.clear()
        assert main(["reconstruct", str(synth_root), *asked, "--work", str(tmp_path / "asked")]) == 2
        assert f"TopicFM weights not found at '{missing}'" in caplog.text
        assert not list((tmp_path / "asked").rglob("matches.h5"))


def test_a_scene_under_other_names_reuses_the_outputs_of_the_same_images(synth_root: Path, full_run) -> None:
    """The photos command on the image folder of a scene a competition run just reconstructed, in the same work
    folder: every stage's key is the same (content, not names), so each output is copied, none computed."""
    summary, out = full_run
    work = out.parent / "work"
    folder = synth_root / "train" / "synthetic" / "box-scene" / "images"
    again = run(folder, out.parent / "photos.csv", fast_config(), work=work)
    (scene,) = again.scenes
    assert scene.key != summary.scenes[0].key and scene.status.pop("images") == "computed"  # surveyed on every run
    assert set(scene.status.values()) == {"cached"}, scene.status
    assert scene.registered == summary.scenes[0].registered == N_IMAGES
    first = work / "synthetic" / "box-scene" / "sparse" / "0" / "images.bin"
    copies = [p for p in work.rglob("sparse/0/images.bin") if p != first]
    assert copies and all(p.read_bytes() == first.read_bytes() for p in copies)


def test_global_mapping_and_shared_camera_options(synth_root: Path, full_run, tmp_path: Path) -> None:
    import pycolmap

    _, reference = full_run
    copy = tmp_path / "work"
    shutil.copytree(reference.parent / "work", copy)
    summary = run(synth_root, tmp_path / "g.csv", fast_config("mapping.method=global", "cameras.mode=per_size"), work=copy)
    (scene,) = summary.scenes
    assert scene.status["verification"] == "cached" and scene.status["database"] == "computed"
    assert scene.registered == N_IMAGES
    with pycolmap.Database.open(str(copy / "synthetic" / "box-scene" / "database.db")) as db:
        assert db.num_cameras() == 1 and db.num_images() == N_IMAGES
    labels = synth_root / "train" / "train_labels.csv"
    assert evaluate(labels, synth_root / "train" / "train_thresholds.csv", tmp_path / "g.csv")["mean"] >= 0.9
