"""A time budget for a whole run: each scene gets its share of the time left, and a scene that would
overrun its share is reconstructed with a cheaper config instead of eating later scenes' time.

Pass it as ``pipeline.run.runner.run(..., budget=budget)``; it serves scenes and IMC2025 datasets alike (a
unit: anything with a ``key`` and its image ``names``). Before each unit it

* predicts each scene's full-config seconds from its image count and image sizes
  (:func:`pipeline.run.cost.predict_scene`: the scene's "work");
* measures how long the previous scene took (elapsed time between two ``plan`` calls) against its
  prediction: the correction, measured time over predicted time of the scenes run so far (before
  any, ``correction``: 1 trusts the reference machine's rates);
* gives the scene ``share = time left * work / work of the scenes not done yet``;
* picks the first level of ``LEVELS`` whose estimated time (prediction x correction x the level's
  cost) fits the share, and returns the config changed for that level; before anything is measured
  the prediction may be off by the machine (a GPU, a slower CPU), so it then has to fit twice over
  (``UNMEASURED_MARGIN``) before a level is skipped;
* when nearly out of time (less than ``reserve_seconds`` left) with nothing measured yet, returns the
  cheapest level (low-resolution SIFT, few keypoints and pairs) so the remaining scenes still get quick
  poses; once measured, the estimate decides (the cheapest level when none fits).

Each decision keeps the prediction and, once the scene is done (``finish`` after the last one), what
it took: the notebook prints them side by side.

The runner writes fallback rows for every image it cannot register, so whatever the budget decides
the submission keeps every row. One ``TimeBudget`` serves one ``run`` call (``elapsed`` restarts at
0 with every run): build it with the time left when that run starts.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import with_values
from pipeline.infra.deadline import Deadline
from pipeline.infra.failures import InputError
from pipeline.layout import SceneInput
from pipeline.run.cost import mean_megapixels, predict_scene

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Level:
    """One degradation step: image sizes, keypoints and retrieval partners scaled by ``scale``.

    ``cost`` is the time relative to the full config (matching time grows with pixels, so about
    ``scale ** 2``); ``sift`` switches the matcher to SIFT (cheaper than TopicFM on any device).
    """

    name: str
    scale: float
    cost: float
    sift: bool = False


UNMEASURED_MARGIN = 2.0  # before any scene is measured, a level is skipped only when half its estimate overruns


LEVELS: tuple[Level, ...] = (
    Level("full", 1.0, 1.0),
    Level("reduced", 0.75, 0.75**2),
    Level("low", 0.5, 0.5**2),
    Level("minimal", 0.35, 0.05, sift=True),
)

MIN_SIZE = {"topicfm": 480, "sift": 480}  # longest side never goes below this


class BudgetError(InputError):
    """A time budget that is not a positive, finite number of hours; the message names where it came from."""


def budget_seconds(hours: object, what: str = "--budget-hours") -> float:
    """Seconds of a budget given in hours (a number or its text); BudgetError for nan, inf, zero, negatives
    and text that is not a number."""
    try:
        value = float(hours)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise BudgetError(f"{what} {str(hours)[:40]!r}: not a number of hours") from None
    if not math.isfinite(value) or value <= 0:
        raise BudgetError(f"{what} {value}: must be a positive, finite number of hours")
    return value * 3600.0


MIN_KEYPOINTS = 512
MIN_TOP_K = 3


@dataclass
class Decision:
    """What the budget chose for one scene, and why (for the log and the notebook's table)."""

    scene: str
    level: str
    elapsed: float
    share: float
    estimate: float  # full-config seconds: the prediction times the correction at the time
    changes: dict[str, tuple[object, object]] = field(default_factory=dict)
    predicted: float = 0.0  # seconds predicted at the chosen level (estimate x its cost)
    took: float | None = None  # seconds it took (set when the next scene starts, or by finish)

    def describe(self) -> str:
        """One line: level, share, estimate, each changed key ``old -> new``, and the time taken."""
        changed = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in self.changes.items()) or "no changes"
        took = f"; predicted {self.predicted:.0f}s, took {self.took:.0f}s" if self.took is not None else ""
        return (f"{self.scene}: level {self.level} (share {self.share:.0f}s, full-config estimate {self.estimate:.0f}s; "
                f"{changed}{took})")


