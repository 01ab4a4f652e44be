"""Finding the scenes of an input folder: Kaggle IMC2023 / IMC2024 layouts or a plain folder of images.
IMC2025 flat folders are recognised here (``imc2025_split``) and read by :mod:`pipeline.imc2025.layout`.

The result lists every scene with its image folder and the submission rows it must produce; when
``DIR/sample_submission.csv`` exists it decides the rows and their order.
"""

from __future__ import annotations

import csv
import logging
import os
import unicodedata
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.infra.failures import InputError
from pipeline.infra.paths import UnsafePathError, check_name
from pipeline.io.images import IMAGE_EXTENSIONS, list_images
from pipeline.io.limits import MAX_TABLE_BYTES, open_text

logger = logging.getLogger(__name__)

SUBMISSION_COLUMNS = ["image_path", "dataset", "scene", "rotation_matrix", "translation_vector"]


class LayoutError(InputError):
    """The input folder matches no supported layout, or its sample_submission.csv is malformed."""


@dataclass(frozen=True)
class Row:
    """One expected submission row: its ``image_path`` as written, and the image file it names."""

    image_path: str
    dataset: str
    scene: str
    name: str  # file name inside the scene's images/ folder


@dataclass
class SceneInput:
    """One scene to reconstruct: where its images are and which rows it owes the submission."""

    dataset: str
    scene: str
    image_dir: Path
    rows: list[Row] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        """``dataset/scene``, as used by ``--scenes`` and in summaries."""
        return f"{self.dataset}/{self.scene}"

    @property
    def names(self) -> list[str]:
        """Image file names to reconstruct (every file found, plus rows naming missing files)."""
        return sorted({r.name for r in self.rows})


@dataclass
class DataLayout:
    """What ``detect_layout`` found: the layout kind, the split used, scenes and rows in order."""

    kind: str  # "imc2023" | "imc2024" | "folder"
    root: Path
    split: str | None
    scenes: list[SceneInput]
    rows: list[Row]
    sample_submission: Path | None = None
    all_rows: list[Row] = field(default_factory=list)  # every scene's rows, before a ``scenes`` selection

    def describe(self) -> str:
        """A one-line description for the log."""
        where = f"{self.root}/{self.split}" if self.split else str(self.root)
        src = f", rows from {self.sample_submission.name}" if self.sample_submission else ""
        images = len({(r.dataset, r.scene, r.name) for r in self.rows})
        rows = f" in {len(self.rows)} rows" if len(self.rows) != images else ""
        return f"{self.kind} layout in {where}: {len(self.scenes)} scene(s), {images} image(s){rows}{src}"


def _has_images(folder: Path) -> bool:
    return folder.is_dir() and any(p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS for p in folder.iterdir())


def _subdirs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))


def _split_kind(split_dir: Path) -> str | None:
    """Classify a train/ or test/ folder: imc2024 (scene/images), imc2023 (dataset/scene/images), imc2025 (flat)."""
    children = _subdirs(split_dir)
    if any((c / "images").is_dir() for c in children):
        return "imc2024"
    if any((g / "images").is_dir() for c in children for g in _subdirs(c)):
        return "imc2023"
    if any(_has_images(c) for c in children):
        return "imc2025"
    return None


def _scene_dirs(split_dir: Path, kind: str) -> list[tuple[str, str, Path]]:
    if kind == "imc2024":
        return [(c.name, c.name, c) for c in _subdirs(split_dir)]
    return [(d.name, s.name, s) for d in _subdirs(split_dir) for s in _subdirs(d)]


def image_name(image_path: str) -> str:
    """The file name an ``image_path`` / ``image`` value of a submission names (its last component)."""
    return Path(image_path).name


def nfc(name: str) -> str:
    """``name`` in Unicode normal form C (how names from CSVs and from folders are compared)."""
    return name if name.isascii() else unicodedata.normalize("NFC", name)


def spellings(names: Iterable[str]) -> dict[str, str]:
    """NFC form -> the spelling on disk, for the names of a folder's entries: a CSV that spells an accent
    one way (NFC, as most do) finds files stored the other way (NFD, as macOS writes them)."""
    return {nfc(n): n for n in sorted(names, reverse=True)}


def on_disk(name: str, found: dict[str, str], exact: set[str] | frozenset[str] = frozenset()) -> str:
    """The disk spelling of ``name`` (itself when it is there as given, or when no entry matches it)."""
    return name if name in exact else found.get(nfc(name), name)


