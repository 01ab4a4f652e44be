"""The keypoints stage: per-pair matches merged into one keypoint set per image, so tracks form across pairs.

Detector-free matchers (TopicFM) give each pair its own keypoint positions. Every position an image
takes part in is snapped to a grid of ``cell_px`` original-image pixels; each occupied cell becomes
one keypoint, placed at the best-scored position that fell in it. Each pair's matches then become
index pairs into those keypoint sets, kept one-to-one (best score first) and ordered by their image-0
keypoint, so the matches of a pair do not depend on the order the matcher listed them in (hloc's
``matches0`` cannot hold another order; an export read back gives the same stage). Detector-based matchers
(SIFT) keep their own keypoints: only identical positions are merged (``cell_px=None``).

Output: ``keypoints.h5`` (format: :mod:`pipeline.io.keypoints_h5`).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from pipeline.io.keypoints_h5 import write_keypoints_file
from pipeline.io.masks import mask_digests, mask_folder, mask_path, read_mask, unmasked
from pipeline.io.matches_h5 import match_identities, read_facts, read_matches
from pipeline.io.orientation_file import read_rotations
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.io.survey import read_survey
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def _cells(xy: np.ndarray, cell: float | None) -> np.ndarray:
    """Id of each position's grid cell (int64); with ``cell=None`` an id of the exact float32 position."""
    if cell is None:
        bits = np.ascontiguousarray(xy, dtype=np.float32).view(np.uint32).astype(np.uint64)
        return (bits[:, 1] << np.uint64(32)) | bits[:, 0]
    q = np.floor(xy / cell).astype(np.int64)
    return q[:, 1] * (1 << 31) + q[:, 0]


def merge_image_keypoints(xy: np.ndarray, score: np.ndarray, cell: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Snap positions to cells; return (cell ids sorted, keypoint xy per cell, best score per cell)."""
    ids = _cells(xy, cell)
    # Best score first within each cell; stable so ties keep the earliest position (deterministic).
    order = np.lexsort((-score, ids))
    ids_sorted = ids[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = ids_sorted[1:] != ids_sorted[:-1]
    keep = order[first]
    return ids[keep], xy[keep], score[keep]


def one_to_one(i0: np.ndarray, i1: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices of matches kept so each keypoint is used at most once: best per image-0 keypoint, then per image-1."""
    order = np.argsort(-score, kind="stable")
    _, u0 = np.unique(i0[order], return_index=True)
    cand = order[np.sort(u0)]
    _, u1 = np.unique(i1[cand], return_index=True)
    return np.sort(cand[np.sort(u1)])


def cell_size(conf: dict, matches: Path) -> float | None:
    """The merge grid (``keypoints.cell_px``), from what the matches file says of its matcher: none for
    matchers whose detections are shared across pairs."""
    return None if read_facts(matches).get("shares_keypoints", False) else float(conf["keypoints"]["cell_px"])


def _masks_of(conf: dict, inputs: StageInputs) -> Path | None:
    scene = inputs.scene()
    return mask_folder(conf["masks"]["folder"], scene.dataset, scene.scene)


def key_parts(conf: dict, inputs: StageInputs) -> object:
    """What the merged keypoints depend on besides their inputs: the grid actually used, and the content of
    each image's mask (``masks.folder``)."""
    names = sorted(read_survey(inputs["images"]))
    return cell_size(conf, inputs["matches"]), mask_digests(_masks_of(conf, inputs), names)


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Merge the scene's matches into ``out`` (see the module docstring), without a match that has an end on a
    masked pixel (``masks.folder``, :mod:`pipeline.io.masks`)."""
    survey = read_survey(inputs["images"])
    identities = match_identities({n: i.identity for n, i in survey.items()}, read_rotations(inputs["orientation"]))
    folder = _masks_of(conf, inputs)
    masks = {n: read_mask(p, survey[n].width, survey[n].height) for n in sorted(survey)
             if (p := mask_path(folder, n)) is not None}
    if folder is not None:
        logger.info("%s: masks for %d of %d images from %s", inputs.scene().key, len(masks), len(survey), folder)
    counts = merge_keypoints(cell_size(conf, inputs["matches"]), inputs["matches"], read_pairs(inputs["pairs"]), out,
                             identities, masks)
    note(out, **counts)
    return out


def merge_keypoints(cell_px: float | None, matches_path: Path, pairs: list[Pair], out: Path,
                    identities: dict[str, str] | None = None, masks: dict[str, np.ndarray] | None = None
                    ) -> dict[str, int]:
    """Build ``keypoints.h5`` at ``out`` from ``matches.h5``; return the number of keypoints and kept matches.

    ``cell_px=None`` merges only identical positions (for detector-based matchers such as SIFT,
    whose keypoints are already shared across pairs). ``masks``: per image, the pixels that may be used; a
    match with an end elsewhere is dropped (and with it any keypoint only such matches had).
    """
    per_image_xy: dict[str, list[np.ndarray]] = defaultdict(list)
    per_image_score: dict[str, list[np.ndarray]] = defaultdict(list)
    raw = read_matches(matches_path, pairs, identities)  # a pair matched from other image contents counts as absent
    if masks:
        for a, b in pairs:
            m = raw[(a, b)]
            keep = unmasked(masks.get(a), m["keypoints0"]) & unmasked(masks.get(b), m["keypoints1"])
            raw[(a, b)] = {k: v[keep] for k, v in m.items()}
    for a, b in pairs:
        m = raw[(a, b)]
        per_image_xy[a].append(m["keypoints0"])
        per_image_xy[b].append(m["keypoints1"])
        per_image_score[a].append(m["confidence"])
        per_image_score[b].append(m["confidence"])

    cells: dict[str, np.ndarray] = {}
    keypoints: dict[str, np.ndarray] = {}
    scores: dict[str, np.ndarray] = {}
    for name in sorted(per_image_xy):
        xy = np.concatenate(per_image_xy[name]).astype(np.float32 if cell_px is None else np.float64)
        sc = np.concatenate(per_image_score[name]).astype(np.float64)
        cells[name], kp, s = merge_image_keypoints(xy, sc, cell_px)
        keypoints[name], scores[name] = kp.astype(np.float32), s.astype(np.float32)

    matches: dict[Pair, np.ndarray] = {}
    match_scores: dict[Pair, np.ndarray] = {}
    for a, b in pairs:
        m = raw[(a, b)]
        if len(m["confidence"]) == 0:
            idx, sc = np.zeros((0, 2), np.uint32), np.zeros(0, np.float32)
        else:
            i0 = np.searchsorted(cells[a], _cells(m["keypoints0"], cell_px))
            i1 = np.searchsorted(cells[b], _cells(m["keypoints1"], cell_px))
            keep = one_to_one(i0, i1, m["confidence"])
            keep = keep[np.argsort(i0[keep], kind="stable")]  # canonical order: by image-0 keypoint, as hloc stores them
            idx = np.stack([i0[keep], i1[keep]], axis=1).astype(np.uint32)
            sc = m["confidence"][keep].astype(np.float32)
        matches[(a, b)], match_scores[(a, b)] = idx, sc
    write_keypoints_file(out, cell_px, keypoints, scores, matches, match_scores)
    return {"keypoints": int(sum(len(k) for k in keypoints.values())), "matches": int(sum(len(m) for m in matches.values()))}
