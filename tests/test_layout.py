"""Input layout detection: IMC2023, IMC2024, a plain folder, and the layouts we refuse clearly."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.layout import LayoutError, detect_layout


def _img(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((16, 16), 128, np.uint8))


def test_imc2023(tmp_path: Path) -> None:
    for scene in ("a", "b"):
        for i in range(2):
            _img(tmp_path / "train" / "ds" / scene / "images" / f"{i}.png")
    layout = detect_layout(tmp_path)
    assert layout.kind == "imc2023" and layout.split == "train"
    assert [s.key for s in layout.scenes] == ["ds/a", "ds/b"]
    assert layout.rows[0].image_path == "ds/a/images/0.png"


def test_imc2024_dataset_is_scene(tmp_path: Path) -> None:
    _img(tmp_path / "test" / "church" / "images" / "x.png")
    _img(tmp_path / "test" / "church" / "images" / "y.png")
    layout = detect_layout(tmp_path)
    assert layout.kind == "imc2024" and layout.split == "test"
    (scene,) = layout.scenes
    assert (scene.dataset, scene.scene) == ("church", "church")
    assert layout.rows[1].image_path == "test/church/images/y.png"


def test_plain_folder(tmp_path: Path) -> None:
    _img(tmp_path / "photos" / "a.jpg")
    _img(tmp_path / "photos" / "b.jpg")
    layout = detect_layout(tmp_path / "photos")
    assert layout.kind == "folder"
    assert [r.image_path for r in layout.rows] == ["a.jpg", "b.jpg"]
    assert layout.scenes[0].key == "photos/photos"


def test_folder_with_an_images_subfolder(tmp_path: Path) -> None:
    _img(tmp_path / "scene" / "images" / "a.jpg")
    _img(tmp_path / "scene" / "images" / "b.jpg")
    for root in (tmp_path / "scene", tmp_path / "scene" / "images"):
        layout = detect_layout(root)
        assert layout.kind == "folder" and [r.name for r in layout.rows] == ["a.jpg", "b.jpg"], root
        assert layout.scenes[0].image_dir == tmp_path / "scene" / "images"
        assert not layout.scenes[0].problems


def test_imc2025_flat_layout_is_left_to_the_imc2025_package(tmp_path: Path) -> None:
    _img(tmp_path / "train" / "amy_gardens" / "a.png")
    with pytest.raises(LayoutError, match="IMC2025 layout.*reconstructed by pipeline.imc2025"):
        detect_layout(tmp_path)


def test_no_layout_says_what_was_expected(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(LayoutError, match="no supported layout found"):
        detect_layout(tmp_path)


def test_scene_filter(tmp_path: Path) -> None:
    for scene in ("a", "b"):
        _img(tmp_path / "train" / "ds" / scene / "images" / "0.png")
    layout = detect_layout(tmp_path, scenes=["ds/b"])
    assert [s.key for s in layout.scenes] == ["ds/b"] and len(layout.rows) == 1
    with pytest.raises(LayoutError, match="unknown scene"):
        detect_layout(tmp_path, scenes=["ds/zzz"])


def test_a_file_an_empty_folder_and_a_missing_one_are_each_named(tmp_path: Path) -> None:
    photo = tmp_path / "photo.jpg"
    photo.write_bytes(b"not a folder")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LayoutError, match="photo.jpg: is a file; give the folder"):
        detect_layout(photo)
    with pytest.raises(LayoutError, match="empty: the folder is empty"):
        detect_layout(tmp_path / "empty")
    with pytest.raises(LayoutError, match="nowhere: input folder does not exist"):
        detect_layout(tmp_path / "nowhere")
    from pipeline.cli import main

    assert main(["reconstruct", str(photo), "--work", str(tmp_path / "w")]) == 2
