"""The vehicle clock's offset from a TIMESYNC timed at its arrival (issue 22).

In lockstep the companion's clock is the emulator's, so the true offset is 0. The TIMESYNC offset
``arrival - rtt / 2 - tc1`` is exact when the answer is stamped as it arrives; stamped at the
next 50 ms tick it was off by half the wait (15 ms at 35 ms each way: rtt 100 ms for 70 ms).
"""

import pytest

from companion.safety.supervisor import Mode
from sitl.harness.lockstep import flight


@pytest.mark.integration
@pytest.mark.parametrize("delay_ms", [35, 105])
def test_timesync_offset_is_exact_when_the_answer_is_stamped_at_its_arrival(delay_ms):
    with flight(emulator={"link_latency_s": delay_ms / 1000.0}) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 10.0)
        link, clock = f.companion.link, f.companion.gates.clock
        n = len(link.timesync_samples)
        f.run_until(lambda r: len(link.timesync_samples) > n, 3.0)
        now = f.emu.time
        assert clock.timesync_active(now)
        # one physics step each way at most (the emulator's delay lines are in whole steps)
        assert abs(clock.offset(now)) <= f.emu.dt + 1e-9
