"""Reading IMC label, threshold and submission CSVs, with errors that name file, line and column.

Image matching rule (``image_key``): within its scene an image is identified by its path with
backslashes turned into '/' and normalised to Unicode NFC (a name with accents matches however the
file that holds it spells them), and any leading ``train/`` or ``test/``, ``<dataset>/``,
``<scene>/`` and ``images/`` components removed, in that order. So
``test/strecha/fountain-P11/images/0000.jpg``, ``strecha/fountain-P11/images/0000.jpg`` and
``0000.jpg`` are the same image of strecha/fountain-P11. For IMC2025 (``scene=None``: the
submission's scene is a cluster label) only the split and dataset components are removed.
"""

from __future__ import annotations

import csv
import io
import os
import unicodedata
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.infra.failures import InputError
from pipeline.io.limits import MAX_TABLE_BYTES, read_bytes

IMAGE_COLUMNS = ("image_path", "image_name", "image")
"""Accepted image columns: IMC2023/2024 submissions, IMC2024 labels, IMC2025."""
SPLITS = ("train", "test")

TableSource = str | os.PathLike | pd.DataFrame


class TableError(InputError):
    """A label, threshold or submission table is unusable; the message says where and why."""


@dataclass(frozen=True)
class PoseTable:
    """Rows of a labels or submission file: one image and its world-to-camera pose each."""

    name: str
    dataset: np.ndarray  # (N,) str
    scene: np.ndarray  # (N,) str
    image: np.ndarray  # (N,) str, as written in the file
    R: np.ndarray  # (N, 3, 3)
    t: np.ndarray  # (N, 3)
    line: np.ndarray  # (N,) 1-based line numbers in the file (header = line 1)

    def __len__(self) -> int:
        return len(self.image)


@dataclass(frozen=True)
class SceneThresholds:
    """Per-scene thresholds; a field is None when the file has no such column."""

    centre_m: np.ndarray | None  # IMC2024/2025 camera-centre thresholds
    rotation_deg: np.ndarray | None  # IMC2023
    translation_m: np.ndarray | None  # IMC2023


def image_key(path: str, dataset: str, scene: str | None = None) -> str:
    """The name that identifies an image within its (dataset, scene) (see the module docstring)."""
    parts = [p for p in str(path).replace("\\", "/").split("/") if p not in ("", ".")]
    for prefix in (SPLITS, (dataset,), (scene,) if scene is not None else (), ("images",) if scene is not None else ()):
        if len(parts) > 1 and parts[0] in prefix:
            parts = parts[1:]
    return "/".join(parts)


def _one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space."""
    return " ".join(str(text).split())


def _read_text(path: Path, what: str) -> str:
    """The file's text (UTF-8, optional BOM), refusing a missing, unreadable, empty or non-UTF-8 file."""
    if not path.exists():
        raise TableError(f"{what} file {path} does not exist")
    if not path.is_file():
        raise TableError(f"{what} file {path} is not a regular file")
    try:
        data = read_bytes(path, MAX_TABLE_BYTES, f"{what} file")
    except InputError as exc:
        raise TableError(str(exc)) from None
    except OSError as exc:
        raise TableError(f"{path}: cannot be read ({_one_line(exc.strerror or exc)})") from exc
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise TableError(f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                         f"save the CSV as UTF-8") from exc
    if not text.strip():
        raise TableError(f"{path}: the file is empty (expected a CSV header line)")
    if "\x00" in text:
        raise TableError(f"{path}: not a text CSV file (it contains NUL bytes)")
    return text


def read_table(source: TableSource, what: str) -> tuple[pd.DataFrame, str, np.ndarray]:
    """All cells as strings, the name to use in error messages and each row's 1-based line number.

    Blank lines are skipped; a row with more or fewer fields than the header, or a header that
    names a column twice, is an error naming the line.
    """
    if isinstance(source, pd.DataFrame):
        frame = source.astype(str).reset_index(drop=True)
        frame = frame.map(lambda c: c if c.isascii() else unicodedata.normalize("NFC", c))
        frame.columns = [str(c).strip() for c in frame.columns]
        return frame, f"<{what} DataFrame>", np.arange(len(frame)) + 2
    path = Path(source)
    name = str(path)
    text = _read_text(path, what)
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    header_line = 1
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        start = 1
        for record in reader:
            line, start = start, reader.line_num + 1
            if not record or (len(record) == 1 and not record[0].strip()):  # a blank line
                continue
            if header is None:
                header, header_line = [cell.strip() for cell in record], line
                seen = {c for c in header if header.count(c) > 1}
                if seen:
                    raise TableError(f"{name}, line {line}: the header names column(s) "
                                     f"{', '.join(map(repr, sorted(seen)))} more than once")
                continue
            if len(record) != len(header):
                raise TableError(f"{name}, line {line}: {len(record)} field(s) but the header (line {header_line}) has "
                                 f"{len(header)} ({', '.join(map(repr, header))})")
            # Names compared in NFC: labels and submissions written on systems that spell accents otherwise
            rows.append([c if c.isascii() else unicodedata.normalize("NFC", c) for c in record])
            lines.append(line)
    except csv.Error as exc:
        raise TableError(f"{name}, line {reader.line_num}: not a readable CSV file ({_one_line(exc)})") from exc
    assert header is not None  # the text is not blank
    return pd.DataFrame(rows, columns=header, dtype=str), name, np.asarray(lines, dtype=np.int64)


