"""Stage 2 on Ray: the pairs of a scene matched by long-lived Ray actors, written by this process.

Same contract, files and counts as :func:`pipeline.match_pairs.run`; selected with
``run.executor: ray`` (keys ``run.ray.*``, see ``configs/default.yaml`` and ``bench/README_ray.md``).

* **Actors.** ``run.ray.num_workers`` actors, each reserving ``cpus_per_worker`` CPUs and
  ``gpus_per_worker`` GPUs. Each one builds its matcher ONCE, from the ``matcher`` config section it is
  given (:class:`~pipeline.matchers.provider.MatcherProvider`), on its own GPU when it has one (Ray sets
  ``CUDA_VISIBLE_DEVICES``; ``matcher.topicfm.device: auto`` then resolves to CUDA). Before matching,
  every actor's matcher signature must equal the driver's, so the matches are those the local executor
  would write into the same file (a node whose weights differ, or that would fall back to SIFT, is an error;
  so is a TopicFM whose ``device: auto`` resolves differently on the driver, which builds the matcher too
  for the cache signature, and on the workers: run the driver on a node of the same kind).
  The actors outlive one call: the next scene with the same settings reuses them (:func:`shutdown` ends them,
  and the Ray instance when this module started it; both also happen at interpreter exit).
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
  storage), unless ``ray_conf["ship_images"]`` is true: then this process reads each image's bytes once
  and ships them through Ray's object store. Only this process touches the matches file.

Options in ``ray_conf`` besides the config keys (Python API only): ``ship_images`` (False),
``chunk_pairs`` (16), ``inflight_per_worker`` (4: calls queued per actor), ``max_restarts`` (3),
``start_timeout_s`` (600: actors must be up by then), ``stall_timeout_s`` (3600: no result for that long
is an error). Test hook: the environment variable ``PIPELINE_RAY_TEST_EXIT_AT=N`` makes the first actor
of a new pool exit the process (``os._exit``) when it is asked for its N-th pair.
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import logging
import os
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import ray
import torch
from ray.exceptions import GetTimeoutError, RayActorError

from pipeline.cache import stage_key
from pipeline.config import defaults
from pipeline.images import ImageError, read_image
from pipeline.io.matches_h5 import MatchesWriter, pair_identity, signature_text
from pipeline.io.pairs_file import Pair
from pipeline.match_pairs import ImageCache, match_pair
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.matchers.provider import MatcherProvider
from pipeline.progress import progress

logger = logging.getLogger(__name__)

TEST_EXIT_ENV = "PIPELINE_RAY_TEST_EXIT_AT"
DEFAULT_OPTIONS: dict[str, Any] = {
    **defaults("run.ray"),  # the run.ray keys, from configs/default.yaml; below, Python-only options
    "ship_images": False, "chunk_pairs": 16, "inflight_per_worker": 4, "max_restarts": 3,
    "start_timeout_s": 600.0, "stall_timeout_s": 3600.0,
}


class PairWorker:
    """One Ray actor's state: the loaded matcher and an LRU of decoded images or per-image features."""

    def __init__(self, matcher_config: dict, threads: int = 1, exit_at: int | None = None) -> None:
        torch.set_num_threads(max(1, threads))
        cv2.setNumThreads(max(1, threads))
        self.matcher: Matcher = MatcherProvider({"matcher": matcher_config}).get()
        self.features = isinstance(self.matcher, FeatureMatcher)
        self.exit_at, self.calls = exit_at, 0
        self.cache = ImageCache(Path("."), self.matcher, 64)

    def signature(self) -> dict:
        """The matcher's signature (checked against the driver's before any pair is matched)."""
        return self.matcher.signature()

    def stats(self) -> dict[str, float]:
        """Cumulative counters of this actor: pairs asked for, images decoded (and extracted), CPU seconds."""
        return {"pairs": self.calls, "images": self.cache.loaded, "cpu_s": time.process_time()}

    def prepare(self, image_dir: str, cache_size: int, rotations: dict[str, int] | None = None) -> None:
        """Start a scene: images come from ``image_dir``, turned upright by ``rotations``; the cache of the
        previous scene is dropped."""
        self.cache.image_dir, self.cache.size = Path(image_dir), max(2, int(cache_size))
        self.cache.rotations = dict(rotations or {})
        self.cache.items.clear()

    @staticmethod
    def _load(name: str, blob: Any) -> Any:
        return (lambda: _decode(name, ray.get(blob))) if blob is not None else None

    def match(self, a: str, b: str, blobs: list | None = None) -> tuple[bool, Any]:
        """Match one pair: ``(True, matches)``, or ``(False, message)`` when an image cannot be read.

        ``blobs``, when images are shipped, holds the two images' object refs (inside a list, so Ray
        does not fetch them unless the cache misses).
        """
        self.calls += 1
        if self.exit_at is not None and self.calls >= self.exit_at:
            logger.error("test hook %s: actor exits at pair %d", TEST_EXIT_ENV, self.calls)
            os._exit(1)
        ba, bb = blobs if blobs is not None else (None, None)
        try:
            return True, match_pair(self.matcher, self.cache, a, b, (self._load(a, ba), self._load(b, bb)))
        except ImageError as exc:
            return False, str(exc)


