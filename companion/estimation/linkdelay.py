"""The link's round trip, seen within a few ticks from the vehicle's own stamps and output reports.

TIMESYNC measures the round trip once a second, and the median of its last 9 answers follows a
delay that grows mid-flight (a degrading tether modem) only seconds later: meanwhile the filter
replays each command at the wrong time and the L1 runs at a bandwidth the delay no longer allows.
Two streams the vehicle sends anyway say the same much sooner:

- **The sample way.** Every ATTITUDE and LOCAL_POSITION_NED is stamped with the vehicle's
  ``time_boot_ms`` and its arrival with the companion's clock
  (:attr:`companion.vehicle.link.Link.stamped`): ``d = arrived - vehicle_s = offset + down``,
  with ``offset`` the (unknown, constant) difference of the two clocks and ``down`` the sample's
  way to the companion.
- **The command way.** SERVO_OUTPUT_RAW shows, at its stamp ``v`` (vehicle time), the PWM
  ArduSub writes. In passthrough that is exactly the override last received, so a report that
  shows the values of the command sent at ``c_j`` (and not of the next one, sent at
  ``c_{j+1}``) says the command arrived in ``(c_j, c_{j+1}]`` ... as seen on the other clock:
  ``u = v - (c_j + c_{j+1}) / 2 = up - offset`` to half a tick. Only a command whose values no
  neighbour repeats is identifiable; a report matching none, or several in a row, is skipped,
  and one that shows the newest command waits for its successor to be sent.

Their sum ``d + u = down + up`` is the round trip with the clock offset gone exactly: no
assumption that the link is symmetric and no TIMESYNC needed. Each command-way estimate is
paired with the sample way ``D`` when it was made (close in time, so a vehicle clock that runs
at another rate, a loaded SITL, barely enters), and both are medians (robust statistics:
jitter, a burst of loss or a late report move them little): ``D`` over the samples
that arrived in the last ``window`` seconds (about 25 at the shipped 50 + 50 Hz; at least the
last ``min_samples``, so a burst of loss keeps them, instead of the window's tail, which holds
the most delayed samples), ``U`` over the
last ``reports`` pairs no older than ``hold`` seconds. The command way is measured later than
the sample way (the report must come back), so while it catches up the round trip is taken to
have grown by twice what the sample way has since the pairs were made (the command way as much
as the sample way; ``D_ref``, the median sample way of the pairs; only growth counts)::

    rtt = median(D_i + u_i) + 2 max(0, D - D_ref)

That growth term is what the filter and the L1 follow at once; ``confirmed_s``, the median of
the pairs alone, is what a release is judged on. The growth term cannot tell a longer sample
way from a vehicle clock that slows down (a stalled SITL's samples, stamped late, look the
same), the pairs can: they are made close in time, and a clock that runs at another rate
barely enters them.

Without command-way estimates (mixer output, ``servo_hz`` 0, held commands, before engage), or
with no sample for ``hold`` seconds, there is no estimate: the caller falls back to the TIMESYNC
median. (Twice the samples' age on the vehicle clock would say as much only while the two clocks
run at one rate: a loaded SITL that runs 20 % slow moves it by 0.2 s a second.)

:func:`round_trip` is the one place a round trip is sanitised (missing, non-finite or negative
counts as 0) for the delays built on it (:func:`companion.estimation.kalman.command_delay`,
:func:`companion.control.l1.compensation_delay`).

Pure: no I/O, no clock of its own; every time is passed in.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

__all__ = ["LinkDelay", "round_trip"]


def round_trip(rtt_s: float | None) -> float:
    """A measured round trip (s) as the delays use it: missing, non-finite or negative is 0."""
    if rtt_s is None:
        return 0.0
    rtt = float(rtt_s)
    return rtt if math.isfinite(rtt) and rtt > 0.0 else 0.0


@dataclass
class _Way:
    """One command-way estimate, made at ``at`` (companion time): ``u`` (s, up - offset) and the
    sample way ``d`` then."""

    at: float
    u: float
    d: float


class LinkDelay:
    """The round trip from the vehicle's stamps and output reports (see the module docstring).

    ``window``: s of sample arrivals whose median is the sample way, but never fewer than the
    last ``min_samples`` (a burst of loss leaves the last ones, not the late tail of the window,
    which holds the most delayed); ``reports``: command-way
    estimates whose median is the command way; ``hold``: s an estimate (or the last window) stays
    usable without a newer one; ``period``: the control period (commands one tick apart are
    neighbours); ``tolerance``: us within which a reported output shows a commanded value.
    """

    def __init__(self, *, window: float = 0.25, reports: int = 5, hold: float = 1.0,
                 period: float = 0.05, tolerance: int = 3, history: float = 3.0,
                 min_samples: int = 8) -> None:
        for name, v in (("window", window), ("hold", hold), ("period", period), ("history", history)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if int(reports) < 1:
            raise ValueError(f"reports must be >= 1, got {reports}")
        self.window, self.reports, self.hold = float(window), int(reports), float(hold)
        self.period, self.tolerance, self.history = float(period), int(tolerance), float(history)
        self.min_samples = max(int(min_samples), 1)
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new link, or the vehicle rebooted)."""
        self._samples: deque[tuple[float, float]] = deque()   # (arrived, arrived - vehicle_s)
        self._commands: deque[tuple[float, dict[int, int]]] = deque()   # (sent, servo -> us)
        self._ways: deque[_Way] = deque(maxlen=self.reports)
        self._waiting: deque[tuple[float, list[int]]] = deque(maxlen=4)   # reports of the newest command
        self._d: float | None = None            # the sample way's median, as last computed
        self.round_trip_s: float | None = None  # the estimate at the last :meth:`update`
        self.confirmed_s: float | None = None   # ... of the pairs alone (no growth assumed)
        self.command_way_known = False          # a command-way estimate is recent (else no estimate)

    # -- inputs ------------------------------------------------------------------------------
    def on_sample(self, arrived: float, vehicle_s: float) -> None:
        """A telemetry sample stamped ``vehicle_s`` (vehicle seconds) arrived at ``arrived``."""
        if math.isfinite(arrived) and math.isfinite(vehicle_s):
            self._samples.append((float(arrived), float(arrived) - float(vehicle_s)))

    def commanded(self, now: float, outputs: Mapping[int, int]) -> None:
        """The override sent at ``now``, as the servo outputs it drives (servo -> us)."""
        if outputs:
            self._commands.append((float(now), {int(s): int(v) for s, v in outputs.items()}))
        while self._commands and self._commands[0][0] < now - self.history:
            self._commands.popleft()
        waiting, self._waiting = list(self._waiting), deque(maxlen=4)
        for vehicle_s, vals in waiting:       # the newest command they showed has a successor now
            self._identify(vehicle_s, vals, wait=False)

    def on_output(self, vehicle_s: float, outputs: Iterable[int]) -> bool:
        """A SERVO_OUTPUT_RAW stamped ``vehicle_s`` (vehicle seconds, unwrapped) showing
        ``outputs`` (servo1_raw, ...): a command-way estimate when it identifies one command.
        Returns whether it did."""
        if not math.isfinite(vehicle_s) or self._d is None:
            return False
        return self._identify(float(vehicle_s), list(outputs), wait=True)

    def _identify(self, vehicle_s: float, vals: list[int], wait: bool) -> bool:
        cmds = self._commands
        j = len(cmds) - 1
        while j >= 0 and not self._shows(vals, cmds[j][1]):
            j -= 1
        if j >= 0 and j == len(cmds) - 1:     # the newest: its successor bounds it, later
            if wait:
                self._waiting.append((vehicle_s, vals))
            return False
        # the command shown must differ from its predecessor
        if j < 0 or self._d is None or (j > 0 and self._shows(vals, cmds[j - 1][1])):
            return False
        c0, c1 = cmds[j][0], cmds[j + 1][0]
        if c1 - c0 > 1.5 * self.period:
            return False
        seen = self._samples[-1][0] if self._samples else c1      # about when it was identified
        self._ways.append(_Way(max(seen, c1), float(vehicle_s) - (c0 + c1) / 2.0, self._d))
        return True

    def _shows(self, vals: list[int], cmd: dict[int, int]) -> bool:
        return all(0 < s <= len(vals) and abs(int(vals[s - 1]) - v) <= self.tolerance
                   for s, v in cmd.items())

    # -- the estimate ------------------------------------------------------------------------
    def update(self, now: float) -> float | None:
        """The round trip at ``now`` (s; None: nothing recent to tell it)."""
        samples = self._samples
        while len(samples) > self.min_samples and samples[0][0] < now - self.window:
            samples.popleft()
        if samples and now - samples[-1][0] <= self.hold:
            self._d = statistics.median(d for _, d in samples)
        else:
            self._d = None
        ways = [w for w in self._ways if now - w.at <= self.hold]
        self.command_way_known = bool(ways) and self._d is not None
        if not self.command_way_known or self._d is None:
            self.round_trip_s = self.confirmed_s = None
        else:
            paired = statistics.median(w.d + w.u for w in ways)
            d_ref = statistics.median(w.d for w in ways)
            self.confirmed_s = max(paired, 0.0)
            self.round_trip_s = max(paired + 2.0 * max(self._d - d_ref, 0.0), 0.0)
        return self.round_trip_s
