"""Benchmark stage 2 on Ray against the local executor, on the synthetic ring, in one invocation.

    python bench/bench_ray.py                      # 60 views, SIFT (configs/fast_cpu.yaml), retrieval pairs
    python bench/bench_ray.py --images 30 --writer-pairs 500

Runs, on the same pairs (the pipeline's own pair selection) and in this order:
1. the local executor (``pipeline.stages.matches.run``) with 1 torch / OpenCV thread;
2. Ray with 1 worker x 1 CPU (the per-pair overhead of Ray against 1.);
3. Ray with ``--workers`` (2) workers x 1 CPU (the speed-up against 1.).
Each Ray run starts its actors first (timed separately as "start": ``ray.init`` plus actors up with their
matcher loaded); the timed part is the matching itself, images decoded and features extracted by each actor.
Wall time and CPU time (this process plus the actors) are both given: on a shared machine the wall
times follow the load, the CPU times much less.
Every run's matches are checked equal, pair by pair, to the local run's. Then the driver's single
HDF5 writer alone: ``--writer-pairs`` synthetic results of ``--writer-matches`` matches each written with
``MatchesWriter`` (one flush per pair, as in a run), in pairs/s. The load average is printed, since the
machine may be shared. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline import pairing as pairs  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.io.matches_h5 import MatchesWriter, read_matches  # noqa: E402
from pipeline.matchers.provider import MatcherProvider  # noqa: E402
from pipeline.ray import actors  # noqa: E402
from pipeline.ray import matching as ray_matching  # noqa: E402
from pipeline.stages.matches import match_locally  # noqa: E402
from pipeline.synth import make_scene  # noqa: E402

logger = logging.getLogger("bench_ray")


def load() -> str:
    """The 1/5/15-minute load averages."""
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def total_matches(path: Path, todo: list[tuple[str, str]]) -> int:
    return sum(len(m["confidence"]) for m in read_matches(path, todo).values())


def same_matches(path: Path, reference: Path, todo: list[tuple[str, str]]) -> bool:
    got, want = read_matches(path, todo), read_matches(reference, todo)
    return all(np.array_equal(got[p][k], want[p][k]) for p in todo for k in want[p])


def actor_stats() -> list[dict[str, float]]:
    """The current actors' counters (pairs, images decoded / extracted, CPU seconds), one dict per actor."""
    return actors.pool_stats()


def writer_throughput(tmp: Path, n_pairs: int, n_matches: int) -> tuple[float, float]:
    """Pairs per wall second and per CPU second the single MatchesWriter sustains for results of ``n_matches``
    matches (one flush per pair)."""
    rng = np.random.default_rng(0)
    result = {"keypoints0": rng.uniform(0, 1000, (n_matches, 2)).astype(np.float32),
              "keypoints1": rng.uniform(0, 1000, (n_matches, 2)).astype(np.float32),
              "confidence": rng.uniform(0, 1, n_matches).astype(np.float32)}
    names = [f"{i:04d}.png" for i in range(int(np.ceil(np.sqrt(2 * n_pairs))) + 2)]
    todo = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]][:n_pairs]
    writer = MatchesWriter(tmp / f"writer-{n_matches}.h5", "bench")
    t0, c0 = time.perf_counter(), time.process_time()
    for a, b in todo:
        writer.write(a, b, result, "x|y")
    writer.close()
    return len(todo) / (time.perf_counter() - t0), len(todo) / (time.process_time() - c0)


