"""The matches stage on Ray: the pairs of a scene matched by long-lived Ray actors
(:mod:`pipeline.ray.actors`), written by this process.

Same contract, files and counts as :func:`pipeline.stages.matches.match_locally`; selected with
``run.executor: ray`` (keys ``run.ray.*``, see ``configs/default.yaml`` and ``bench/README_ray.md``).

* **Actors.** ``run.ray.num_workers`` actors, each reserving ``cpus_per_worker`` CPUs and
  ``gpus_per_worker`` GPUs. Each one builds its matcher ONCE, from the ``matcher`` config section it is
  given (:class:`~pipeline.matchers.provider.MatcherProvider`), on its own GPU when it has one (Ray sets
  ``CUDA_VISIBLE_DEVICES``; ``matcher.topicfm.device: auto`` then resolves to CUDA). Before matching,
  every actor's matcher signature must equal the driver's, so the matches are those the local executor
  would write into the same file (a node whose weights differ, or that would fall back to SIFT, is an error;
  so is a TopicFM whose ``device: auto`` resolves differently on the driver, which builds the matcher too
  for the cache signature, and on the workers: run the driver on a node of the same kind).
  The actors outlive one call: the next scene with the same settings reuses them
  (:func:`pipeline.ray.actors.shutdown` ends them, and the Ray instance when this process started it; both also
  happen at interpreter exit).
* **Affinity.** Consecutive pairs sharing their first image form chunks (at most ``chunk_pairs``), and the
  chunks are cut into one consecutive block per actor (pairs near each other in the pairs file share
  images); an actor takes whole chunks from its own block, then steals from the end of the largest other
  one. Each actor keeps an LRU of decoded images (or of SIFT features, for
  :class:`~pipeline.matchers.base.FeatureMatcher`\\ s), so an image is decoded / extracted about once per actor.
* **One writer.** Every pair is one actor call; results come back as they finish (``ray.wait``) and THIS
  process writes them with :class:`~pipeline.io.matches_h5.MatchesWriter` into ``<out>.partial``, one
  flushed pair at a time. An interrupted run resumes exactly as a local one (from the pairs already
  marked complete for these image identities), whichever executor resumes it.
* **Failures.** An actor that dies (crash, OOM, lost node) is replaced by a new one (at most
  ``max_restarts`` times per worker slot); the pairs it had not returned go back to the front of its
  block, for the new actor. A pair is written at most once: each call's result is read exactly once and only a failed call
  is resubmitted. An unreadable image counts as ``failed`` (and is retried by the next run), as locally.
* **Storage.** Actors read images from ``image_dir``, which must be the same path on every node (shared
  storage), unless ``run.ray.ship_images`` is true: then this process reads each image's bytes once
  and ships them through Ray's object store. Only this process touches the matches file.

The other ``run.ray`` keys (``chunk_pairs``, ``inflight_per_worker``, ``max_restarts``, ``start_timeout_s``,
``stall_timeout_s``) are documented with their defaults in ``configs/default.yaml``.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ray
from ray.exceptions import RayActorError

from pipeline.config import defaults, validate_section
from pipeline.infra.progress import progress
from pipeline.io.matches_h5 import MatchesWriter, pair_identity, signature_text
from pipeline.io.pairs_file import Pair
from pipeline.ray.actors import Pool, Slot, check_signatures, get_pool, new_actor, plain
from pipeline.ray.cluster import connect

logger = logging.getLogger(__name__)


def _options(ray_conf: dict) -> dict:
    """The ``run.ray`` section given, checked, with the default of every key it leaves out."""
    return validate_section("run.ray", {**defaults("run.ray"), **ray_conf})


def chunk_pairs(pairs: list[Pair], size: int) -> list[list[Pair]]:
    """Consecutive pairs sharing their first image, at most ``size`` per chunk, in order."""
    chunks: list[list[Pair]] = []
    for pair in pairs:
        if chunks and chunks[-1][0][0] == pair[0] and len(chunks[-1]) < size:
            chunks[-1].append(pair)
        else:
            chunks.append([pair])
    return chunks


def split_blocks(chunks: list[list[Pair]], n: int) -> list[deque[list[Pair]]]:
    """``chunks`` cut into ``n`` consecutive blocks of about equal pair counts (one per actor, so an actor's
    pairs are near each other in the pairs file and share images; idle actors steal from the others' ends)."""
    total = sum(len(c) for c in chunks)
    blocks: list[deque[list[Pair]]] = [deque() for _ in range(n)]
    done = 0
    for chunk in chunks:
        blocks[min(n - 1, done * n // max(1, total))].append(chunk)
        done += len(chunk)
    return blocks


class _Blobs:
    """Image bytes put in the object store once each (when images are shipped)."""

    def __init__(self, image_dir: Path) -> None:
        self.image_dir, self.refs = image_dir, {}

    def get(self, name: str) -> Any:
        if name not in self.refs:
            path = self.image_dir / name
            try:
                data: bytes | None = path.read_bytes()
            except OSError:
                data = None  # the worker reports it as read_image would
            self.refs[name] = ray.put(data)
        return self.refs[name]


def run(
    matcher_config: dict, image_dir: Path, pairs: list[Pair], out: Path, identities: dict[str, str] | None = None,
    ray_conf: dict | None = None, *, signature: dict | None = None, cache_size: int = 64,
    rotations: dict[str, int] | None = None, facts: dict | None = None, stop: Callable[[], bool] | None = None,
) -> dict[str, int]:
    """Match ``pairs`` of ``image_dir`` into ``out`` on Ray actors; return counts (matched, failed, resumed).

    ``matcher_config`` is a ``matcher`` config section whose ``name`` is the matcher to build (pass the
    one actually in use, e.g. ``sift`` after a TopicFM fallback); ``signature`` the driver's matcher
    signature, which every actor's must equal (default: the first actor's); ``facts`` what the driver's
    matcher records in the file (:func:`pipeline.matchers.pair_matching.matcher_facts`). ``ray_conf`` is the
    ``run.ray`` section (the keys it leaves out take their defaults). Same files and counts as
    :func:`pipeline.stages.matches.match_locally` (``rotations`` and ``stop`` as there: once it says so no new
    pair is given out, the ones in flight are still written).
    """
    conf, matcher_config = _options(plain(ray_conf or {})), plain(matcher_config)
    image_dir, out = Path(image_dir), Path(out)
    connect(conf)
    pool = get_pool(matcher_config, conf, signature_text(signature) if signature is not None else None)
    writer = MatchesWriter(out, pool.signature, facts)
    counts = {"matched": 0, "failed": 0, "resumed": 0, "skipped": 0}
    finished = False
    try:
        todo = writer.todo(pairs, identities, counts)
        if todo:
            _Dispatcher(pool, conf, image_dir, cache_size, writer, identities, counts, rotations, stop).run(todo)
        finished = True
    finally:
        writer.close(finished=finished)
    return counts


class _Dispatcher:
    """Feeds chunks of pairs to the pool's actors, writes results as they come, replaces dead actors."""

    def __init__(self, pool: Pool, conf: dict, image_dir: Path, cache_size: int, writer: MatchesWriter,
                 identities: dict[str, str] | None, counts: dict[str, int], rotations: dict[str, int] | None,
                 stop: Callable[[], bool] | None = None) -> None:
        self.pool, self.conf, self.writer, self.identities, self.counts = pool, conf, writer, identities, counts
        self.image_dir, self.cache_size, self.rotations = image_dir, cache_size, dict(rotations or {})
        self.stop = stop
        self.blobs = _Blobs(image_dir) if conf["ship_images"] else None
        self.window = max(1, int(conf["inflight_per_worker"]))
        self.inflight: dict[Any, tuple[Slot, int, Pair]] = {}  # ref -> (slot, actor generation, pair)
        self.blocks: list[deque[list[Pair]]] = []  # each slot's chunks, in pair order

    def run(self, todo: list[Pair]) -> None:
        self.blocks = split_blocks(chunk_pairs(todo, max(1, int(self.conf["chunk_pairs"]))), len(self.pool.slots))
        for slot in self.pool.slots:
            slot.pending.clear()
            slot.inflight = 0
            slot.actor.prepare.remote(str(self.image_dir), self.cache_size, self.rotations)
        stall = float(self.conf["stall_timeout_s"])
        last = time.monotonic()
        try:
            with progress(total=len(todo), desc="match (ray)", unit="pair") as bar:
                while self._refill():
                    ready, rest = ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
                    if not ready:
                        if time.monotonic() - last > stall:
                            raise TimeoutError(f"ray: no pair came back for {stall:g} s")
                        continue
                    last = time.monotonic()
                    if rest:  # every other call already finished, in one look (many workers: fewer loops)
                        ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
                    for ref in ready:
                        bar.update(self._collect(ref))
            left = sum(len(c) for block in self.blocks for c in block) + sum(len(s.pending) for s in self.pool.slots)
            if left:
                self.counts["skipped"] = left
                logger.warning("time budget: %d of %d pairs left unmatched (the next run matches them)", left, len(todo))
        finally:
            for ref in self.inflight:  # interrupted: do not leave queued work on the actors
                with contextlib.suppress(Exception):  # already finished, or its actor is gone
                    ray.cancel(ref)

    def _refill(self) -> bool:
        """Give every actor work up to the window (none once ``stop`` says so); False when nothing is in flight."""
        if self.stop is not None and self.stop():
            return bool(self.inflight)
        for slot in self.pool.slots:
            while slot.inflight < self.window:
                if not slot.pending:
                    chunk = self._take(slot.index)
                    if chunk is None:
                        break
                    slot.pending.extend(chunk)
                a, b = slot.pending.popleft()
                blobs = [self.blobs.get(a), self.blobs.get(b)] if self.blobs else None
                ref = slot.actor.match.remote(a, b, blobs)
                self.inflight[ref] = (slot, slot.generation, (a, b))
                slot.inflight += 1
        return bool(self.inflight)

    def _take(self, index: int) -> list[Pair] | None:
        """The next chunk of a slot's own block; when that is empty, the last chunk of the largest other block."""
        if self.blocks[index]:
            return self.blocks[index].popleft()
        donor = max(self.blocks, key=lambda block: sum(len(c) for c in block))
        return donor.pop() if donor else None

    def _collect(self, ref: Any) -> int:
        """Read one finished call: write its pair, or requeue it when its actor died. Returns pairs done."""
        slot, generation, (a, b) = self.inflight.pop(ref)
        if generation == slot.generation:
            slot.inflight -= 1
        try:
            ok, payload = ray.get(ref)
        except RayActorError as exc:
            self.blocks[slot.index].appendleft([(a, b)])
            if generation == slot.generation:
                self._replace(slot, exc)
            return 0
        if not ok:
            logger.error("skipping pair %s %s: %s", a, b, payload)
            self.counts["failed"] += 1
            return 1
        self.writer.write(a, b, payload, pair_identity(self.identities, a, b))
        self.counts["matched"] += 1
        return 1

    def _replace(self, slot: Slot, exc: Exception) -> None:
        """A new actor for a slot whose actor died; the pairs it had queued go back first in line."""
        slot.restarts += 1
        limit = int(self.conf["max_restarts"])
        if slot.restarts > limit:
            raise RuntimeError(f"ray: matcher worker {slot.index} died {slot.restarts} times (limit max_restarts={limit}); "
                               f"last: {exc}") from exc
        logger.warning("ray: matcher worker %d died (%s); starting a new one (%d/%d), its pairs are rescheduled",
                       slot.index, type(exc).__name__, slot.restarts, limit)
        if slot.pending:
            self.blocks[slot.index].appendleft(list(slot.pending))
            slot.pending.clear()
        with contextlib.suppress(Exception):  # unreachable rather than dead: free its CPUs / GPU
            ray.kill(slot.actor)
        slot.actor = new_actor(self.conf, self.pool.matcher_config)
        slot.generation += 1
        slot.inflight = 0  # the dead actor's other calls still come back (as errors) and are requeued one by one
        check_signatures([slot.actor], self.pool.signature, float(self.conf["start_timeout_s"]))
        slot.actor.prepare.remote(str(self.image_dir), self.cache_size, self.rotations)
