"""A time budget for a whole run: each scene gets its share of the time left, and a scene that would
overrun its share is reconstructed with a cheaper config instead of eating later scenes' time.

Pass it as ``pipeline.run.runner.run(..., budget=budget)``; it serves scenes and IMC2025 datasets alike (a
unit: anything with a ``key`` and its image ``names``). Before each unit it

* measures how long the previous scene took (elapsed time between two ``plan`` calls), as seconds
  per unit of work, where a scene's work is its expected number of pairs plus its images;
* gives the scene ``share = time left * work / work of the scenes not done yet``;
* picks the first level of ``LEVELS`` whose estimated time fits the share (before any measurement,
  with no prior rate, the full config), and returns the config changed for that level;
* when nearly out of time (less than ``reserve_seconds`` left) with nothing measured yet, returns the
  cheapest level (low-resolution SIFT, few keypoints and pairs) so the remaining scenes still get quick
  poses; once a rate is measured, the estimate decides (the cheapest level when none fits).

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

from pipeline.config import with_values
from pipeline.infra.deadline import Deadline
from pipeline.infra.failures import InputError
from pipeline.layout import SceneInput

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
    estimate: float | None
    changes: dict[str, tuple[object, object]] = field(default_factory=dict)

    def describe(self) -> str:
        """One line: level, share, estimate and each changed key ``old -> new``."""
        est = f"{self.estimate:.0f}s" if self.estimate is not None else "unknown"
        changed = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in self.changes.items()) or "no changes"
        return f"{self.scene}: level {self.level} (share {self.share:.0f}s, full-config estimate {est}; {changed})"


def scene_work(n_images: int, pairs_conf: Mapping) -> float:
    """Expected work of a scene: its number of pairs (exhaustive or ``top_k`` per image) plus its images."""
    if "exhaustive" in pairs_conf["strategies"] or n_images < int(pairs_conf["exhaustive_below"]):
        pairs = n_images * (n_images - 1) / 2
    else:
        pairs = n_images * int(pairs_conf["retrieval"]["top_k"])
    return float(pairs + n_images)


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
    not listed are added with their own count). ``seconds_per_unit`` is an optional prior rate (seconds
    per pair-or-image at the full config) used until a scene has been measured; ``reserve_seconds``
    is the time left below which every scene gets the cheapest level. ``clock`` (seconds, default
    ``time.monotonic``) is what the units' deadlines are measured with.
    """

    def __init__(self, total_seconds: float, images_per_scene: Mapping[str, int], seconds_per_unit: float | None = None,
                 reserve_seconds: float = 120.0, levels: tuple[Level, ...] = LEVELS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if total_seconds <= 0:
            logger.warning("time budget of %.0fs: every scene gets the cheapest config", total_seconds)
        self.total_seconds = float(total_seconds)
        self.images = dict(images_per_scene)
        self.prior_rate = seconds_per_unit
        self.reserve_seconds = float(reserve_seconds)
        self.levels = levels
        self.clock = clock
        self.decisions: list[Decision] = []
        self._done: set[str] = set()
        self._seconds: dict[str, float] = {}  # per scene: time measured (in this run and recorded earlier)
        self._units: dict[str, float] = {}  # per scene measured in this run: work * level cost
        self._current: tuple[str, float, float] | None = None  # scene, elapsed at its start, its work * cost

    @property
    def rate(self) -> float | None:
        """Measured seconds per unit of full-config work (the prior until a scene has been measured)."""
        units = sum(self._units.values())
        if units > 0:
            return sum(self._seconds.get(k, 0.0) for k in self._units) / units
        return self.prior_rate

    def record(self, key: str, seconds: float) -> None:
        """Add time already spent on scene ``key`` before this run (e.g. matching it in a stage-by-stage
        run); it counts once this run has measured the scene, so cached stages do not make it look cheap."""
        self._seconds[key] = self._seconds.get(key, 0.0) + float(seconds)

    def _finish_current(self, elapsed: float) -> None:
        if self._current is None:
            return
        key, start, units = self._current
        self._done.add(key)
        if elapsed >= start and units > 0:
            self._seconds[key] = self._seconds.get(key, 0.0) + elapsed - start
            self._units[key] = units
        self._current = None

    def plan(self, scene: SceneInput, config: dict, elapsed: float) -> dict:
        """The config for ``scene`` (a scene or an IMC2025 dataset: its ``key`` and ``names``) given ``elapsed``
        seconds since the run started (see the module docstring); ``decisions[-1].share`` is its time."""
        self._finish_current(elapsed)
        self.images.setdefault(scene.key, len(scene.names))
        pairs_conf = config["pairs"]
        work = scene_work(self.images[scene.key], pairs_conf)
        pending = work + sum(scene_work(n, pairs_conf) for k, n in self.images.items() if k != scene.key and k not in self._done)
        left = self.total_seconds - elapsed
        share = max(0.0, left) * work / pending if pending > 0 else max(0.0, left)
        rate = self.rate
        estimate = rate * work if rate is not None else None

        if estimate is None and left <= self.reserve_seconds:
            level, why = self.levels[-1], f"nearly out of time ({left:.0f}s left, reserve {self.reserve_seconds:.0f}s)"
        elif estimate is None:
            level, why = self.levels[0], "no measurement yet"
        else:
            fitting = [lv for lv in self.levels if estimate * lv.cost <= share]
            level = fitting[0] if fitting else self.levels[-1]
            why = f"estimate {estimate * level.cost:.0f}s at this level"
        scene_config, changes = degrade(config, level)
        decision = Decision(scene.key, level.name, elapsed, share, estimate, changes)
        self.decisions.append(decision)
        log = logger.info if level is self.levels[0] else logger.warning
        log("time budget: %s; %s", decision.describe(), why)
        self._current = (scene.key, elapsed, work * level.cost)
        return scene_config

    def deadline(self) -> Deadline:
        """The deadline of the unit ``plan`` was last called for: its share from now."""
        return Deadline.after(self.decisions[-1].share, self.clock)

    def table(self) -> str:
        """The decisions so far as a Markdown table."""
        lines = ["| scene | level | started at | share | full-config estimate | changes |", "|---|---|---|---|---|---|"]
        for d in self.decisions:
            est = f"{d.estimate:.0f}s" if d.estimate is not None else "-"
            changes = "; ".join(f"{k}: {a} -> {b}" for k, (a, b) in d.changes.items()) or "-"
            lines.append(f"| {d.scene} | {d.level} | {d.elapsed:.0f}s | {d.share:.0f}s | {est} | {changes} |")
        return "\n".join(lines)
