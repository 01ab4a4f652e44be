"""The matches stage: every pair of ``pairs.txt`` matched into ``matches.h5`` (:mod:`pipeline.io.matches_h5`),
with the run's matcher, images turned upright as ``orientation.json`` says (keypoints in the stored images'
pixels).

Work goes to ``matches.h5.partial`` first, one flushed pair at a time, so an interrupted run resumes from
the pairs already matched; each pair is marked with the identity of its two images, so a changed image
re-matches exactly its pairs. Pairs that failed (an unreadable image) or were left for lack of time make
the output incomplete: the next run matches them. ``run.executor: ray`` matches on Ray actors
(:mod:`pipeline.ray.matching`) into the same file. The key is the matcher's own signature (its settings,
weights and precision).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from pipeline.infra.progress import progress
from pipeline.io.images import ImageError
from pipeline.io.matches_h5 import MatchesWriter, match_identities, pair_identity, signature_text
from pipeline.io.orientation_file import read_rotations
from pipeline.io.pairs_file import Pair, read_pairs
from pipeline.io.survey import read_survey
from pipeline.matchers.base import Matcher
from pipeline.matchers.pair_matching import ImageCache, match_pair, matcher_facts
from pipeline.stages import StageInputs
from pipeline.stages.cache import note

logger = logging.getLogger(__name__)


def key_parts(conf: dict, inputs: StageInputs) -> object:
    """What the matches depend on besides their inputs: the matcher's signature."""
    return inputs.context.matcher().signature()


def run(conf: dict, inputs: StageInputs, out: Path) -> Path:
    """Match the scene's pairs into ``out`` (see the module docstring)."""
    matcher = inputs.context.matcher()
    scene = inputs.scene()
    pairs = read_pairs(inputs["pairs"])
    rotations = read_rotations(inputs["orientation"])
    identities = match_identities({n: i.identity for n, i in read_survey(inputs["images"]).items()}, rotations)
    stop = inputs.context.stop("matches")
    run_conf = inputs.context.run
    if run_conf.get("executor") == "ray":
        from pipeline.ray import matching  # imports ray: only when asked for

        # the matcher in use (SIFT after a TopicFM fallback), so the actors build the same one
        counts = matching.run({**inputs.context.config["matcher"], "name": matcher.name}, scene.image_dir, pairs, out,
                              identities, run_conf["ray"], signature=matcher.signature(), rotations=rotations,
                              facts=matcher_facts(matcher), stop=stop)
    else:
        counts = match_locally(matcher, scene.image_dir, pairs, out, identities, rotations=rotations, stop=stop)
    note(out, counts=counts, **({"complete": False} if counts["failed"] or counts["skipped"] else {}))
    return out


def match_locally(matcher: Matcher, image_dir: Path, pairs: list[Pair], out: Path,
                  identities: dict[str, str] | None = None, cache_size: int = 64, rotations: dict[str, int] | None = None,
                  stop: Callable[[], bool] | None = None) -> dict[str, int]:
    """Match ``pairs`` of images in ``image_dir`` into ``out`` in this process; return counts (matched, failed,
    resumed, skipped: left for lack of time, once ``stop()`` is true: the time budget's end of matching).

    ``identities`` (image name -> content identity) marks each pair, so a pair is reused only for
    the same image contents (include an image's rotation in its identity when ``rotations`` turn it).
    ``rotations``: degrees each image is turned by; it is matched upright (keypoints still in its pixels).
    """
    writer = MatchesWriter(out, signature_text(matcher.signature()), matcher_facts(matcher))
    counts = {"matched": 0, "failed": 0, "resumed": 0, "skipped": 0}
    cache = ImageCache(image_dir, matcher, cache_size, rotations)
    finished = False
    try:
        todo = writer.todo(pairs, identities, counts)
        for n, (a, b) in enumerate(progress(todo, desc="match", unit="pair")):
            if stop is not None and stop():
                counts["skipped"] = len(todo) - n
                logger.warning("time budget: %d of %d pairs left unmatched (the next run matches them)",
                               counts["skipped"], len(todo))
                break
            try:
                out_pair = match_pair(matcher, cache, a, b)
            except ImageError as exc:
                logger.error("skipping pair %s %s: %s", a, b, exc)
                counts["failed"] += 1
                continue
            writer.write(a, b, out_pair, pair_identity(identities, a, b))
            counts["matched"] += 1
        finished = True
    finally:
        writer.close(finished=finished)
    return counts
