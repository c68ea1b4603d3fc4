"""The lockstep harness reads the companion's link after every physics step
(sitl.harness.lockstep.advance_reading), so the companion's TIMESYNC round trip is the link's
two ways, to one physics step, at delays that are not whole ticks (issue 22).

Before, the answer was read at the next 50 ms tick: 100, 150, 250 and 300 ms were measured at
35, 70, 105 and 143 ms each way.
"""

import math
import statistics

import pytest

from companion.safety.supervisor import Mode
from sitl.harness.lockstep import advance_reading, flight
from sitl.link_faults.proxy import proxied_flight


def _rtts(f, seconds: float) -> list[float]:
    link = f.companion.link
    n = len(link.timesync_samples)
    f.step(int(round(seconds / f.period)))
    return [rtt for _, _, rtt in list(link.timesync_samples)[n:]]


def _link_delay(emu, delay_s: float) -> float:
    """The emulator's delay line, in whole physics steps (sitl.emulator.core.DelayLine)."""
    return math.ceil(delay_s / emu.dt - 1e-9) * emu.dt


@pytest.mark.integration
@pytest.mark.parametrize("delay_ms", [35, 70, 105, 143])
def test_round_trip_is_twice_the_delay_off_the_tick(delay_ms):
    d = delay_ms / 1000.0
    with flight(emulator={"link_latency_s": d}) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 10.0)
        rtts = _rtts(f, 4.0)
        assert len(rtts) >= 3
        assert all(2 * _link_delay(f.emu, d) - 1e-9 <= r <= 2 * _link_delay(f.emu, d) + f.emu.dt + 1e-9
                   for r in rtts), rtts
        assert abs(statistics.median(rtts) - 2 * d) <= 2 * f.emu.dt + 1e-9


@pytest.mark.integration
def test_round_trip_through_the_proxied_lockstep_flight_is_twice_the_delay():
    """The proxied flight (``rov-bench latency``'s) reads its link after every step too."""
    d = 0.105
    with proxied_flight(emulator={"link_latency_s": d}) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 10.0)
        rtts = _rtts(f, 4.0)
        assert len(rtts) >= 3
        assert abs(statistics.median(rtts) - 2 * d) <= 2 * f.emu.dt + 1e-9, rtts


@pytest.mark.integration
def test_advance_reading_moves_time_by_whole_steps_and_reads_after_each():
    with flight() as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        link = f.companion.link
        reads = []
        t0 = f.emu.time
        t = advance_reading(f.emu, link, 0.0125, after_step=lambda: reads.append(f.emu.time))
        assert t == pytest.approx(t0 + 0.0125) and len(reads) == 5
        assert reads == pytest.approx([t0 + k * f.emu.dt for k in range(1, 6)])
