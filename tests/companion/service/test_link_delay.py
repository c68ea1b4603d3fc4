"""A link that degrades mid-flight (issue 23, item 7), in lockstep with the realistic sensors.

The emulator's link delay lines (30 ms + U(0, 10 ms) each way in the realistic profile) are
changed mid-flight, as a degrading tether modem would; the vehicle is judged by the emulator's
truth (its plant's roll and pitch), not by what the companion believes. Before, the companion
followed a delay only through the median of its last 9 TIMESYNC answers (one a second): a step
of +100 ms each way tilted the vehicle to 0.71 rad before a tilt release at 3.55 s, and a delay
growing to 300 ms within a second was released only as stale telemetry, 1.55 s in.
"""

import numpy as np
import pytest

from companion.safety.causes import Cause
from companion.safety.supervisor import Mode
from sitl.harness.lockstep import flight

pytestmark = pytest.mark.integration

LEVEL = 0.5        # rad: roll and pitch must stay within this


def set_link(emu, delay_s: float, jitter_s: float | None = None) -> None:
    """Each way's delay (and jitter) of the emulator's link from now on (its DelayLines)."""
    def change(e):
        for line in [*e._tx_delay, e._rx_delay]:
            line.latency_s = delay_s
            if jitter_s is not None:
                line.jitter_s = jitter_s
    emu.call(change)


def tilt(f) -> float:
    x = f.emu.snapshot().x
    return max(abs(float(x[3])), abs(float(x[4])))


def realistic():
    return flight(emulator={"sensors": "realistic", "seed": 3})


def test_a_delay_step_mid_flight_is_followed_within_ten_ticks_and_the_vehicle_stays_level():
    """+100 ms each way (130 ms, below link.max_delay): the filter's look-ahead follows within
    10 ticks of the step (a command that went the new way must come back: 0.26 s, then the
    reports' median) and the companion flies on with the vehicle level."""
    with realistic() as f:
        f.engage()
        f.step(60)
        before = f.reports[-1].lookahead_s
        set_link(f.emu, 0.13)
        peak, followed = 0.0, None
        for k in range(100):
            rep = f.step()
            assert rep.mode is Mode.ACTIVE, f.companion.supervisor.release_cause
            peak = max(peak, tilt(f))
            if followed is None and rep.lookahead_s >= before + 0.08:
                followed = k + 1
        assert followed is not None and followed <= 10, (before, f.reports[-1].lookahead_s)
        assert f.reports[-1].lookahead_s == pytest.approx(0.13 + 0.025, abs=0.02)
        assert peak < LEVEL, peak


def test_a_delay_growing_past_the_bound_within_a_second_releases_before_the_vehicle_tilts():
    """50 -> 300 ms each way within a second: released for link latency before the samples go
    stale, and the vehicle stays level through the release and after it."""
    with realistic() as f:
        f.engage()
        f.step(60)
        t0 = f.emu.time
        peak, released = 0.0, None
        for _ in range(80):
            t = f.emu.time - t0
            set_link(f.emu, 0.05 + 0.25 * min(t, 1.0))
            rep = f.step()
            peak = max(peak, tilt(f))
            if released is None and rep.mode is not Mode.ACTIVE:
                released = f.emu.time - t0
        assert released is not None and released < 1.5, released
        assert f.companion.supervisor.release_cause.startswith(Cause.LINK_LATENCY.value)
        assert peak < LEVEL, peak


def test_jitter_of_a_hundred_ms_each_way_flies_on_level():
    """30 ms + U(0, 100 ms) each way for 8 s: no release (the medians are not moved by jitter)."""
    with realistic() as f:
        f.engage()
        f.step(40)
        set_link(f.emu, 0.03, 0.1)
        peak = 0.0
        for _ in range(160):
            rep = f.step()
            assert rep.mode is Mode.ACTIVE, f.companion.supervisor.release_cause
            peak = max(peak, tilt(f))
        assert peak < LEVEL, peak
        rtt = f.companion.flight.link_delay.round_trip_s
        assert rtt is not None and rtt / 2 < f.companion.cfg.max_delay - 0.05, rtt
        assert np.isfinite(f.position_errors()).all()
