"""A lockstep flight is the same flight on every run, whatever the machine's load (issue 22,
item 4): the tick reads nothing from its socket, so what the emulator's thread writes while time
stands still is read after the next simulated step, and no wall-clock budget cuts a poll short.

Before, the emulator's greeting HEARTBEAT to a new client landed in the tick that connected or
in the next one by the moment of wall time it was written; test_depth_limit_releases then ended
on "stale telemetry" instead of the depth limit in 3 of 8 quiet runs and failed once in CI.
"""

import math
import select
import time

import pytest

from companion.safety.supervisor import Mode
from companion.service.companion import Companion
from companion.service.settings import load_companion_config
from sitl.harness.lockstep import advance_reading, flight


@pytest.mark.integration
def test_what_the_emulator_writes_while_time_stands_still_is_read_after_the_next_step():
    with flight() as f:
        link = f.companion.link
        f.companion.tick(f.emu.time)                 # connects; the emulator greets at accept
        assert link.is_open
        fd = link.fileno()
        assert fd is not None
        # the greeting is in the socket (a wait on data, bounded: not a sleep)
        assert select.select([fd], [], [], 10.0)[0], "the emulator never greeted the new client"
        t0 = f.emu.time
        f.companion.tick(t0)                         # time stands still: nothing read, nothing heard
        assert link.last_vehicle_heartbeat == -math.inf
        advance_reading(f.emu, link, f.emu.dt)       # one physics step: read, stamped at its time
        f.companion.tick(f.emu.time)
        assert link.last_vehicle_heartbeat == pytest.approx(t0 + f.emu.dt)


def _depth_kick_log() -> tuple[str, list[tuple[float, str]]]:
    heard: list[tuple[float, str]] = []
    with flight(max_depth=12.6, trajectory="hold") as f:
        session = f.companion.session
        handle = session._handle

        def spy(msg, now):
            heard.append((round(now, 6), msg.get_type()))
            return handle(msg, now)
        session._handle = spy
        f.engage()
        f.emu.plant.x[8] += 5.0
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 5.0)
        return f.companion.supervisor.release_cause, heard


@pytest.mark.integration
def test_the_same_lockstep_flight_hears_the_same_messages_at_the_same_times_twice():
    """Flown twice (under xdist the other worker loads the machine): the same messages at the
    same simulated times, the same release."""
    a, b = _depth_kick_log(), _depth_kick_log()
    assert a[0].startswith("limit: depth") and b[0] == a[0]
    assert a[1] == b[1]


def test_an_injected_clock_takes_the_wall_clock_budget_off_the_poll():
    cfg = load_companion_config()
    assert math.isinf(Companion(cfg, clock=lambda: 0.0).link.poll_budget_s)
    assert math.isfinite(Companion(cfg, clock=time.monotonic).link.poll_budget_s)