def _round32(value: float) -> int:
    return max(32, int(round(value / 32.0)) * 32)


def degrade(config: dict, level: Level) -> tuple[dict, dict[str, tuple[object, object]]]:
    """Return ``config`` changed for ``level`` (through :func:`pipeline.config.with_values`, as every change
    of a config) and the changes as ``{dotted key: (old, new)}``."""
    changes: dict[str, tuple[object, object]] = {}

    def set_key(path: str, value: object) -> None:
        node = config
        for part in path.split("."):
            node = node[part]
        if node != value:
            changes[path] = (node, value)

    if level.scale < 1.0 or level.sift:
        for name in ("topicfm", "sift"):
            size = config["matcher"][name]["max_size"]
            if size:
                set_key(f"matcher.{name}.max_size", max(MIN_SIZE[name], _round32(size * level.scale)))
        set_key("matcher.sift.max_keypoints", max(MIN_KEYPOINTS, int(config["matcher"]["sift"]["max_keypoints"] * level.scale)))
        if level.sift:
            set_key("matcher.name", "sift")
        pairs = config["pairs"]
        set_key("pairs.retrieval.top_k", max(MIN_TOP_K, int(round(pairs["retrieval"]["top_k"] * level.scale))))
        # Lowering exhaustive_below only matters (and only works) when another pair strategy is configured.
        if "exhaustive" not in pairs["strategies"] and pairs["exhaustive_below"]:
            set_key("pairs.exhaustive_below", max(2, int(pairs["exhaustive_below"] * level.scale)))
    return with_values(config, {k: new for k, (_, new) in changes.items()}), changes