def require(frame: pd.DataFrame, name: str, columns: tuple[str, ...]) -> None:
    """Raise ``TableError`` naming the file and every missing column."""
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise TableError(f"{name}: missing column(s) {', '.join(repr(c) for c in missing)} "
                         f"(found: {', '.join(repr(c) for c in frame.columns)})")


def parse_numbers(text: str, count: int | None, name: str, line: int, column: str) -> np.ndarray:
    """Parse a ';'-separated list of floats ('nan' allowed); ``count`` numbers exactly when given."""
    fields = str(text).strip().split(";")
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise TableError(f"{name}, line {line}, column {column!r}: {text!r} is not a ';'-separated list of numbers") from None
    if count is not None and len(values) != count:
        raise TableError(f"{name}, line {line}, column {column!r}: expected {count} ';'-separated numbers, "
                         f"got {len(values)} in {text!r}")
    return values


def read_poses(source: TableSource, what: str = "submission") -> PoseTable:
    """Read a labels or submission table (any IMC 2023-2025 layout) into a ``PoseTable``."""
    frame, name, lines = read_table(source, what)
    image_column = next((c for c in IMAGE_COLUMNS if c in frame.columns), None)
    if image_column is None:
        raise TableError(f"{name}: missing an image column (one of {', '.join(map(repr, IMAGE_COLUMNS))}; "
                         f"found: {', '.join(repr(c) for c in frame.columns)})")
    require(frame, name, ("dataset", "scene", "rotation_matrix", "translation_vector"))
    R = np.empty((len(frame), 3, 3))
    t = np.empty((len(frame), 3))
    for row, (rot, trans, line) in enumerate(zip(frame["rotation_matrix"], frame["translation_vector"], lines)):
        R[row] = parse_numbers(rot, 9, name, int(line), "rotation_matrix").reshape(3, 3)
        t[row] = parse_numbers(trans, 3, name, int(line), "translation_vector")
    return PoseTable(name, frame["dataset"].to_numpy(str), frame["scene"].to_numpy(str),
                     frame[image_column].to_numpy(str), R, t, lines)


def read_thresholds(source: TableSource) -> tuple[dict[tuple[str, str], SceneThresholds], str]:
    """Read per-scene thresholds (IMC2023 rotation/translation lists and/or IMC2024/25 ``thresholds``)."""
    frame, name, lines = read_table(source, "thresholds")
    require(frame, name, ("dataset", "scene"))
    has_centre = "thresholds" in frame.columns
    has_pair = "rotation_thresholds_deg" in frame.columns or "translation_thresholds_m" in frame.columns
    if has_pair:
        require(frame, name, ("rotation_thresholds_deg", "translation_thresholds_m"))
    if not (has_centre or has_pair):
        raise TableError(f"{name}: needs the column 'thresholds' (IMC2024/2025) or 'rotation_thresholds_deg' and "
                         f"'translation_thresholds_m' (IMC2023); found: {', '.join(repr(c) for c in frame.columns)}")
    out: dict[tuple[str, str], SceneThresholds] = {}
    for line, record in zip(lines.tolist(), frame.to_dict("records")):
        key = (record["dataset"], record["scene"])
        if key in out:
            raise TableError(f"{name}, line {line}: scene {key[0]}/{key[1]} is listed twice")
        centre = parse_numbers(record["thresholds"], None, name, line, "thresholds") if has_centre else None
        rot = trans = None
        if has_pair:
            rot = parse_numbers(record["rotation_thresholds_deg"], None, name, line, "rotation_thresholds_deg")
            trans = parse_numbers(record["translation_thresholds_m"], len(rot), name, line, "translation_thresholds_m")
        out[key] = SceneThresholds(centre, rot, trans)
    return out, name


PAIR_MATRIX_SHAPES: dict[str, tuple[int, ...]] = {
    "H_0to1": (3, 3), "R_0to1": (3, 3), "t_0to1": (3,), "K0": (3, 3), "K1": (3, 3), "F_0to1": (3, 3),
}
"""Matrix columns of the two-view ground-truth files (``data/pairs/*/pairs_gt.csv``), ';'-separated row-major."""


def read_pairs(source: TableSource) -> list[dict[str, object]]:
    """Read a two-view GT table (image0, image1 and any of ``PAIR_MATRIX_SHAPES``) into one dict per pair."""
    frame, name, lines = read_table(source, "pairs")
    require(frame, name, ("image0", "image1"))
    pairs = []
    for line, record in zip(lines.tolist(), frame.to_dict("records")):
        pair: dict[str, object] = dict(record)
        for column, shape in PAIR_MATRIX_SHAPES.items():
            if column in record:
                pair[column] = parse_numbers(record[column], int(np.prod(shape)), name, line, column).reshape(shape)
        pairs.append(pair)
    return pairs
