"""Fixed-rate loop with monotonic deadline scheduling.

Tick k is due at ``start + k * period``: deadlines come from the start time, not from the end
of the previous tick, so the rate does not drift. A tick that ends after the next deadline is an
overrun: it is counted and logged, and the missed deadlines are skipped (never run back to back
to "catch up", which would burst stale commands).

Between ticks the loop waits in :func:`companion.vehicle.link.sleep_reading` by default: a sleep
that reads the MAVLink links of its thread as their bytes arrive, each read stamped with the
link's clock, so that a TIMESYNC answer is timed when it arrived rather than at the next tick
(the round trip was rounded up to the 50 ms tick before: 100 ms measured for 35 ms each way).
A ``sleep`` passed in (a fake clock's) replaces it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

from companion.vehicle.link import sleep_reading

__all__ = ["RateLoop", "LoopStats"]

log = logging.getLogger(__name__)


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    start_lateness: list[float] = field(default_factory=list)   # s after each deadline the tick began
    durations: list[float] = field(default_factory=list)        # s each tick took
    keep: int = 100_000

    def record(self, lateness: float, duration: float) -> None:
        self.ticks += 1
        if len(self.durations) < self.keep:
            self.start_lateness.append(lateness)
            self.durations.append(duration)


class RateLoop:
    """Call ``tick(now)`` every ``period`` seconds until ``should_stop()`` or ``max_ticks``;
    ``sleep(seconds)`` waits for the next deadline (default: reading the thread's links)."""

    def __init__(self, period: float, tick: Callable[[float], None], *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = sleep_reading,
                 should_stop: Callable[[], bool] = lambda: False) -> None:
        if not period > 0:
            raise ValueError(f"loop period must be > 0, got {period}")
        self.period = period
        self.tick = tick
        self.clock = clock
        self.sleep = sleep
        self.should_stop = should_stop
        self.stats = LoopStats()
        self._resync = False

    def resync(self) -> None:
        """Called by a tick that legitimately blocked (connection setup, preflight): the schedule
        restarts after it and the tick is not counted as an overrun."""
        self._resync = True

    def run(self, max_ticks: int | None = None, max_seconds: float | None = None) -> LoopStats:
        start = self.clock()
        k = 0
        while not self.should_stop():
            if max_ticks is not None and self.stats.ticks >= max_ticks:
                break
            deadline = start + k * self.period
            if max_seconds is not None and deadline - start >= max_seconds:
                break
            now = self.clock()
            if now < deadline:
                self.sleep(deadline - now)
                now = self.clock()
            self.tick(now)
            end = self.clock()
            k += 1
            if self._resync:
                self._resync = False
                start, k = end, 0
                continue
            self.stats.record(now - deadline, end - now)
            if end > start + k * self.period:
                first_future = int(math.ceil((end - start) / self.period))
                self.stats.overruns += 1
                self.stats.skipped += first_future - k
                k = first_future
                if self.stats.overruns <= 10 or self.stats.overruns % 100 == 0:
                    log.warning("loop overrun: tick took %.1f ms (period %.1f ms), %d overruns",
                                (end - now) * 1e3, self.period * 1e3, self.stats.overruns)
        return self.stats
