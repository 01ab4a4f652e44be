"""The matcher actors: long-lived Ray actors that each build their matcher once and match pairs asked of them,
with an LRU of decoded images (or SIFT features). A pool serves one matcher config and resource shape, and
is reused by the next call with the same; every actor's matcher signature must equal the driver's."""

from __future__ import annotations

import logging
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import ray
import torch
from ray.exceptions import GetTimeoutError, RayActorError

from pipeline.io.digest import stage_key
from pipeline.io.images import ImageError, read_image
from pipeline.io.matches_h5 import signature_text
from pipeline.io.pairs_file import Pair
from pipeline.matchers.base import FeatureMatcher, Matcher
from pipeline.matchers.pair_matching import ImageCache, match_pair
from pipeline.matchers.provider import MatcherProvider
from pipeline.ray.cluster import disconnect

logger = logging.getLogger(__name__)


class PairWorker:
    """One Ray actor's state: the loaded matcher and an LRU of decoded images or per-image features."""

    def __init__(self, matcher_config: dict, threads: int = 1) -> None:
        torch.set_num_threads(max(1, threads))
        cv2.setNumThreads(max(1, threads))
        self.matcher: Matcher = MatcherProvider({"matcher": matcher_config}).get()
        self.features = isinstance(self.matcher, FeatureMatcher)
        self.calls = 0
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
        ba, bb = blobs if blobs is not None else (None, None)
        try:
            return True, match_pair(self.matcher, self.cache, a, b, (self._load(a, ba), self._load(b, bb)))
        except ImageError as exc:
            return False, str(exc)


def _decode(name: str, data: bytes | None) -> np.ndarray:
    """Decode shipped image bytes exactly as :func:`pipeline.io.images.read_image` reads the file."""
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
class Slot:
    """One worker slot of the pool: its current actor (replaced when it dies) and its queued pairs."""

    index: int
    actor: Any
    generation: int = 0
    restarts: int = 0
    pending: deque[Pair] = field(default_factory=deque)
    inflight: int = 0


@dataclass
class Pool:
    """The actors of one matcher config and resource shape, reused by consecutive calls."""

    key: str
    matcher_config: dict
    slots: list[Slot]
    signature: str



def plain(node: Any) -> Any:
    """Plain dicts all the way down (config sections may be dict subclasses; actors get plain data)."""
    return {str(k): plain(v) for k, v in node.items()} if isinstance(node, dict) else node


@dataclass
class _PoolSession:
    pool: Pool | None = None


_SESSION = _PoolSession()


def new_actor(pool_conf: dict, matcher_config: dict) -> Any:
    """One matcher actor with the pool's resources (spread over the cluster's nodes)."""
    cpus, gpus = float(pool_conf["cpus_per_worker"]), float(pool_conf["gpus_per_worker"])
    return RemoteWorker.options(num_cpus=cpus, num_gpus=gpus, max_restarts=0, max_task_retries=0,
                                scheduling_strategy="SPREAD").remote(matcher_config, max(1, round(cpus)))


def check_signatures(actors: list, expected: str | None, timeout: float) -> str:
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


def get_pool(matcher_config: dict, conf: dict, expected: str | None) -> Pool:
    """The actors for these settings: the previous call's when they match, else new ones."""
    shape = {k: conf[k] for k in ("address", "num_workers", "gpus_per_worker", "cpus_per_worker")}
    key = stage_key(matcher_config, shape)
    pool = _SESSION.pool
    if pool is not None and pool.key == key and (expected is None or pool.signature == expected):
        return pool
    stop_actors()
    actors = [new_actor(conf, matcher_config) for _ in range(int(conf["num_workers"]))]
    t0 = time.perf_counter()
    try:
        signature = check_signatures(actors, expected, float(conf["start_timeout_s"]))
    except BaseException:
        for actor in actors:
            ray.kill(actor)
        raise
    logger.info("ray: %d matcher worker(s) up in %.1f s (%g CPU, %g GPU each)", len(actors), time.perf_counter() - t0,
                float(conf["cpus_per_worker"]), float(conf["gpus_per_worker"]))
    _SESSION.pool = Pool(key, matcher_config, [Slot(i, a) for i, a in enumerate(actors)], signature)
    return _SESSION.pool


def stop_actors() -> None:
    """Kill the matching actors (their CPUs and GPUs go back to Ray); the next matching starts new ones."""
    pool, _SESSION.pool = _SESSION.pool, None
    if pool is not None and ray.is_initialized():
        for slot in pool.slots:
            ray.kill(slot.actor)


def shutdown() -> None:
    """End the actors, and the Ray instance if this process started it (a joined cluster keeps running)."""
    stop_actors()
    disconnect()




def pool_stats() -> list[dict[str, float]]:
    """The current pool's counters, one dict per actor (pairs asked for, images decoded, CPU seconds)."""
    pool = _SESSION.pool
    return ray.get([s.actor.stats.remote() for s in pool.slots]) if pool is not None else []