class TimeBudget:
    """Splits ``total_seconds`` over the scenes of one run; ``plan`` is the hook ``run`` calls per scene.

    ``images_per_scene`` maps ``dataset/scene`` keys to image counts (scenes ``plan`` meets that are
    not listed are added with their own count), ``megapixels`` optionally their mean image size (else
    read from the images' headers when ``plan`` meets the scene, 0.3 for scenes not met yet).
    ``correction`` is the prior factor on the predictions until a scene has been measured; ``device``
    where TopicFM runs (cpu | cuda); ``reserve_seconds`` is the time left below which every scene gets
    the cheapest level. ``clock`` (seconds, default ``time.monotonic``) is what the units' deadlines
    are measured with.
    """

    def __init__(self, total_seconds: float, images_per_scene: Mapping[str, int], correction: float = 1.0,
                 reserve_seconds: float = 120.0, levels: tuple[Level, ...] = LEVELS,
                 clock: Callable[[], float] = time.monotonic, megapixels: Mapping[str, float] | None = None,
                 device: str = "cpu") -> None:
        if total_seconds <= 0:
            logger.warning("time budget of %.0fs: every scene gets the cheapest config", total_seconds)
        self.total_seconds = float(total_seconds)
        self.images = dict(images_per_scene)
        self.megapixels = dict(megapixels or {})
        self.device = device
        self.prior = float(correction)
        self.reserve_seconds = float(reserve_seconds)
        self.levels = levels
        self.clock = clock
        self.decisions: list[Decision] = []
        self._done: set[str] = set()
        self._seconds: dict[str, float] = {}  # per scene: time measured (in this run and recorded earlier)
        self._units: dict[str, float] = {}  # per scene measured in this run: work * level cost
        self._current: tuple[str, float, float] | None = None  # scene, elapsed at its start, its work * cost

    @property
    def measured(self) -> bool:
        """Whether a scene of this run has been measured."""
        return sum(self._units.values()) > 0

    @property
    def correction(self) -> float:
        """Measured seconds over predicted seconds of the scenes run so far (the prior before any)."""
        units = sum(self._units.values())
        if units > 0:
            return sum(self._seconds.get(k, 0.0) for k in self._units) / units
        return self.prior

    def work(self, key: str, config: dict) -> float:
        """Predicted full-config seconds of scene ``key`` (:func:`pipeline.run.cost.predict_scene`)."""
        return predict_scene(self.images[key], self.megapixels.get(key, 0.3), config, self.device).total

    def record(self, key: str, seconds: float) -> None:
        """Add time already spent on scene ``key`` before this run (e.g. matching it in a stage-by-stage
        run); it counts once this run has measured the scene, so cached stages do not make it look cheap."""
        self._seconds[key] = self._seconds.get(key, 0.0) + float(seconds)

    def finish(self, elapsed: float) -> None:
        """The scene ``plan`` was last called for is done at ``elapsed`` seconds since the run started."""
        if self._current is None:
            return
        key, start, units = self._current
        self._done.add(key)
        if elapsed >= start and units > 0:
            self._seconds[key] = self._seconds.get(key, 0.0) + elapsed - start
            self._units[key] = units
        self.decisions[-1].took = max(0.0, elapsed - start)
        self._current = None

    def plan(self, scene: SceneInput, config: dict, elapsed: float) -> dict:
        """The config for ``scene`` (a scene or an IMC2025 dataset: its ``key`` and ``names``) given ``elapsed``
        seconds since the run started (see the module docstring); ``decisions[-1].share`` is its time."""
        self.finish(elapsed)
        self.images.setdefault(scene.key, len(scene.names))
        if scene.key not in self.megapixels and getattr(scene, "image_dir", None) is not None:
            self.megapixels[scene.key] = mean_megapixels([Path(scene.image_dir) / n for n in scene.names])
        work = self.work(scene.key, config)
        pending = work + sum(self.work(k, config) for k in self.images if k != scene.key and k not in self._done)
        left = self.total_seconds - elapsed
        share = max(0.0, left) * work / pending if pending > 0 else max(0.0, left)
        estimate = self.correction * work
        margin = 1.0 if self.measured else UNMEASURED_MARGIN

        if not self.measured and left <= self.reserve_seconds:
            level, why = self.levels[-1], f"nearly out of time ({left:.0f}s left, reserve {self.reserve_seconds:.0f}s)"
        else:
            fitting = [lv for lv in self.levels if estimate * lv.cost <= share * margin]
            level = fitting[0] if fitting else self.levels[-1]
            why = (f"estimate {estimate * level.cost:.0f}s at this level"
                   + ("" if self.measured else " (nothing measured yet: the reference machine's rates)"))
        scene_config, changes = degrade(config, level)
        decision = Decision(scene.key, level.name, elapsed, share, estimate, changes, predicted=estimate * level.cost)
        self.decisions.append(decision)
        log = logger.info if level is self.levels[0] else logger.warning
        log("time budget: %s; %s", decision.describe(), why)
        self._current = (scene.key, elapsed, work * level.cost)  # correction: seconds per predicted second
        return scene_config

    def deadline(self) -> Deadline:
        """The deadline of the unit ``plan`` was last called for: its share from now."""
        return Deadline.after(self.decisions[-1].share, self.clock)

    def table(self) -> str:
        """The decisions so far as a Markdown table."""
        lines = ["| scene | level | started at | share | full-config estimate | predicted | took | changes |",
                 "|---|---|---|---|---|---|---|---|"]
        for d in self.decisions:
            took = f"{d.took:.0f}s" if d.took is not None else "-"
            changes = "; ".join(f"{k}: {a} -> {b}" for k, (a, b) in d.changes.items()) or "-"
            lines.append(f"| {d.scene} | {d.level} | {d.elapsed:.0f}s | {d.share:.0f}s | {d.estimate:.0f}s | "
                         f"{d.predicted:.0f}s | {took} | {changes} |")
        return "\n".join(lines)