def main() -> None:
    """Run the benchmark and print its tables."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default="configs/fast_cpu.yaml")
    ap.add_argument("--set", action="append", default=[], help="config overrides, section.key=value")
    ap.add_argument("--writer-pairs", type=int, default=1000)
    ap.add_argument("--writer-matches", type=int, nargs="+", default=[1000, 5000])
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("pipeline").setLevel(logging.WARNING)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    config = load_config(REPO / args.config, args.set)
    load_before = load()
    with tempfile.TemporaryDirectory(prefix="bench_ray_") as tmp_name:
        tmp = Path(tmp_name)
        scene = make_scene(tmp / "data", n_images=args.images, seed=0)
        todo, _ = pairs.select_pairs(scene.image_dir, scene.names, config["pairs"], config["matcher"]["topicfm"])
        matcher = MatcherProvider(config).get()
        logger.info("%d views, %d pairs, matcher %s; load %s", args.images, len(todo), matcher.name, load_before)

        rows: list[tuple[str, float, float, float, int, str, int, bool]] = []
        t0, c0 = time.perf_counter(), time.process_time()
        match_locally(matcher, scene.image_dir, todo, tmp / "local.h5")
        local, local_cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append(("local, 1 thread", 0.0, local, local_cpu, len(scene.names), "1.00",
                     total_matches(tmp / "local.h5", todo), True))
        logger.info("local: %.1f s", local)

        conf = {**config["matcher"], "name": matcher.name}
        times: dict[int, float] = {}
        cpus: dict[int, float] = {}
        estimates: dict[int, float] = {}
        for workers in (1, args.workers):
            ray_conf = {**config["run"]["ray"], "num_workers": workers, "cpus_per_worker": 1.0, "gpus_per_worker": 0.0}
            out = tmp / f"ray-{workers}.h5"
            t0 = time.perf_counter()
            ray_matching.run(conf, scene.image_dir, [], tmp / f"warm-{workers}.h5", None, ray_conf,
                             signature=matcher.signature())  # ray.init (first time) + actors with their matcher
            start = time.perf_counter() - t0
            before = actor_stats()
            t0, c0 = time.perf_counter(), time.process_time()
            ray_matching.run(conf, scene.image_dir, todo, out, None, ray_conf, signature=matcher.signature())
            times[workers], driver_cpu = time.perf_counter() - t0, time.process_time() - c0
            after = actor_stats()
            actor_cpu = [a["cpu_s"] - b["cpu_s"] for a, b in zip(after, before)]
            cpus[workers] = driver_cpu + sum(actor_cpu)
            # on idle cores: the busiest actor, or all the CPU work spread over the cores, whichever is longer
            estimates[workers] = local_cpu / max(max(actor_cpu), cpus[workers] / (os.cpu_count() or 1))
            rows.append((f"ray, {workers} worker(s) x 1 CPU", start, times[workers], cpus[workers],
                         int(sum(a["images"] - b["images"] for a, b in zip(after, before))), f"{local / times[workers]:.2f}",
                         total_matches(out, todo), same_matches(out, tmp / "local.h5", todo)))
            logger.info("ray %d: driver CPU %.1f s, actors CPU %s s, pairs per actor %s", workers, driver_cpu,
                        [round(c, 1) for c in actor_cpu], [int(a["pairs"] - b["pairs"]) for a, b in zip(after, before)])
            logger.info("ray %d: start %.1f s, match %.1f s", workers, start, times[workers])
        actors.shutdown()

        writer = {m: writer_throughput(tmp, args.writer_pairs, m) for m in args.writer_matches}
    n = len(todo)
    overhead, cpu_overhead = (times[1] - local) / n * 1000, (cpus[1] - local_cpu) / n * 1000
    lines = [
        f"Synthetic ring, {args.images} views 640x480, {n} pairs ({args.config}, matcher {matcher.name}); "
        f"{os.cpu_count()} CPU cores, load average (1/5/15 min) {load_before} before, {load()} after.",
        "",
        "| executor | start (s) | match, wall (s) | wall ms/pair | CPU (s) | CPU ms/pair | images extracted "
        "| speed-up vs local (wall) | matches | same as local |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    lines += [f"| {name} | {start:.1f} | {t:.1f} | {t / n * 1000:.1f} | {c:.1f} | {c / n * 1000:.1f} | {im} | {sp} | {m} "
              f"| {'yes' if same else 'NO'} |" for name, start, t, c, im, sp, m, same in rows]
    lines += ["", "CPU = this process plus the actors' processes (Ray's own daemons not counted).", "",
              f"Ray overhead per pair at 1 worker: wall {overhead:+.1f} ms ({times[1] / local:.2f}x the local time), "
              f"CPU {cpu_overhead:+.1f} ms ({cpus[1] / local_cpu:.2f}x).",
              f"Speed-up expected on idle cores, from the CPU times: {args.workers} workers "
              f"{estimates[args.workers]:.2f}x (local CPU / max(busiest actor, all CPU / {os.cpu_count()} cores)).",
              "", f"Driver's single writer (MatchesWriter, one flush per pair, {args.writer_pairs} pairs):", "",
              "| matches per pair | pairs/s (wall) | pairs per CPU-s |", "|---:|---:|---:|"]
    lines += [f"| {m} | {r:.0f} | {c:.0f} |" for m, (r, c) in writer.items()]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