def read_csv_rows(path: Path, columns: Sequence[str], what: str, check_header: Callable[[list[str]], None],
                  names: dict[str, Callable[[str], str]] | None = None) -> list[list[str]]:
    """The stripped values of ``columns`` in every row of a CSV (``what`` names the file kind in errors).

    ``check_header`` gets the header's columns and raises for a wrong one. ``names`` maps the columns
    that become path components (dataset, scene, image file) to the component they give; each must be
    a plain name (:func:`pipeline.infra.paths.check_name`: no separator, not ``..``, at most 255 bytes), so no
    row can point outside the data or work folder. A LayoutError names the file and the line for an
    empty value or such a name, a file that is not UTF-8 text (a byte-order mark is accepted), a CSV
    syntax error, or a header with no rows.
    """
    try:
        with open_text(path, MAX_TABLE_BYTES, what) as fh:
            reader = csv.DictReader(fh)
            check_header(list(reader.fieldnames or []))
            rows = []
            for rec in reader:
                lineno = reader.line_num
                values = [(rec.get(c) or "").strip() for c in columns]
                if not all(values):
                    raise LayoutError(f"{path}: malformed {what}: line {lineno} has an empty "
                                      f"{', '.join(columns[:-1])} or {columns[-1]}")
                for column, component in (names or {}).items():
                    check_name(component(values[columns.index(column)]), f"{path}: line {lineno}: {column}")
                rows.append(values)
    except UnsafePathError as exc:
        raise LayoutError(f"{exc}; such a row would read or write outside the data and work folders") from None
    except InputError as exc:
        raise LayoutError(str(exc)) from None
    except UnicodeDecodeError:
        raise LayoutError(f"{path}: malformed {what}: not a UTF-8 text CSV") from None
    except csv.Error as exc:
        raise LayoutError(f"{path}: malformed {what}: {exc}") from None
    if not rows:
        raise LayoutError(f"{path}: {what} has a header but no rows")
    return rows


def read_sample_submission(path: Path) -> list[tuple[str, str, str]]:
    """Read (image_path, dataset, scene) rows of an IMC2023/2024 sample_submission.csv, checking its columns."""

    def check_header(columns: list[str]) -> None:
        if "image_id" in columns and "image" in columns:
            raise LayoutError(f"{path}: this is an IMC2025 sample submission (image_id, image columns), but the images "
                              "are not in the IMC2025 layout (train/ or test/<dataset>/<images>)")
        missing = [c for c in ("image_path", "dataset", "scene") if c not in columns]
        if missing:
            raise LayoutError(
                f"{path}: malformed sample submission: missing column(s) {', '.join(missing)}; "
                f"found {', '.join(columns) or 'no header'}; expected {','.join(SUBMISSION_COLUMNS)}"
            )

    rows = [tuple(r) for r in read_csv_rows(path, ("image_path", "dataset", "scene"), "sample submission", check_header,
                                            names={"image_path": image_name, "dataset": str, "scene": str})]
    first_line: dict[tuple[str, str, str], int] = {}
    repeats = []
    for lineno, row in enumerate(rows, start=2):
        if row in first_line:
            repeats.append((lineno, first_line[row], row[0]))
        first_line.setdefault(row, lineno)
    if repeats:
        line, original, image = repeats[0]
        logger.warning("%s: %d duplicate row(s) (first: line %d repeats line %d, %s); each is written as given, "
                       "the image is reconstructed once", path, len(repeats), line, original, image)
    return rows


def sample_submission(root: Path) -> Path | None:
    """``root/sample_submission.csv`` when it is there (None when not); a LayoutError when it is there but is
    not a regular file (a folder, a FIFO: never read, never waited on)."""
    sample = root / "sample_submission.csv"
    if sample.is_file():
        return sample
    if os.path.lexists(sample):
        raise LayoutError(f"{sample}: not a regular file (a folder, a FIFO or a broken link)")
    return None


def _choose_split(root: Path, split: str | None, sample: Path | None) -> str:
    splits = [s for s in ("test", "train") if (root / s).is_dir()]
    if split:
        if split not in splits:
            raise LayoutError(f"{root}: no {split}/ folder (found: {', '.join(splits) or 'none'})")
        return split
    if sample is not None and "test" in splits:
        return "test"
    for s in splits:
        if _split_kind(root / s):
            return s
    return splits[0]


def imc2025_split(root: str | Path, split: str | None = None) -> str | None:
    """The split of ``root`` that holds IMC2025 flat folders (``split`` forces one), or None when ``root``
    is another layout (or none: ``detect_layout`` says why); a forced split that is missing raises LayoutError."""
    root = Path(root)
    if not (root / "train").is_dir() and not (root / "test").is_dir():
        return None
    chosen = _choose_split(root, split, sample_submission(root))
    return chosen if _split_kind(root / chosen) == "imc2025" else None


