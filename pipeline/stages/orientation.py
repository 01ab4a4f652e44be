"""Which way up each image is: in-plane turns by 90, 180 or 270 degrees, found from SIFT matches.

Photo collections (IMC2024/2025) hold images stored rotated (a phone held sideways, EXIF ignored).
SIFT is rotation invariant, so its matches between a rotated image and an upright one are as good
as any; and each SIFT keypoint carries its dominant gradient orientation, so over a pair's verified
matches the differences of the two keypoints' orientations cluster at the relative in-plane turn.
Detector-free matchers such as TopicFM are not rotation invariant: they match each image turned
upright (:func:`pipeline.io.images.upright`), with keypoints mapped back
(:func:`pipeline.io.images.upright_to_stored`), so everything after
matching, COLMAP and the submitted poses included, stays in the stored image frame.

The orientation stage writes ``orientation.json`` (:mod:`pipeline.io.orientation_file`): nothing turned for a
matcher that is rotation invariant (SIFT) or with ``orientation.detect`` off. Per scene (:func:`detect`):
low-resolution SIFT per image, the scene's pairs matched and verified
(MAGSAC F), each pair with at least ``min_inliers`` inliers of which at least ``min_agreement``
agree on one quarter turn gives a relation; the images are turned along a maximum spanning tree of
those relations (weights: agreeing inliers), and each connected group is offset so that as many
of its images as possible come out unturned (most photos are stored upright).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.io.orientation_file import write_rotations
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.io.survey import read_survey
from pipeline.matchers.lowres_sift import LowResSift
from pipeline.sfm.disjoint_sets import DisjointSets
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def relative_turns(angles0: np.ndarray, angles1: np.ndarray) -> tuple[int, float]:
    """(k, agreement) for matched keypoint orientations (degrees, as OpenCV gives them): image 1 is
    image 0 turned by ``k`` quarter turns (``np.rot90(image0, k)``), and ``agreement`` is the share of
    matches whose orientation difference lies within 45 degrees of ``k`` quarter turns."""
    if len(angles0) == 0:
        return 0, 0.0
    # OpenCV measures keypoint angles in image coordinates (y down): np.rot90 by k (counter-clockwise as
    # shown) lowers them by 90 k degrees.
    diff = np.mod(np.asarray(angles0, np.float64) - np.asarray(angles1, np.float64), 360.0)
    bins = np.mod(np.rint(diff / 90.0).astype(np.int64), 4)
    counts = np.bincount(bins, minlength=4)
    k = int(np.argmax(counts))
    return k, float(counts[k] / len(bins))


def solve_turns(names: list[str], relations: dict[Pair, tuple[int, float, int]], min_inliers: int,
                min_agreement: float) -> dict[str, int]:
    """Quarter turns of each image (``image = np.rot90(upright, k)``) from pairwise relations
    ``(a, b) -> (k_ab, agreement, inliers)`` meaning ``b ~ np.rot90(a, k_ab)``; see the module docstring."""
    edges = sorted(((inliers * agreement, a, b, k) for (a, b), (k, agreement, inliers) in relations.items()
                    if inliers >= min_inliers and agreement >= min_agreement and a in names and b in names),
                   key=lambda e: (-e[0], e[1], e[2]))
    sets = DisjointSets(names)
    tree: dict[str, list[tuple[str, int]]] = {n: [] for n in names}
    for _, a, b, k in edges:  # Kruskal: the strongest relations that join two groups
        if sets.union(a, b):
            tree[a].append((b, k))
            tree[b].append((a, -k))
    turns: dict[str, int] = {}
    for start in sorted(names):
        if start in turns:
            continue
        group, stack = {start: 0}, [start]
        while stack:
            n = stack.pop()
            for m, k in tree[n]:
                if m not in group:
                    group[m] = (group[n] + k) % 4
                    stack.append(m)
        counts = np.bincount(list(group.values()), minlength=4)
        offset = int(np.argmax(counts))  # the turn most images share is upright
        turns.update({n: (r - offset) % 4 for n, r in group.items()})
    return turns


def detect(image_dir: Path, names: list[str], pairs: list[Pair], conf: dict, stop: Callable[[], bool] | None = None
           ) -> dict[str, int]:
    """Degrees (0, 90, 180, 270) each image is turned by (``conf``: the ``orientation`` section). Once
    ``stop()`` is true (the time budget's end of matching) no more pairs are looked at: the turns come from
    those seen so far (an image none of them relates is taken as upright)."""
    look = LowResSift(image_dir, names, conf["max_size"], conf["max_keypoints"], device="cpu")
    relations: dict[Pair, tuple[int, float, int]] = {}
    for n, ((a, b), m, F, mask) in enumerate(look.verified(pairs, conf["threshold_px"], 2000, with_indices=True)):
        if stop is not None and stop():
            logger.warning("time budget: orientation from %d of %d pairs", n, len(pairs))
            break
        if F is None or mask.sum() < 8:
            continue
        i0, i1 = m["indices0"][mask], m["indices1"][mask]
        k, agreement = relative_turns(look.features[a].angles[i0], look.features[b].angles[i1])
        relations[(a, b)] = (k, agreement, int(mask.sum()))
    turns = solve_turns(sorted(look.features), relations, int(conf["min_inliers"]), float(conf["min_agreement"]))
    return {n: 90 * k for n, k in turns.items()}


def _needed(conf: dict, inputs: StageInputs) -> bool:
    return bool(conf["orientation"]["detect"]) and not getattr(inputs.context.matcher(), "rotation_invariant", False)


def key_parts(conf: dict, inputs: StageInputs) -> object:
    """What the turns depend on: the settings, and whether the run's matcher needs images upright."""
    return [conf["orientation"], bool(getattr(inputs.context.matcher(), "rotation_invariant", False))]


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Write ``orientation.json`` for the scene (see the module docstring)."""
    scene = inputs.scene()
    if not _needed(conf, inputs):
        why = "off (orientation.detect)" if not conf["orientation"]["detect"] else \
            f"not needed ({inputs.context.matcher().name} is rotation invariant)"
        rotations: dict[str, int] = {}
    else:
        names = sorted(read_survey(inputs["images"]))
        rotations = detect(scene.image_dir, names, read_pairs(inputs["pairs"]), conf["orientation"],
                           stop=inputs.context.stop("orientation"))
        turned = {n: d for n, d in rotations.items() if d}
        why = f"{len(turned)} of {len(rotations)} image(s) turned" + (
            ": " + ", ".join(f"{n} {d}" for n, d in sorted(turned.items())[:8]) if turned else "")
    logger.info("%s: orientation %s", scene.key, why)
    write_rotations(out, rotations)
    note(out, turned=sum(1 for d in rotations.values() if d))
    return out
