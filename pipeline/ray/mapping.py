"""The parts of a large scene mapped as Ray tasks (``run.executor: ray``; :mod:`pipeline.sfm.partitioned`).

Each part's database travels to the task as bytes through Ray's object store and its models come back as the
bytes of their COLMAP files, so a part is mapped on whichever node has a free CPU, with no shared storage; the
task runs :func:`pipeline.sfm.mapper.map_part` (the function the local executor runs) in a child process of the
worker, so a COLMAP crash takes down neither the worker nor the driver. The driver writes what comes back where
the local executor would have, so the join that follows cannot tell the two apart. Each task reserves one CPU
(``run.ray.cpus_per_worker``; the matching actors are stopped first, their CPUs are the parts') and reports the
node it ran on.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from pathlib import Path

import ray

from pipeline.infra.isolation import run_isolated
from pipeline.infra.progress import progress
from pipeline.ray.actors import stop_actors
from pipeline.ray.cluster import connect
from pipeline.sfm.mapper import PartJob, PartsExecutor, map_part

logger = logging.getLogger(__name__)


def _folder_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``, by its path relative to it."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _map_remote(conf: dict, seed: int, database: bytes, image_dir: str, soft: float | None,
                timeout: float | None) -> tuple[dict, dict[str, bytes]]:
    """One part mapped on a worker, in a scratch folder of its own: (its info with the node, its model files)."""
    with tempfile.TemporaryDirectory(prefix="pipeline-part-") as scratch:
        db = Path(scratch) / "database.db"
        db.write_bytes(database)
        out = Path(scratch) / "models"
        info = run_isolated(map_part, (conf, seed, db, Path(image_dir), out, soft), f"mapping of a part ({db})",
                            timeout, disk=Path(scratch))
        return {**info, "node": ray.get_runtime_context().get_node_id()}, _folder_bytes(out)


def parts_executor(ray_conf: dict) -> PartsExecutor:
    """A :data:`pipeline.sfm.mapper.PartsExecutor` mapping each part as a Ray task (``ray_conf``: ``run.ray``)."""

    def execute(jobs: list[PartJob], timeout: float | None) -> list[dict]:
        connect(ray_conf)
        stop_actors()  # the matching actors are done with this scene: their CPUs map the parts
        task = ray.remote(num_cpus=float(ray_conf["cpus_per_worker"]), max_retries=int(ray_conf["max_restarts"]))(
            _map_remote)
        refs = [task.remote(conf, seed, Path(db).read_bytes(), str(image_dir), soft, timeout)
                for conf, seed, db, image_dir, _, soft in jobs]
        infos: list[dict] = []
        try:
            for ref, job in zip(progress(refs, desc="mapping parts", unit="part"), jobs):
                info, files = ray.get(ref)
                out = Path(job[4])
                for rel, data in files.items():
                    (out / rel).parent.mkdir(parents=True, exist_ok=True)
                    (out / rel).write_bytes(data)
                out.mkdir(parents=True, exist_ok=True)
                infos.append(info)
        except BaseException:  # one part failed (or Ctrl-C): the others give their CPUs back now
            for ref in refs:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise
        nodes = sorted({i["node"] for i in infos})
        logger.info("ray: %d part(s) mapped on %d node(s)", len(jobs), len(nodes))
        return infos

    return execute
