"""The time one unit of a run (a scene, or an IMC2025 dataset) is given by the time budget, and how its
stages share it when it runs out: matching stops first, so that what it matched is verified and mapped
(:class:`Deadline`). :mod:`pipeline.run.budget` decides the shares."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

# The share of a unit's time that matching may use when it runs out: the rest is kept for verifying and mapping
# what was matched (at least AFTER_MATCHING_MIN_S, or half the share when it is shorter).
MATCHING_SHARE = 0.7
AFTER_MATCHING_MIN_S = 20.0
MIN_MAPPING_S = 20.0  # a mapping near or past the unit's end still gets this much, once per unit (then FLOOR)
MAPPING_FLOOR_S = 5.0  # the least one mapping is ever given: COLMAP returns the models it has by then


@dataclass(frozen=True)
class Deadline:
    """The time a unit of a run (a scene or an IMC2025 dataset) is given, as values of ``clock`` (seconds;
    ``time.monotonic``), and how its stages share it when it runs out: matching stops first
    (:attr:`matching_end`), so that what it matched is verified (until :attr:`end`) and mapped
    (:meth:`mapping_seconds`)."""

    start: float
    end: float
    clock: Callable[[], float] = field(default=time.monotonic, compare=False, repr=False)

    @classmethod
    def after(cls, seconds: float, clock: Callable[[], float] = time.monotonic) -> Deadline:
        """The deadline ``seconds`` from now."""
        now = clock()
        return cls(now, now + max(0.0, float(seconds)), clock)

    def left(self) -> float:
        """Seconds to the end (negative past it)."""
        return self.end - self.clock()

    def past(self) -> bool:
        """Whether the end has passed."""
        return self.clock() >= self.end

    @property
    def matching_end(self) -> float:
        """When matching (and the orientation look before it) stops taking new pairs."""
        length = self.end - self.start
        reserve = max(min(AFTER_MATCHING_MIN_S, 0.5 * length), (1.0 - MATCHING_SHARE) * length)
        return self.end - reserve

    def matching_past(self) -> bool:
        """Whether matching (and the orientation look) should stop taking new pairs."""
        return self.clock() >= self.matching_end

    def mapping_seconds(self) -> float:
        """The soft limit of one mapping started now: the time left, but near or past the end MIN_MAPPING_S
        counted from the end (shared by every mapping after it), and never below MAPPING_FLOOR_S."""
        left = self.left()
        if left >= MIN_MAPPING_S:
            return left
        return max(MAPPING_FLOOR_S, min(MIN_MAPPING_S, left + MIN_MAPPING_S))
