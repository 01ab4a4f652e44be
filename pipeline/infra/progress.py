"""Progress bars on long loops: drawn on a terminal only.

Where stderr is not a terminal (a notebook, a log file, CI) a bar's redraws would be hundreds of
output chunks, so none is drawn there; each stage logs one line when it ends instead
(:func:`pipeline.run.scene.reconstruct_scene`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tqdm import tqdm


def progress(iterable: Iterable | None = None, total: int | None = None, desc: str = "", unit: str = "it") -> Any:
    """A tqdm bar over ``iterable`` (or of ``total`` steps), shown only on a terminal, gone when done."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, disable=None, mininterval=0.5)
