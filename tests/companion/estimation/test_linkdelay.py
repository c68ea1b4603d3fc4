"""The link's round trip from the vehicle's stamps and output reports (issue 23, item 7).

A simulated link: the vehicle's clock runs ``OFFSET`` s behind the companion's, samples leave
the vehicle at 100 Hz and arrive ``down(t)`` later, the companion commands channels 9-16 every 50 ms
with values no neighbour repeats, a command lands ``up(t)`` later and the vehicle reports the
channels at 20 Hz (RC_CHANNELS at the loop rate). Everything is pure: no sockets, no sleeps.
"""

import math
import random

import pytest

from companion.estimation.linkdelay import LinkDelay, round_trip

OFFSET = 1234.5          # companion time - vehicle time (s)
PERIOD = 0.05


def fly(delay: LinkDelay, seconds: float, down, up, *, t0: float = 0.0, lost=lambda t: False,
        clock_rate: float = 1.0):
    """Run the link from ``t0`` for ``seconds``; returns [(t, round trip)] per tick."""
    events = []                       # (companion time, kind, payload)
    k0 = int(round(t0 * 100))
    for k in range(k0, k0 + int(round(seconds * 100))):     # samples at 100 Hz (vehicle time)
        tv = k / 100.0
        if not lost(tv):
            events.append((tv + down(tv), "sample", clock_rate * tv - OFFSET))
    sent = []                         # (companion time, value)
    for j in range(int(round(t0 / PERIOD)), int(round((t0 + seconds) / PERIOD))):
        tc = j * PERIOD
        value = 1500 + (j * 37) % 300          # never the same twice in a row
        sent.append((tc, value))
        events.append((tc, "command", value))
    for k in range(int(round(t0 * 20)), int(round((t0 + seconds) * 20))):   # reports at 20 Hz
        tv = k / 20.0
        landed = [v for tc, v in sent if tc + up(tc) <= tv]
        if landed and not lost(tv):
            events.append((tv + down(tv), "report", (clock_rate * tv - OFFSET, landed[-1])))
    events.sort(key=lambda e: e[0])
    out, i = [], 0
    for j in range(int(round(t0 / PERIOD)), int(round((t0 + seconds) / PERIOD))):
        tick = j * PERIOD
        while i < len(events) and events[i][0] <= tick + 1e-12:
            t, kind, p = events[i]
            if kind == "sample":
                delay.on_sample(t, p)
            elif kind == "command":
                delay.commanded(t, {ch: p + ch for ch in range(9, 17)})
            else:
                delay.on_output(p[0], {ch: p[1] + ch for ch in range(9, 17)})
            i += 1
        out.append((tick, delay.update(tick)))
    return out


def const(v):
    return lambda t: v


def test_the_round_trip_is_the_two_ways_with_the_clock_offset_gone():
    delay = LinkDelay()
    out = fly(delay, 4.0, const(0.04), const(0.03))
    assert delay.command_way_known
    assert out[-1][1] == pytest.approx(0.07, abs=0.03)


def test_a_step_of_the_delay_is_seen_within_five_ticks_of_its_round_trip():
    """150 ms more each way from t = 3 s: the estimate reaches the new round trip within 5
    ticks of the first command that went the long way coming back (the TIMESYNC median takes
    5 s)."""
    step = lambda t: 0.03 + (0.15 if t >= 3.0 else 0.0)    # noqa: E731
    delay = LinkDelay()
    out = fly(delay, 6.0, step, step)
    first_late = 3.0 + 0.36
    seen = next(t for t, rtt in out if t > 3.0 and rtt is not None and rtt >= 0.30)
    assert seen - first_late <= 5 * PERIOD + 1e-9, seen
    assert out[-1][1] == pytest.approx(0.36, abs=0.03)


def test_a_delay_growing_within_a_second_is_seen_crossing_the_bound_within_half_a_second():
    """50 -> 300 ms each way within a second from t = 3 s: the estimate crosses 2 x 175 ms
    (link.max_delay) at most 0.5 s after the link does (t = 3.5 s: a command that went the
    long way must come back first), and never runs ahead of it."""
    grow = lambda t: 0.05 + 0.25 * min(max(t - 3.0, 0.0), 1.0)     # noqa: E731
    delay = LinkDelay()
    out = fly(delay, 6.0, grow, grow)
    crossed = next(t for t, rtt in out if rtt is not None and rtt > 0.35)
    assert 3.5 < crossed <= 4.0, crossed
    assert all(rtt <= 2 * grow(t) + 0.025 for t, rtt in out if rtt is not None)
    assert out[-1][1] == pytest.approx(0.6, abs=0.03)


def test_only_the_command_way_growing_is_seen_from_the_output_reports():
    """A relay that delays only the commands: the samples' stamps cannot show it."""
    up = lambda t: 0.03 + (0.2 if t >= 3.0 else 0.0)      # noqa: E731
    delay = LinkDelay()
    out = fly(delay, 6.0, const(0.03), up)
    assert out[-1][1] == pytest.approx(0.26, abs=0.03)


