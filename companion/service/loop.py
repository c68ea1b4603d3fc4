"""Fixed-rate loop with monotonic deadline scheduling.

Tick k is due at ``start + k * period``: deadlines come from the start time, not from the end
of the previous tick, so the rate does not drift. A tick that ends after the next deadline is an
overrun: it is counted and logged, and the missed deadlines are skipped (never run back to back
to "catch up", which would burst stale commands).

Between ticks the loop waits in :func:`companion.vehicle.link.sleep_reading` by default: a sleep
that reads the MAVLink links of its thread as their bytes arrive, each read stamped with the
link's clock, so that a TIMESYNC answer is timed when it arrived rather than at the next tick
(the round trip was rounded up to the 50 ms tick before: 100 ms measured for 35 ms each way).
With ``between`` (the companion's :meth:`~companion.service.companion.Companion.between_ticks`)
the loop wakes once more, :func:`lead` before each deadline, and has the frames read so far
decoded and handled then; the tick finds its telemetry already read and spends its time on
the state, the checks and the command (issue 26: decoding and judging the ~9 frames of a 20 Hz
tick took ~1 ms of its ~3.4 ms). The work is the same, in one batch as before, just before the
tick rather than inside it (plus a second wake and the tick's own poll, ~0.3 ms a period);
what arrives in the last :func:`lead` is handled by the tick's own poll. (Handling each frame at
its arrival instead, in :func:`~companion.vehicle.link.sleep_reading`, was measured and not
kept: the tick as short, but ~9 cold wakes a tick cost 1.4 ms against 1.0 ms in one batch.)
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

import numpy as np

from companion.vehicle.link import sleep_reading

__all__ = ["RateLoop", "LoopStats", "lead"]

log = logging.getLogger(__name__)


def lead(period: float) -> float:
    """s before a tick's deadline that the loop's ``between`` runs: 5 ms, at most a quarter of
    the period (at the shipped 20 Hz about one frame of the ~180 a second arrives after it)."""
    return min(0.005, period / 4.0)


class LoopStats:
    """Counts of the whole run, and each tick's start lateness and duration (s) for the last
    ``keep`` ticks, in arrays allocated once: a service that runs for days holds a fixed few
    hundred kB, not a list that grows a float per tick (issue 26, "nothing grows")."""

    def __init__(self, keep: int = 12_000) -> None:
        if keep < 1:
            raise ValueError(f"loop stats keep must be >= 1 tick, got {keep}")
        self.ticks = self.overruns = self.skipped = 0
        self.keep = keep
        self._late = np.zeros(keep)
        self._dur = np.zeros(keep)

    def record(self, lateness: float, duration: float) -> None:
        i = self.ticks % self.keep
        self._late[i], self._dur[i] = lateness, duration
        self.ticks += 1

    def _last(self, ring: np.ndarray) -> np.ndarray:
        n = self.ticks
        if n <= self.keep:
            return ring[:n].copy()
        i = n % self.keep
        return np.concatenate([ring[i:], ring[:i]])

    @property
    def start_lateness(self) -> np.ndarray:
        """s after each deadline the tick began, oldest first (the last ``keep`` ticks)."""
        return self._last(self._late)

    @property
    def durations(self) -> np.ndarray:
        """s each tick took, oldest first (the last ``keep`` ticks)."""
        return self._last(self._dur)


class RateLoop:
    """Call ``tick(now)`` every ``period`` seconds until ``should_stop()`` or ``max_ticks``;
    ``sleep(seconds)`` waits for the next deadline (default: reading the thread's links);
    ``between(deadline)`` is called :func:`lead` before each deadline (module doc; ``deadline``
    on ``clock``); :attr:`stats` keeps the timing of the last ``keep`` ticks (:class:`LoopStats`)."""

    def __init__(self, period: float, tick: Callable[[float], None], *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = sleep_reading,
                 should_stop: Callable[[], bool] = lambda: False, keep: int = 12_000,
                 between: Callable[[float], None] | None = None) -> None:
        if not period > 0:
            raise ValueError(f"loop period must be > 0, got {period}")
        self.period = period
        self.tick = tick
        self.clock = clock
        self.sleep = sleep
        self.between = between
        self.lead = lead(period)
        self.should_stop = should_stop
        self.stats = LoopStats(keep)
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
            if self.between is not None and deadline - now > self.lead:
                self.sleep(deadline - self.lead - now)
                self.between(deadline)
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
