"""The vehicle's clock (time since its boot) mapped onto the companion's monotonic clock.

A telemetry sample says when the vehicle measured it (``time_boot_ms``); the companion knows
when it *read* it. Judging freshness by the read time makes a backlog fresh (a companion stopped
for 5 s reads 5 s of old samples "now"). This module estimates the offset between the two clocks,
so that a sample's age is ``now - (vehicle_s + offset)``, whenever it is read.

Offset from arrivals. A sample stamped ``v`` (vehicle seconds) read at ``a`` (companion seconds)
gives ``d = a - v = offset + latency`` with ``latency >= 0``, so every sample bounds the offset
from above and the least-delayed one is the best bound. The estimate is a minimum whose memory
fades slowly::

    est <- min(est + max_rise * (a - a_prev), d)

It follows at once a sample that arrived sooner (the vehicle clock running fast, a shorter
path), and rises by at most ``max_rise`` seconds per second (default 1e-3, i.e. 1000 ppm: ten
times the relative drift of two crystal clocks, 2 x 50 ppm) when every sample arrives later (the
vehicle clock running slow). A backlog read after a stall of ``T`` seconds therefore moves it by
at most ``max_rise * T`` (5 ms for a 5 s stall), however long the stall: unlike a hard window of
``W`` seconds, which forgets its minimum once a stall outlasts ``W``.

Offset from TIMESYNC. ArduPilot answers a TIMESYNC request with ``tc1`` = its time since boot in
ns; with the round trip ``rtt`` measured by the companion and ``now`` the answer's *arrival*
(companion.vehicle.link stamps each read; a ``now`` taken at the next tick instead adds half the
wait: 15 ms at 35 ms each way and a 50 ms tick), the vehicle read its clock at about
``now - rtt / 2``, so ``offset_ts = now - rtt / 2 - tc1 * 1e-9`` (error at most ``rtt / 2``). It
also accounts for a constant telemetry latency that arrivals cannot see. It is used while recent
(``timesync_valid`` seconds), but never above the arrivals' bound (no sample arrives before it
was sent): ``offset = min(offset_ts, est)``.

Plausibility: a sample stamped ``v`` cannot have been measured after it was read, so
``ahead(now, v) = v + offset - now`` is at most the estimate's own error (the latency of the best
sample seen); more than ``ahead_tolerance`` is implausible (a forged or jumped stamp).

Pure: no I/O, no clock of its own; every time is passed in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

__all__ = ["VehicleClock", "unwrap_us"]

_US_WRAP = 2**32   #: a uint32 microsecond stamp (SERVO_OUTPUT_RAW.time_usec) wraps after ~71.6 min


def unwrap_us(stamp_us: int, ref_s: float) -> float:
    """Vehicle seconds of a uint32 microsecond stamp, on the wrap nearest ``ref_s``.

    ArduPilot stamps SERVO_OUTPUT_RAW with ``AP_HAL::micros()`` cast to 32 bits, which wraps every
    2^32 us (~71.6 min); ``ref_s`` is a vehicle time known from a stamp that does not wrap as
    soon (``time_boot_ms``, e.g. the last ATTITUDE's). Returns ``k * 2^32 us + stamp_us`` in s
    with the integer ``k >= 0`` putting it closest to ``ref_s``; NaN when ``ref_s`` is not finite.
    """
    if not math.isfinite(ref_s):
        return math.nan
    wrap_s = _US_WRAP * 1e-6
    stamp_s = (int(stamp_us) % _US_WRAP) * 1e-6
    k = max(0, round((float(ref_s) - stamp_s) / wrap_s))
    return k * wrap_s + stamp_s


@dataclass
class VehicleClock:
    """Offset ``companion time - vehicle time`` (s); see the module docstring for the formulas."""

    max_rise: float = 1e-3          # s/s the arrival estimate may rise (1000 ppm)
    timesync_valid: float = 10.0    # s a TIMESYNC offset is used for (drift 100 ppm: 1 ms)
    max_rtt: float = 0.5            # s: a slower TIMESYNC round trip says too little, ignored
    ahead_tolerance: float = 0.1    # s a sample may map after its arrival (latency of the best bound)
    recent_window: float = 2.0      # s of arrivals whose minimum bounds a TIMESYNC offset

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget everything (the vehicle rebooted, or a new link)."""
        self._est: float | None = None       # arrivals' bound on the offset
        self._est_at = -math.inf             # companion time of the last observation
        self._ts: float | None = None        # TIMESYNC offset
        self._ts_at = -math.inf
        self._now = -math.inf                # latest companion time seen
        # (now, now - vehicle_s) of the last window, as a sliding minimum: each d is larger than
        # the one before it (an entry with a later or equal smaller d can never be the minimum
        # again), so the window's minimum is the first entry (observations come in time order)
        self._recent: deque[tuple[float, float]] = deque()

    # -- inputs ----------------------------------------------------------------------------
    def observe(self, now: float, vehicle_s: float) -> None:
        """A sample stamped ``vehicle_s`` read at ``now``: est <- min(est + max_rise dt, now - vehicle_s).

        Feed only samples that passed the plausibility checks (:meth:`implausible`), or one forged
        early stamp would pull the offset down and make every genuine sample look old.
        """
        d = float(now) - float(vehicle_s)
        if self._est is None:
            self._est = d
        else:
            risen = self._est + self.max_rise * max(float(now) - self._est_at, 0.0)
            self._est = min(risen, d)
        self._est_at = max(self._est_at, float(now))
        self._now = max(self._now, float(now))
        while self._recent and self._recent[-1][1] >= d:
            self._recent.pop()
        self._recent.append((float(now), d))
        while self._recent and self._recent[0][0] < self._now - self.recent_window:
            self._recent.popleft()

    def on_timesync(self, now: float, vehicle_s: float, rtt_s: float) -> bool:
        """A TIMESYNC answer that arrived at ``now``: the vehicle's clock read ``vehicle_s``
        (tc1 * 1e-9) about ``rtt_s / 2`` before. Returns False (ignored) for a non-finite, negative or too slow round trip."""
        vals = (float(now), float(vehicle_s), float(rtt_s))
        if not all(math.isfinite(v) for v in vals) or vehicle_s < 0 or not 0.0 <= rtt_s <= self.max_rtt:
            return False
        self._ts = vals[0] - vals[2] / 2.0 - vals[1]
        self._ts_at = vals[0]
        self._now = max(self._now, vals[0])
        return True

    # -- outputs ---------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        """An offset is known (at least one observation or TIMESYNC)."""
        return self._est is not None or self._ts is not None

    def timesync_active(self, now: float | None = None) -> bool:
        """A TIMESYNC offset is recent enough to be used at ``now`` (default: the latest time seen)."""
        t = self._now if now is None else float(now)
        return self._ts is not None and t - self._ts_at <= self.timesync_valid

    def offset(self, now: float | None = None) -> float | None:
        """companion time - vehicle time (s) at ``now`` (default: the latest time seen); None if unknown.

        While the TIMESYNC is recent: ``min(TIMESYNC offset, d of the arrivals of the last
        recent_window s)``: the physical bound (no sample arrives before it was measured) without
        the slow memory, so a vehicle clock that slipped (a loaded SITL skipping time) is followed
        at once while a constant latency still shows (TIMESYNC sees it, arrivals cannot). Else the
        slowly rising bound ``est``.
        """
        if self.timesync_active(now):
            assert self._ts is not None
            if not self._recent:
                return self._ts if self._est is None else min(self._ts, self._est)
            return min(self._ts, self._recent[0][1])
        return self._est

    def to_local(self, vehicle_s: float, now: float | None = None) -> float:
        """The companion time at which the vehicle's clock read ``vehicle_s``; NaN if unknown."""
        off = self.offset(now)
        return math.nan if off is None else float(vehicle_s) + off

    def age(self, now: float, vehicle_s: float) -> float:
        """``now - to_local(vehicle_s)``: how old a sample stamped ``vehicle_s`` is; inf if unknown."""
        off = self.offset(now)
        return math.inf if off is None else float(now) - (float(vehicle_s) + off)

    def ahead(self, now: float, vehicle_s: float) -> float:
        """How far after ``now`` a sample stamped ``vehicle_s`` maps (s; <= 0 for a genuine sample
        up to the offset's error); -inf if the offset is unknown."""
        off = self.offset(now)
        return -math.inf if off is None else float(vehicle_s) + off - float(now)

    def implausible(self, now: float, vehicle_s: float) -> bool:
        """The stamp maps more than ``ahead_tolerance`` after its arrival ``now``: it cannot be true."""
        return self.ahead(now, vehicle_s) > self.ahead_tolerance