def test_jitter_and_bursts_of_loss_move_the_median_little():
    """30 ms + U(0, 100 ms) each way (frames not kept in order) and 0.5 s of nothing every 3 s:
    the estimate stays within 100 ms of the mean round trip (0.16 s), far from 2 x 175 ms."""
    rng = random.Random(7)
    jit = {}

    def way(t):
        return 0.03 + jit.setdefault(round(t, 4), rng.uniform(0.0, 0.1))

    lost = lambda t: (t % 3.0) >= 2.5      # noqa: E731
    delay = LinkDelay()
    out = fly(delay, 12.0, way, way, lost=lost)
    vals = [rtt for t, rtt in out if t > 1.0 and rtt is not None]
    assert 0.06 < min(vals) and max(vals) < 0.26, (min(vals), max(vals))


def test_without_output_reports_there_is_no_estimate():
    """Twice the samples' age on the vehicle clock would need the two clocks at one rate (a
    loaded SITL is not): without the command way the caller keeps the TIMESYNC median."""
    delay = LinkDelay()
    for k in range(100):
        t = k * 0.01
        delay.on_sample(t + 0.08, t - OFFSET)
    assert delay.update(1.08) is None and not delay.command_way_known


def test_a_vehicle_clock_running_slow_barely_moves_the_estimate():
    """A SITL at 80 % of real time: its stamps advance 0.8 s a second. The pairs of sample way
    and command way are made close in time, so the round trip stays within 50 ms."""
    delay = LinkDelay()
    out = fly(delay, 6.0, const(0.05), const(0.05), clock_rate=0.8)
    assert out[-1][1] == pytest.approx(0.1, abs=0.05)


def test_an_output_report_that_identifies_no_single_command_is_skipped():
    delay = LinkDelay()
    delay.on_sample(1.0, 0.95 - OFFSET)
    delay.update(1.0)
    for j in range(4):                       # the same values four ticks in a row
        delay.commanded(1.0 + j * PERIOD, {9: 1600, 10: 1400})
    delay.commanded(1.2, {9: 1610, 10: 1400})
    assert not delay.on_output(1.15 - OFFSET, {9: 1600, 10: 1400})    # which of the four?
    assert not delay.on_output(1.25 - OFFSET, {9: 1700, 10: 1400})    # never sent
    assert not delay.on_output(1.25 - OFFSET, {10: 1400})             # channel 9 not shown
    assert not delay.on_output(1.25 - OFFSET, {9: 1610, 10: 1400})    # the newest: waits for its successor
    delay.commanded(1.25, {9: 1620, 10: 1400})                        # ... which identifies it
    assert delay.update(1.25) == pytest.approx(1.0 - 0.95 + 1.25 - 1.225)


def test_nothing_heard_for_longer_than_hold_leaves_no_estimate():
    delay = LinkDelay(hold=1.0)
    fly(delay, 2.0, const(0.05), const(0.05))
    assert delay.update(2.0) == pytest.approx(0.1, abs=0.03)
    assert delay.update(2.8) == pytest.approx(0.1, abs=0.03)     # held through a short gap
    assert delay.update(3.5) is None


@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -0.1])
def test_a_round_trip_that_is_missing_or_not_finite_or_negative_counts_as_zero(bad):
    from companion.control.l1 import compensation_delay
    from companion.estimation.kalman import command_delay

    assert round_trip(bad) == 0.0
    assert command_delay(bad) == 0.0 and compensation_delay(bad, 0.05) == pytest.approx(0.05)
    assert round_trip(0.3) == 0.3


def test_the_pairs_level_is_calibrated_on_timesync_and_a_change_still_shows_at_once():
    """Reports in a fixed phase to the ticks (here exactly) leave the pairs steadily off the
    round trip, by up to half a tick; the TIMESYNC answers set the level, the pairs the change
    (to within a tick: the phase moves with the delay)."""
    delay = LinkDelay()
    out = fly(delay, 3.0, const(0.05), const(0.05))
    assert out[-1][1] != pytest.approx(0.1, abs=0.01)           # 25 ms off, by the phase
    for _ in range(9):
        delay.on_timesync(0.1)
    assert delay.update(3.0) == pytest.approx(0.1)
    step = lambda t: 0.05 + (0.1 if t >= 3.0 else 0.0)    # noqa: E731
    out = fly(delay, 2.0, step, step, t0=3.0)
    assert out[-1][1] == pytest.approx(0.3, abs=PERIOD)


def test_commands_that_stop_arriving_are_not_taken_for_a_growing_delay():
    """An uplink blackout: the reports keep showing the last command that arrived. Only the
    first report of a command bounds its arrival, so the estimate holds, then goes."""
    cut = lambda t: math.inf if t >= 3.0 else 0.05      # noqa: E731
    delay = LinkDelay(hold=1.0)
    out = fly(delay, 5.0, const(0.05), cut)
    during = [rtt for t, rtt in out if 3.0 <= t <= 5.0 and rtt is not None]
    assert during and max(during) <= 0.1 + 0.03
    assert out[-1][1] is None                           # nothing recent to tell it
