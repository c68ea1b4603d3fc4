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
- **The command way.** RC_CHANNELS (at the loop rate) shows, at its stamp ``v`` (vehicle time),
  every override channel as ArduSub received it, and SERVO_OUTPUT_RAW the PWM it writes: in
  passthrough exactly the override channel of each motor. So a report that shows the values of
  the command sent at ``c_j`` (and not of the next one, sent at ``c_{j+1}``) says the command
  arrived in ``(c_j, c_{j+1}]`` ... as seen on the other clock:
  ``u = v - (c_j + c_{j+1}) / 2 = up - offset`` to half a tick. Only a command whose values no
  neighbour repeats is identifiable; a report matching none, or several in a row, is skipped,
  and one that shows the newest command waits for its successor to be sent.

Their sum ``d + u = down + up`` is the round trip with the clock offset gone exactly: no
assumption that the link is symmetric and no TIMESYNC needed. Each command-way estimate is
paired with the sample way ``D`` at the report's own vehicle time: the median of the samples
stamped within ``window / 2`` of it (about 25 at the shipped 50 + 50 Hz; else the median of
the last ``window`` seconds of arrivals, at least the last ``min_samples``, so a burst of loss
keeps them instead of the window's tail, which holds the most delayed samples). The estimate
is the median of the last ``reports`` pairs no older than ``hold`` seconds: a robust statistic,
which jitter, a burst of loss or a late report move little. Measured at one vehicle time, a
pair does not depend on the vehicle clock's rate (a loaded SITL runs slow); twice the samples'
growing age would not tell a longer way from a clock that slows down, and neither would the
sample way alone. With RC_CHANNELS at 20 Hz and
SERVO_OUTPUT_RAW at 10 Hz a step of the delay is followed about ``up + down + 0.15`` s after it.

Level and change. A pair bounds the command's arrival to a tick, and the reports keep a nearly
fixed phase to the ticks (two crystal clocks, or lockstep): the pairs may sit up to 25 ms off
the round trip, steadily. TIMESYNC measures the level exactly but once a second. So the
estimate is the pairs' median plus the median, over the last ``calibrate`` TIMESYNC answers,
of (TIMESYNC round trip - the pairs' median then): on a steady link exactly the TIMESYNC
level, and a change of the delay is followed as soon as the pairs show it. A median of 9
differences keeps the answers measured across a change from moving the level.

Without command-way estimates (``servo_hz`` 0 and no RC_CHANNELS, held commands, before engage),
or with no sample for ``hold`` seconds, there is no estimate: the caller falls back to the
TIMESYNC median.

:func:`round_trip` is the one place a round trip is sanitised (missing, non-finite or negative
counts as 0) for the delays built on it (:func:`companion.estimation.kalman.command_delay`,
:func:`companion.control.l1.compensation_delay`).

Pure: no I/O, no clock of its own; every time is passed in.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Mapping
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

    ``window``: s of samples (by their stamps around a report, else by arrival, never fewer than
    the last ``min_samples``) whose median is the sample way; ``reports``: pairs whose median is
    the round trip; ``hold``: s a pair (or the last sample) stays usable without a newer one;
    ``period``: the control period (commands one tick apart are neighbours); ``tolerance``: us
    within which a reported channel shows a commanded value; ``history``: s of commands kept;
    ``calibrate``: TIMESYNC answers whose median difference to the pairs sets their level.
    """

    def __init__(self, *, window: float = 0.25, reports: int = 5, hold: float = 1.0,
                 period: float = 0.05, tolerance: int = 3, history: float = 3.0,
                 min_samples: int = 8, calibrate: int = 9) -> None:
        for name, v in (("window", window), ("hold", hold), ("period", period), ("history", history)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if int(reports) < 1:
            raise ValueError(f"reports must be >= 1, got {reports}")
        self.window, self.reports, self.hold = float(window), int(reports), float(hold)
        self.period, self.tolerance, self.history = float(period), int(tolerance), float(history)
        self.min_samples = max(int(min_samples), 1)
        self.calibrate = max(int(calibrate), 1)
        self.keep = max(2.0 * self.window, 1.0)   # s of samples kept for pairing with late reports
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new link, or the vehicle rebooted)."""
        #: (arrived, arrived - vehicle_s, vehicle_s), the last ``keep`` s of arrivals
        self._samples: deque[tuple[float, float, float]] = deque()
        self._commands: deque[tuple[float, dict[int, int]]] = deque()   # (sent, channel -> us)
        self._ways: deque[_Way] = deque(maxlen=self.reports)
        self._waiting: deque[tuple[float, dict[int, int]]] = deque(maxlen=8)   # reports of the newest command
        self._d: float | None = None            # the sample way's median, as last computed
        self._shown = -math.inf                 # send time of the newest command a pair was made of
        self._bias: deque[float] = deque(maxlen=self.calibrate)   # TIMESYNC rtt - the pairs' median
        self.paired_s: float | None = None      # the pairs' median alone
        self.round_trip_s: float | None = None  # the estimate at the last :meth:`update`
        self.command_way_known = False          # a command-way estimate is recent (else no estimate)

    # -- inputs ------------------------------------------------------------------------------
    def on_sample(self, arrived: float, vehicle_s: float) -> None:
        """A telemetry sample stamped ``vehicle_s`` (vehicle seconds) arrived at ``arrived``."""
        if math.isfinite(arrived) and math.isfinite(vehicle_s):
            self._samples.append((float(arrived), float(arrived) - float(vehicle_s), float(vehicle_s)))

    def commanded(self, now: float, outputs: Mapping[int, int]) -> None:
        """The override sent at ``now`` (RC channel -> us)."""
        if outputs:
            self._commands.append((float(now), {int(ch): int(v) for ch, v in outputs.items()}))
        while self._commands and self._commands[0][0] < now - self.history:
            self._commands.popleft()
        waiting, self._waiting = list(self._waiting), deque(maxlen=8)
        for vehicle_s, vals in waiting:       # the newest command they showed has a successor now
            self._identify(vehicle_s, vals, wait=False)

    def on_output(self, vehicle_s: float, shown: Mapping[int, int]) -> bool:
        """A report stamped ``vehicle_s`` (vehicle seconds) showing the override channels as
        ``shown`` (RC channel -> us: RC_CHANNELS, or SERVO_OUTPUT_RAW through the passthrough
        map): a command-way estimate when it identifies one command. Returns whether it did."""
        if not math.isfinite(vehicle_s) or self._d is None:
            return False
        return self._identify(float(vehicle_s), dict(shown), wait=True)

    def _identify(self, vehicle_s: float, vals: dict[int, int], wait: bool) -> bool:
        cmds = self._commands
        j = len(cmds) - 1
        while j >= 0 and not self._shows(vals, cmds[j][1]):
            j -= 1
        if j >= 0 and j == len(cmds) - 1:     # the newest: its successor bounds it, later
            if wait:
                self._waiting.append((vehicle_s, vals))
            return False
        # the command shown must differ from its predecessor, and be newer than any shown before:
        # its first report is the one that bounds its arrival (later ones repeat it, and when
        # the commands stop arriving, say nothing of a delay)
        if j < 0 or self._d is None or (j > 0 and self._shows(vals, cmds[j - 1][1])):
            return False
        c0, c1 = cmds[j][0], cmds[j + 1][0]
        if c1 - c0 > 1.5 * self.period or c0 <= self._shown:
            return False
        self._shown = c0
        seen = self._samples[-1][0] if self._samples else c1      # about when it was identified
        self._ways.append(_Way(max(seen, c1), vehicle_s - (c0 + c1) / 2.0, self._way_at(vehicle_s)))
        return True

    def _way_at(self, vehicle_s: float) -> float | None:
        """The sample way of the samples stamped within ``window / 2`` of ``vehicle_s`` (at least
        3 of them), else the latest median: measured at one vehicle time with the report, so the
        vehicle clock's rate does not enter the pair."""
        half = self.window / 2.0
        near = [d for _, d, vs in self._samples if abs(vs - vehicle_s) <= half]
        return statistics.median(near) if len(near) >= 3 else self._d

    def _shows(self, vals: dict[int, int], cmd: dict[int, int]) -> bool:
        return bool(cmd) and all(ch in vals and abs(int(vals[ch]) - v) <= self.tolerance
                                 for ch, v in cmd.items())

    # -- the estimate ------------------------------------------------------------------------
    def update(self, now: float) -> float | None:
        """The round trip at ``now`` (s; None: nothing recent to tell it)."""
        samples = self._samples
        while len(samples) > self.min_samples and samples[0][0] < now - self.keep:
            samples.popleft()
        if samples and now - samples[-1][0] <= self.hold:
            recent = [d for t, d, _ in samples if t >= now - self.window]
            if len(recent) < self.min_samples:
                recent = [d for _, d, _ in list(samples)[-self.min_samples:]]
            self._d = statistics.median(recent)
        else:
            self._d = None
        ways = [w for w in self._ways if now - w.at <= self.hold]
        self.command_way_known = bool(ways) and self._d is not None
        if not self.command_way_known or self._d is None:
            self.round_trip_s = self.paired_s = None
        else:
            self.paired_s = statistics.median(w.d + w.u for w in ways)
            bias = statistics.median(self._bias) if self._bias else 0.0
            self.round_trip_s = max(self.paired_s + bias, 0.0)
        return self.round_trip_s

    def on_timesync(self, rtt_s: float) -> None:
        """A TIMESYNC round trip (s) that has just been measured: the pairs' level is calibrated
        on the last ``calibrate`` of them (module docstring)."""
        if self.paired_s is not None and math.isfinite(rtt_s) and rtt_s >= 0.0:
            self._bias.append(float(rtt_s) - self.paired_s)
