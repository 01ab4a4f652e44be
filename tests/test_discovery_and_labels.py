"""Kaggle inputs as competitors attach them: TopicFM weights anywhere under /kaggle/input (datasets, Kaggle
Models mounts, .ckpt or .safetensors) chosen by a printed rule, and labels where each competition puts them."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from pipeline.labels import find_labels, imc2024_thresholds
from pipeline.metrics.imc2024 import DEFAULT_THRESHOLDS, SCENE_THRESHOLDS
from pipeline.topicfm.discovery import RULE, discover


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"weights")
    return path


def test_weights_in_a_kaggle_models_mount_are_found_whatever_the_file_name(tmp_path: Path) -> None:
    models = _touch(tmp_path / "topicfm" / "pytorch" / "fast" / "1" / "model.ckpt")
    _touch(tmp_path / "other-model" / "pytorch" / "default" / "1" / "model.ckpt")  # not TopicFM
    found = discover([tmp_path], "fast")
    assert found.path == models and found.variant == "fast"
    assert [c.path for c in found.candidates] == [models]
    assert "chosen among" not in found.describe()  # one candidate: no rule to print


def test_the_rule_prefers_the_variant_then_the_newest_version_then_the_released_name(tmp_path: Path) -> None:
    plus = _touch(tmp_path / "topicfm-weights" / "topicfm_plus.ckpt")
    fast_v1 = _touch(tmp_path / "topicfm" / "pytorch" / "fast" / "1" / "topicfm_fast.safetensors")
    fast_v2 = _touch(tmp_path / "topicfm" / "pytorch" / "fast" / "2" / "weights.ckpt")
    found = discover([tmp_path], "fast")
    assert found.path == fast_v2 and found.variant == "fast"
    assert [c.path for c in found.candidates][:2] == [fast_v2, fast_v1]
    assert RULE in found.describe() and "3 candidates" in found.describe()
    wanted_plus = discover([tmp_path], "plus")
    assert wanted_plus.path == plus and wanted_plus.variant == "plus"
    (tmp_path / "topicfm-weights" / "topicfm_plus.ckpt").unlink()
    assert discover([tmp_path], "plus").path == fast_v2  # only fast left: taken, as fast
    assert discover([tmp_path], "plus").variant == "fast"


def test_released_names_and_suffixes_break_ties(tmp_path: Path) -> None:
    _touch(tmp_path / "a" / "topicfm_fast_copy.ckpt")
    released = _touch(tmp_path / "b" / "topicfm_fast.ckpt")
    safetensors = _touch(tmp_path / "c" / "topicfm_fast.safetensors")
    assert discover([tmp_path], "fast").path == released
    released.unlink()
    assert discover([tmp_path], "fast").path == safetensors  # same rank otherwise: .safetensors after .ckpt, short path


def test_no_weights_says_so(tmp_path: Path) -> None:
    found = discover([tmp_path, tmp_path / "absent"], "fast")
    assert found.path is None and "none found" in found.describe()


def _labels(path: Path, columns: list[str], rows: list[list[str]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows, columns=columns).to_csv(path, index=False)
    return path


def test_labels_are_found_where_each_competition_puts_them(tmp_path: Path) -> None:
    pose = ["1;0;0;0;1;0;0;0;1", "0;0;0"]
    # IMC2025: at the competition root (also accepted under train/)
    root25 = tmp_path / "imc2025"
    _labels(root25 / "train_labels.csv", ["dataset", "scene", "image", "rotation_matrix", "translation_vector"],
            [["d", "s", "a.png", *pose]])
    _labels(root25 / "train_thresholds.csv", ["dataset", "scene", "thresholds"], [["d", "s", "0.1;0.2;0.3"]])
    found = find_labels(root25, "imc2025")
    assert found is not None and found.labels == root25 / "train_labels.csv" and found.metrics == ("imc2025",)
    # IMC2024: no thresholds file, the metric code's values
    root24 = tmp_path / "imc2024"
    _labels(root24 / "train" / "train_labels.csv", ["dataset", "scene", "image_name", "rotation_matrix",
                                                    "translation_vector"],
            [["church", "church", "a.png", *pose], ["transp_obj_glass_cup", "transp_obj_glass_cup", "b.png", *pose],
             ["new-scene", "new-scene", "c.png", *pose]])
    found = find_labels(root24, "imc2024")
    assert found is not None and found.metrics == ("imc2024",)
    table = imc2024_thresholds(root24 / "train" / "train_labels.csv").set_index("scene")["thresholds"]
    assert table["church"] == ";".join(map(str, SCENE_THRESHOLDS["church"]))
    assert table["transp_obj_glass_cup"].startswith("0.0025;")
    assert table["new-scene"] == ";".join(map(str, DEFAULT_THRESHOLDS))
    # IMC2023: labels and thresholds under train/
    root23 = tmp_path / "imc2023"
    _labels(root23 / "train" / "train_labels.csv", ["dataset", "scene", "image_path", "rotation_matrix",
                                                    "translation_vector"], [["d", "s", "d/s/images/a.png", *pose]])
    _labels(root23 / "train" / "train_thresholds.csv", ["dataset", "scene", "rotation_thresholds_deg",
                                                        "translation_thresholds_m"], [["d", "s", "1;2", "0.1;0.2"]])
    found = find_labels(root23, "imc2023")
    assert found is not None and found.metrics == ("imc2023", "imc2024")
    assert find_labels(tmp_path / "nothing", "folder") is None


@pytest.mark.parametrize("scene", sorted(SCENE_THRESHOLDS))
def test_imc2024_thresholds_are_the_metric_codes(scene: str) -> None:
    values = SCENE_THRESHOLDS[scene]
    assert len(values) == 6 and list(values) == sorted(values)
    assert values[0] == (0.0025 if scene.startswith("transp_obj") else 0.025)