def _decode(name: str, data: bytes | None) -> np.ndarray:
    """Decode shipped image bytes exactly as :func:`pipeline.images.read_image` reads the file."""
    if data is None:
        raise ImageError(f"{name}: image file does not exist or cannot be read (on the driver)")
    with tempfile.TemporaryDirectory(prefix="pipeline-ray-") as tmp:
        path = Path(tmp) / Path(name).name
        path.write_bytes(data)
        try:
            return read_image(path)
        except ImageError as exc:
            raise ImageError(str(exc).replace(str(path), name)) from None


RemoteWorker = ray.remote(PairWorker)


@dataclass
class _Slot:
    """One worker slot of the pool: its current actor (replaced when it dies) and its queued pairs."""

    index: int
    actor: Any
    generation: int = 0
    restarts: int = 0
    pending: deque[Pair] = field(default_factory=deque)
    inflight: int = 0


@dataclass
class _Pool:
    """The actors of one matcher config and resource shape, reused by consecutive calls."""

    key: str
    matcher_config: dict
    slots: list[_Slot]
    signature: str


@dataclass
class _Session:
    started: bool = False  # this module started the Ray instance (so it shuts it down)
    pool: _Pool | None = None
    atexit: bool = False


_SESSION = _Session()


def _plain(node: Any) -> Any:
    """Plain dicts all the way down (config sections may be dict subclasses; actors get plain data)."""
    return {str(k): _plain(v) for k, v in node.items()} if isinstance(node, dict) else node


def _options(ray_conf: dict | None) -> dict:
    conf = {**DEFAULT_OPTIONS, **(ray_conf or {})}
    unknown = set(conf) - set(DEFAULT_OPTIONS)
    if unknown:
        raise ValueError(f"unknown ray options {sorted(unknown)}; known: {sorted(DEFAULT_OPTIONS)}")
    if int(conf["num_workers"]) < 1:
        raise ValueError(f"run.ray.num_workers must be at least 1, got {conf['num_workers']}")
    return conf


RAY_MIN_FREE_BYTES = 512 << 20  # a local Ray instance writes its session (sockets, logs) under its temp folder


def _check_temp_space() -> None:
    """ENOSPC naming Ray's temp folder when it has too little free space: Ray would otherwise wait ~30 s and
    fail with a port time-out that does not say why."""
    folder = Path(os.environ.get("RAY_TMPDIR") or tempfile.gettempdir())
    free = shutil.disk_usage(folder).free
    if free < RAY_MIN_FREE_BYTES:
        raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)}: Ray's temp folder has {free >> 20} MB free, it needs "
                      f"{RAY_MIN_FREE_BYTES >> 20} MB (set RAY_TMPDIR to a folder with room)", str(folder))


def connect(conf: dict) -> None:
    """Join the cluster at ``address``, or start a local instance sized to this machine."""
    if ray.is_initialized():
        return
    if conf["address"]:
        logger.info("ray: joining the cluster at %s", conf["address"])
        ray.init(address=str(conf["address"]), log_to_driver=False)
        _SESSION.started = False
    else:
        cpus = os.cpu_count() or 1
        need = int(conf["num_workers"]) * float(conf["cpus_per_worker"])
        if need > cpus:
            raise ValueError(f"run.ray: {conf['num_workers']} workers x {conf['cpus_per_worker']} CPUs need {need:g} CPUs, "
                             f"this machine has {cpus} (set run.ray.address to use a cluster)")
        _check_temp_space()
        logger.info("ray: starting a local instance with %d CPUs", cpus)
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        _SESSION.started = True
    if not _SESSION.atexit:
        atexit.register(shutdown)
        _SESSION.atexit = True


def _new_actor(pool_conf: dict, matcher_config: dict, exit_at: int | None = None) -> Any:
    cpus, gpus = float(pool_conf["cpus_per_worker"]), float(pool_conf["gpus_per_worker"])
    return RemoteWorker.options(num_cpus=cpus, num_gpus=gpus, max_restarts=0, max_task_retries=0,
                                scheduling_strategy="SPREAD").remote(matcher_config, max(1, round(cpus)), exit_at)