def detect_layout(root: str | Path, split: str | None = None, scenes: list[str] | None = None) -> DataLayout:
    """Detect the layout of ``root`` and list its scenes and expected submission rows.

    ``split`` forces train/ or test/ (default: test/ when a sample submission exists, else the first
    split with scenes); ``scenes`` keeps only these ``dataset/scene`` (or ``scene``) names.
    """
    root = Path(root)
    if not root.is_dir():
        if root.exists() or root.is_symlink():
            what = "a file" if root.is_file() else "not a folder"
            raise LayoutError(f"{root}: is {what}; give the folder that holds the images (or a competition root)")
        raise LayoutError(f"{root}: input folder does not exist")
    if not any(root.iterdir()):
        raise LayoutError(f"{root}: the folder is empty: put the images there (or train/, test/ of a competition)")
    sample = sample_submission(root)

    if (root / "train").is_dir() or (root / "test").is_dir():
        split = _choose_split(root, split, sample)
        kind = _split_kind(root / split)
        if kind is None:
            raise LayoutError(
                f"{root / split}: no scenes found: expected {split}/<dataset>/<scene>/images/* (IMC2023) "
                f"or {split}/<scene>/images/* (IMC2024)"
            )
        if kind == "imc2025":
            raise LayoutError(
                f"{root / split}: IMC2025 layout ({split}/<dataset>/*.png, scenes mixed in flat folders): it is "
                "reconstructed by pipeline.imc2025 (python -m pipeline reconstruct routes it there), not per scene"
            )
        found = _scene_dirs(root / split, kind)
        layout = _build(kind, root, split, found, sample)
    elif _has_images(root) or _has_images(root / "images"):
        folder = root if _has_images(root) else root / "images"
        name = root.resolve().name
        layout = _build("folder", root, None, [(name, name, folder)], sample)
    else:
        raise LayoutError(
            f"{root}: no supported layout found: expected train/ or test/ with <dataset>/<scene>/images/ "
            "(IMC2023) or <scene>/images/ (IMC2024), or a folder of images"
        )
    if scenes:
        wanted = set(scenes)
        keep = [s for s in layout.scenes if s.key in wanted or s.scene in wanted]
        unknown = wanted - {s.key for s in keep} - {s.scene for s in keep}
        if unknown:
            raise LayoutError(f"{root}: unknown scene(s) {', '.join(sorted(unknown))}; found {', '.join(s.key for s in layout.scenes)}")
        layout.scenes = keep
        if layout.sample_submission is None:  # a sample submission's rows are all written (fallback poses)
            keys = {s.key for s in keep}
            layout.rows = [r for r in layout.rows if f"{r.dataset}/{r.scene}" in keys]
    return layout


def _image_dir(kind: str, scene_dir: Path) -> Path:
    return scene_dir if kind == "folder" else scene_dir / "images"


def _build(kind: str, root: Path, split: str | None, found: list[tuple[str, str, Path]], sample: Path | None) -> DataLayout:
    scenes: dict[tuple[str, str], SceneInput] = {}
    for dataset, scene, scene_dir in found:
        s = SceneInput(dataset, scene, _image_dir(kind, scene_dir))
        if not s.image_dir.is_dir():
            s.problems.append(f"{s.image_dir}: missing images/ folder")
        scenes[(dataset, scene)] = s

    rows: list[Row] = []
    if sample is not None:
        folders = {(nfc(d), nfc(sc)): key for key in scenes for d, sc in [key]}
        files: dict[tuple[str, str], tuple[dict[str, str], set[str]]] = {}
        for image_path, dataset, scene in read_sample_submission(sample):
            s = scenes.get((dataset, scene))
            if s is None and (nfc(dataset), nfc(scene)) in folders:  # the folder spells an accent otherwise
                found = scenes.pop(folders[(nfc(dataset), nfc(scene))])
                s = scenes[(dataset, scene)] = SceneInput(dataset, scene, found.image_dir, problems=found.problems)
            if s is None:
                if kind == "folder":
                    raise LayoutError(f"{sample}: row for {dataset}/{scene} but the input is one folder of images")
                scene_dir = root / split / dataset / scene if kind == "imc2023" else root / split / scene
                s = SceneInput(dataset, scene, _image_dir(kind, scene_dir))
                s.problems.append(f"{scene_dir}: scene folder named in {sample.name} does not exist")
                scenes[(dataset, scene)] = s
            if (dataset, scene) not in files:
                names = {p.name for p in list_images(s.image_dir)} if s.image_dir.is_dir() else set()
                files[(dataset, scene)] = (spellings(names), names)
            row = Row(image_path, dataset, scene, on_disk(image_name(image_path), *files[(dataset, scene)]))
            s.rows.append(row)
            rows.append(row)
    else:
        for (dataset, scene), s in scenes.items():
            if not s.image_dir.is_dir():
                continue
            for path in list_images(s.image_dir):
                if kind == "imc2023":
                    image_path = f"{dataset}/{scene}/images/{path.name}"
                elif kind == "imc2024":
                    image_path = f"{split}/{scene}/images/{path.name}"
                else:
                    image_path = path.name
                row = Row(image_path, dataset, scene, path.name)
                s.rows.append(row)
                rows.append(row)
    if sample is not None:  # scenes the sample submission does not ask for are not run
        skipped = sorted(k for k, s in scenes.items() if not s.rows)
        if skipped:
            logger.info("%d scene folder(s) not in %s, skipped: %s", len(skipped), sample.name,
                        ", ".join("/".join(k) for k in skipped))
        scenes = {k: s for k, s in scenes.items() if s.rows}
    for s in scenes.values():
        if s.image_dir.is_dir() and not s.rows:
            s.problems.append(f"{s.image_dir}: empty scene (no images)")
    ordered = [scenes[k] for k in sorted(scenes)]
    return DataLayout(kind, root, split, ordered, rows, sample, all_rows=list(rows))
