"""``python -m pipeline export hloc``: a scene's keypoints and matches in hloc's files, for other tools.

    python -m pipeline export hloc --work WORK/<dataset>/<scene> --out DIR [--verified]

writes ``DIR/features.h5``, ``DIR/matches.h5`` (:mod:`pipeline.io.hloc_h5`) and ``DIR/pairs.txt`` (one
``name0 name1`` per line, names as they are: hloc splits lines on whitespace, so a name with a space
cannot be read there, and the export says so). The keypoints are the scene's merged keypoints
(``keypoints.h5``), the matches its one-to-one matches before verification, as hloc's own
``matches.h5`` holds them (``--verified``: only the MAGSAC inliers of ``verified.h5``). The files are
read back by ``matcher.name: hloc`` (:mod:`pipeline.matchers.hloc`). Where the matcher was SIFT, each
image's descriptors are written too (``descriptors``, (128, N) as hloc stores them), so hloc can match the
features again: the same SIFT (its settings are the matches file's signature) is run on the image and each
keypoint takes the descriptor detected at its exact position.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.infra.failures import InputError, shorten
from pipeline.infra.paths import check_output
from pipeline.io.atomic import write_text_atomic
from pipeline.io.hloc_h5 import write_features, write_matches
from pipeline.io.images import read_image
from pipeline.io.keypoints_h5 import read_keypoints, read_merged_matches, read_scores
from pipeline.io.matches_h5 import read_signature
from pipeline.io.pairs_file import read_pairs
from pipeline.io.scene_file import read_scene_file
from pipeline.io.survey import read_survey
from pipeline.io.verified_h5 import read_verified
from pipeline.matchers.sift import SiftMatcher

logger = logging.getLogger(__name__)


class ExportError(InputError):
    """A scene work folder that cannot be exported; the message names the missing file."""


def _sift_descriptors(scene_work: Path, keypoints: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Each image's SIFT descriptor at each of its keypoints (see the module docstring); None where the matcher
    was not plain SIFT (another matcher, a second size or crops: keypoints from other detections)."""
    matches = scene_work / "matches.h5"
    if not matches.is_file():
        return None
    signature = read_signature(matches)
    if signature.get("name") != "sift" or signature.get("second_size") or signature.get("crops"):
        return None
    conf = {k: v for k, v in signature.items() if k not in ("name", "second_size", "crops")}
    matcher = SiftMatcher(**conf, device="cpu")
    image_dir = read_scene_file(scene_work / "scene.json").image_dir
    out = {}
    for name, xy in keypoints.items():
        features = matcher.extract(read_image(image_dir / name))
        index = {p.tobytes(): k for k, p in enumerate(np.ascontiguousarray(features.keypoints, np.float32))}
        rows = [index.get(p.tobytes()) for p in np.ascontiguousarray(xy, np.float32)]
        if any(r is None for r in rows):
            logger.warning("%s: a keypoint of %s is not a SIFT detection of its image: no descriptors exported",
                           scene_work, name)
            return None
        out[name] = features.descriptors[rows]
    return out


def export_hloc(scene_work: Path, out: Path, verified: bool = False) -> dict[str, int]:
    """Write hloc's ``features.h5``, ``matches.h5`` and ``pairs.txt`` for the scene in ``scene_work``; return counts."""
    scene_work, out = Path(scene_work), Path(out)
    needed = ["images.json", "pairs.txt", "keypoints.h5"] + (["verified.h5"] if verified else [])
    missing = [n for n in needed if not (scene_work / n).is_file()]
    if missing:
        raise ExportError(f"{scene_work}: no {', '.join(missing)} (run python -m pipeline reconstruct with "
                          f"--stop-after {'verification' if verified else 'keypoints'} or later first)")
    check_output(out, "--out", reads=[scene_work], folder=True)
    infos = read_survey(scene_work / "images.json", strict=True)
    try:
        pairs = read_pairs(scene_work / "pairs.txt")
    except (ValueError, UnicodeDecodeError) as exc:
        raise ExportError(f"{scene_work / 'pairs.txt'}: not a readable pairs list: {shorten(exc, 300)}") from None
    missing = sorted({n for p in pairs for n in p} - set(infos))
    if missing:
        raise ExportError(f"{scene_work}: pairs.txt names {len(missing)} image(s) that images.json does not hold "
                          f"(e.g. {shorten(repr(missing[0]))}); rerun the scene")
    keypoints = read_keypoints(scene_work / "keypoints.h5")
    scores = read_scores(scene_work / "keypoints.h5")
    matches, match_scores = read_merged_matches(scene_work / "keypoints.h5", pairs, with_scores=True)
    if verified:  # the inliers, each with its match's confidence (one match per image-0 keypoint in a pair)
        kept = {p: inliers for p, (_, inliers) in read_verified(scene_work / "verified.h5").items()}
        for p, inliers in kept.items():
            row = {int(k): n for n, k in enumerate(matches[p][:, 0])}
            match_scores[p] = match_scores[p][[row[int(k)] for k in inliers[:, 0]]]
        matches, match_scores = kept, {p: match_scores[p] for p in kept}
    descriptors = _sift_descriptors(scene_work, keypoints)
    out.mkdir(parents=True, exist_ok=True)
    write_features(out / "features.h5", keypoints, scores, {n: (i.width, i.height) for n, i in infos.items() if n in keypoints},
                   descriptors)
    write_matches(out / "matches.h5", matches, match_scores, {n: len(k) for n, k in keypoints.items()})
    spaced = sorted(n for n in keypoints if any(c.isspace() for c in n))
    if spaced:
        logger.warning("%d image name(s) hold whitespace (e.g. %r): hloc's pairs.txt reader cannot take them",
                       len(spaced), spaced[0])
    write_text_atomic(out / "pairs.txt", "".join(f"{a} {b}\n" for a, b in pairs if (a, b) in matches))
    counts = {"images": len(keypoints), "pairs": len(matches), "matches": int(sum(len(m) for m in matches.values()))}
    logger.info("exported %s to %s: %d images, %d pairs, %d matches%s", scene_work, out, counts["images"],
                counts["pairs"], counts["matches"], " (verified inliers)" if verified else "")
    return counts
