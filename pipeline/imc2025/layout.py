"""The IMC2025 input layout: flat folders ``DIR/{train,test}/<dataset>/*`` that mix scenes and outliers.

With ``DIR/sample_submission.csv`` (``image_id,dataset,scene,image,rotation_matrix,translation_vector``)
its rows and their order decide the output (``image_id`` copied, ``scene`` and poses ignored); rows
naming a missing image or dataset folder are kept (written as outliers) and reported in one line.
Without it every image found is a row, datasets and images sorted by name, ``image_id`` =
``<dataset>_<image>``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

from pipeline.io.images import list_images
from pipeline.layout import LayoutError, Row, SceneInput, image_name, imc2025_split, on_disk, read_csv_rows, sample_submission, spellings
from pipeline.metrics.imc2025 import SUBMISSION_COLUMNS

logger = logging.getLogger(__name__)

IMC2025_COLUMNS = SUBMISSION_COLUMNS
REQUIRED_COLUMNS = ("image_id", "dataset", "image")
FIRST_FEW = 3


@dataclass(frozen=True)
class Imc2025Row:
    """One submission row: its ``image_id`` and ``image`` as written, the dataset, and the image file name."""

    image_id: str
    dataset: str
    image: str
    file: str = ""  # the image's file name as spelled on disk, when it differs (Unicode normal forms)

    @property
    def name(self) -> str:
        """The file name inside the dataset folder."""
        return self.file or image_name(self.image)


@dataclass
class DatasetInput:
    """One dataset folder to cluster: its images (those of its rows that exist) and problems found."""

    dataset: str
    image_dir: Path
    rows: list[Imc2025Row] = field(default_factory=list)
    names: list[str] = field(default_factory=list)  # image files to reconstruct, sorted
    problems: list[str] = field(default_factory=list)

    @property
    def key(self) -> str:
        """The dataset's name (the unit key of a run)."""
        return self.dataset

    def scene(self, scene: str | None = None, names: list[str] | None = None) -> SceneInput:
        """The dataset (or the subset ``names`` of it) as one scene for ``reconstruct_scene``."""
        chosen = self.names if names is None else names
        return SceneInput(self.dataset, scene or self.dataset, self.image_dir,
                          rows=[Row(n, self.dataset, scene or self.dataset, n) for n in chosen],
                          problems=list(self.problems) if names is None else [])


@dataclass
class Imc2025Layout:
    """What ``detect_imc2025`` found: the split used, the datasets and every row to write, in order."""

    root: Path
    split: str
    datasets: list[DatasetInput]
    rows: list[Imc2025Row]
    sample_submission: Path | None = None

    def describe(self) -> str:
        """A one-line description for the log."""
        src = f", rows from {self.sample_submission.name}" if self.sample_submission else ""
        images = sum(len(d.names) for d in self.datasets)
        return (f"imc2025 layout in {self.root}/{self.split}: {len(self.datasets)} dataset(s), {images} image(s), "
                f"{len(self.rows)} row(s){src}")


def _first_few(names: list[str]) -> str:
    more = len(names) - FIRST_FEW
    return ", ".join(names[:FIRST_FEW]) + (f" and {more} more" if more > 0 else "")


def read_imc2025_sample(path: Path) -> list[Imc2025Row]:
    """Rows of an IMC2025 ``sample_submission.csv``; a malformed file raises LayoutError naming the line."""

    def check_header(columns: list[str]) -> None:
        missing = [c for c in REQUIRED_COLUMNS if c not in columns]
        if missing:
            kind = " (an IMC2023/2024 sample submission)" if "image_path" in columns else ""
            raise LayoutError(f"{path}: malformed IMC2025 sample submission{kind}: missing column(s) "
                              f"{', '.join(missing)}; found {', '.join(columns) or 'no header'}; "
                              f"expected {','.join(IMC2025_COLUMNS)}")

    rows = [Imc2025Row(*values) for values in
            read_csv_rows(path, REQUIRED_COLUMNS, "IMC2025 sample submission", check_header,
                          names={"dataset": str, "image": image_name})]
    seen: set[tuple[str, str]] = set()
    repeats = []
    for r in rows:
        if (r.dataset, r.name) in seen:
            repeats.append(f"{r.dataset}/{r.image}")
        seen.add((r.dataset, r.name))
    if repeats:
        logger.warning("%s: %d repeated image row(s) (%s); each is written, the image is reconstructed once",
                       path, len(repeats), _first_few(repeats))
    return rows


def _dataset(split_dir: Path, dataset: str, rows: list[Imc2025Row], source: str) -> DatasetInput:
    """The dataset folder ``split_dir/dataset`` with the images of ``rows`` that exist there (names that
    differ from the files' only in their Unicode normal form find them; ``rows`` are updated in place)."""
    folder = split_dir / dataset
    if not folder.is_dir() and split_dir.is_dir():
        folder = split_dir / on_disk(dataset, spellings(p.name for p in split_dir.iterdir() if p.is_dir()))
    found = {p.name for p in list_images(folder)} if folder.is_dir() else set()
    disk = spellings(found)
    for i, r in enumerate(rows):
        spelled = on_disk(r.name, disk, found)
        if spelled != r.name:
            rows[i] = replace(r, file=spelled)
    data = DatasetInput(dataset, folder, rows, sorted({r.name for r in rows} & found))
    if not folder.is_dir():
        data.problems.append(f"{folder}: dataset folder named in {source} does not exist; its {len(rows)} row(s) "
                             "are written as outliers")
    else:
        absent = sorted({r.name for r in rows} - found)
        if absent:
            data.problems.append(f"{folder}: {len(absent)} image(s) named in {source} are not there "
                                 f"({_first_few(absent)}); written as outliers")
    return data


def detect_imc2025(root: str | Path, split: str | None = None, datasets: list[str] | None = None) -> Imc2025Layout:
    """Read the IMC2025 layout of ``root``: datasets, their images and the rows to write.

    ``split`` forces train/ or test/ (default as ``pipeline.layout.detect_layout``); ``datasets``
    keeps only these datasets (with a sample submission every row is still written).
    """
    root = Path(root)
    chosen = imc2025_split(root, split)
    if chosen is None:
        raise LayoutError(f"{root}: not an IMC2025 layout (expected train/<dataset>/*.png or test/<dataset>/*.png)")
    split_dir = root / chosen
    sample = sample_submission(root)
    if sample is not None:
        rows = read_imc2025_sample(sample)
        source = sample.name
    else:
        sample, source = None, "the folder"
        rows = [Imc2025Row(f"{d.name}_{p.name}", d.name, p.name)
                for d in sorted(split_dir.iterdir()) if d.is_dir() and not d.name.startswith(".")
                for p in list_images(d)]
    by_dataset: dict[str, list[Imc2025Row]] = {}
    for row in rows:
        by_dataset.setdefault(row.dataset, []).append(row)
    if datasets:
        unknown = set(datasets) - set(by_dataset)
        if unknown:
            raise LayoutError(f"{root}: unknown dataset(s) {', '.join(sorted(unknown))}; found {', '.join(sorted(by_dataset))}")
        by_dataset = {d: r for d, r in by_dataset.items() if d in datasets}
        if sample is None:
            rows = [r for r in rows if r.dataset in by_dataset]
    found = [_dataset(split_dir, d, by_dataset[d], source) for d in sorted(by_dataset)]
    respelled = {(r.image_id, r.dataset, r.image): r for d in found for r in d.rows if r.file}
    rows = [respelled.get((r.image_id, r.dataset, r.image), r) for r in rows]
    return Imc2025Layout(root, chosen, found, rows, sample)
