"""Ray for this project: join the cluster at ``run.ray.address``, or start a local instance sized to this
machine (with a clear error when its temp folder is too small), and end it again at exit when this process
started it."""

from __future__ import annotations

import atexit
import errno
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import ray

logger = logging.getLogger(__name__)


@dataclass
class _Session:
    started: bool = False  # this process started the Ray instance (so it shuts it down)
    atexit: bool = False


_SESSION = _Session()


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
        atexit.register(disconnect)  # the actors die with the instance
        _SESSION.atexit = True




def disconnect() -> None:
    """End the Ray instance if this process started it (a joined cluster keeps running)."""
    if ray.is_initialized() and _SESSION.started:
        ray.shutdown()
    _SESSION.started = False