def _check_signatures(actors: list, expected: str | None, timeout: float) -> str:
    """Wait until the actors are up; return their common signature (raise if it differs from ``expected``)."""
    try:
        found = [signature_text(s) for s in ray.get([a.signature.remote() for a in actors], timeout=timeout)]
    except GetTimeoutError:
        raise RuntimeError(f"ray: the matcher workers did not start within {timeout:g} s (not enough free resources? "
                           f"cluster: {ray.cluster_resources()}, free: {ray.available_resources()})") from None
    except RayActorError as exc:
        raise RuntimeError(f"ray: a matcher worker could not start: {exc}") from None
    reference = expected if expected is not None else found[0]
    for sig in found:
        if sig != reference:
            raise RuntimeError("ray: a worker built a different matcher than the driver, so its matches would not be the "
                               f"local executor's (different device, weights or fallback?):\n  worker: {sig}\n  driver: {reference}")
    return reference


def _pool(matcher_config: dict, conf: dict, expected: str | None) -> _Pool:
    """The actors for these settings: the previous call's when they match, else new ones."""
    exit_at = os.environ.get(TEST_EXIT_ENV)
    shape = {k: conf[k] for k in ("address", "num_workers", "gpus_per_worker", "cpus_per_worker")}
    key = stage_key(matcher_config, shape, exit_at)
    pool = _SESSION.pool
    if pool is not None and pool.key == key and (expected is None or pool.signature == expected):
        return pool
    stop_actors()
    actors = [_new_actor(conf, matcher_config, int(exit_at) if exit_at and i == 0 else None)
              for i in range(int(conf["num_workers"]))]
    t0 = time.perf_counter()
    try:
        signature = _check_signatures(actors, expected, float(conf["start_timeout_s"]))
    except BaseException:
        for actor in actors:
            ray.kill(actor)
        raise
    logger.info("ray: %d matcher worker(s) up in %.1f s (%g CPU, %g GPU each)", len(actors), time.perf_counter() - t0,
                float(conf["cpus_per_worker"]), float(conf["gpus_per_worker"]))
    _SESSION.pool = _Pool(key, matcher_config, [_Slot(i, a) for i, a in enumerate(actors)], signature)
    return _SESSION.pool


def stop_actors() -> None:
    """Kill the matching actors (their CPUs and GPUs go back to Ray); the next matching starts new ones."""
    pool, _SESSION.pool = _SESSION.pool, None
    if pool is not None and ray.is_initialized():
        for slot in pool.slots:
            ray.kill(slot.actor)


def shutdown() -> None:
    """End the actors, and the Ray instance if this module started it (a joined cluster keeps running)."""
    stop_actors()
    if ray.is_initialized() and _SESSION.started:
        ray.shutdown()
    _SESSION.started = False


def actors() -> list:
    """The current pool's actor handles (for tests and tools)."""
    return [s.actor for s in _SESSION.pool.slots] if _SESSION.pool else []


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
    matcher records in the file (:func:`pipeline.match_pairs.matcher_facts`). ``ray_conf`` is the
    ``run.ray`` section plus the options in the module docstring. Same files and counts as
    :func:`pipeline.match_pairs.run` (``rotations`` and ``stop`` as there: once it says so no new pair is given
    out, the ones in flight are still written).
    """
    conf, matcher_config = _options(_plain(ray_conf or {})), _plain(matcher_config)
    image_dir, out = Path(image_dir), Path(out)
    connect(conf)
    pool = _pool(matcher_config, conf, signature_text(signature) if signature is not None else None)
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

    def __init__(self, pool: _Pool, conf: dict, image_dir: Path, cache_size: int, writer: MatchesWriter,
                 identities: dict[str, str] | None, counts: dict[str, int], rotations: dict[str, int] | None,
                 stop: Callable[[], bool] | None = None) -> None:
        self.pool, self.conf, self.writer, self.identities, self.counts = pool, conf, writer, identities, counts
        self.image_dir, self.cache_size, self.rotations = image_dir, cache_size, dict(rotations or {})
        self.stop = stop
        self.blobs = _Blobs(image_dir) if conf["ship_images"] else None
        self.window = max(1, int(conf["inflight_per_worker"]))
        self.inflight: dict[Any, tuple[_Slot, int, Pair]] = {}  # ref -> (slot, actor generation, pair)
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

    def _replace(self, slot: _Slot, exc: Exception) -> None:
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
        slot.actor = _new_actor(self.conf, self.pool.matcher_config)
        slot.generation += 1
        slot.inflight = 0  # the dead actor's other calls still come back (as errors) and are requeued one by one
        _check_signatures([slot.actor], self.pool.signature, float(self.conf["start_timeout_s"]))
        slot.actor.prepare.remote(str(self.image_dir), self.cache_size, self.rotations)
