"""What reaches the thrusters, checked by the companion in flight (companion.verify wired into the
service): a second GCS, a changed SERVO function, the pilot's stick, commands that never arrive,
a slow link. Each is a release naming the cause; a clean flight has none."""

import numpy as np

from companion.supervisor import Mode
from sitl.faults import UP, proxied_flight
from sitl.lockstep import flight
from sitl.testing import MavClient

GUIDED, MANUAL = 4, 19
MOTORS = list(range(33, 41))


def _engage(f, seconds=1.0):
    f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    f.gcs.arm()
    f.gcs.set_mode(GUIDED)
    f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 5.0)
    f.step(int(seconds / f.period))
    assert f.companion.supervisor.mode is Mode.ACTIVE


def test_a_clean_flight_has_no_finding():
    with flight(trajectory="sine") as f:
        _engage(f, 20.0)
        assert f.companion.monitor.armed and f.companion.monitor.findings == []
        assert f.companion.supervisor.mode is Mode.ACTIVE


def test_a_second_gcs_on_the_thruster_channels_releases():
    with flight() as f:
        _engage(f)
        other = MavClient(f.emu.ports[-1], source_system=255, source_component=190, heartbeat=False)
        try:
            t0 = f.emu.time
            for _ in range(int(1.0 / f.period)):
                other.override({10: 2100, 11: 1900})     # thrusters 2 and 3, 2100 us out of range
                rep = f.step()
                if rep.mode is not Mode.ACTIVE:
                    break
        finally:
            other.close()
        assert f.companion.supervisor.release_cause == "foreign override"
        assert f.emu.time - t0 <= 0.5
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 5.0)
        assert f.servo_functions() == MOTORS


def test_a_servo_function_changed_by_another_gcs_releases():
    with flight() as f:
        _engage(f)
        t0 = f.emu.time
        f.topside.mav.param_set_send(1, 1, b"SERVO3_FUNCTION", 0.0, 9)   # someone in QGroundControl
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 1.0)
        assert f.companion.supervisor.release_cause in ("servo function changed", "thrusters not following")
        assert f.emu.time - t0 <= 0.5


def test_the_pilot_takes_over_with_the_stick():
    """MANUAL_CONTROL from the topside (255/190) becomes channel 5 = forward: released within one
    control period of the first RC_CHANNELS showing it, back to STANDBY (the pilot's choice), in
    MANUAL, with the motors ArduSub's."""
    with flight(emulator=dict(profile="4.7")) as f:
        _engage(f)
        t0 = f.emu.time
        released_at = None
        for _ in range(int(1.0 / f.period)):
            f.topside.manual_control(x=400)
            rep = f.step()
            if rep.mode is not Mode.ACTIVE:
                released_at = f.emu.time
                break
        assert released_at is not None and released_at - t0 <= 0.15   # RC_CHANNELS at 20 Hz + a tick
        assert f.companion.supervisor.release_cause == "pilot stick input"
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert f.servo_functions() == MOTORS and f.emu.snapshot().mode == MANUAL


def test_centred_sticks_do_not_release_on_47():
    """ArduSub 4.7 overrides only channels 1-8 from the joystick: a joystick at rest while engaged
    is no finding (on 4.5 it overrides thrusters 1-3 and is one, see test_verify)."""
    with flight(emulator=dict(profile="4.7")) as f:
        _engage(f)
        for _ in range(int(2.0 / f.period)):
            f.topside.manual_control()
            f.step()
        assert f.companion.supervisor.mode is Mode.ACTIVE


def test_commands_that_never_arrive_release():
    with proxied_flight() as f:
        _engage(f)
        t0 = f.emu.time
        f.proxy.blackout(3.0, directions=(UP,))          # companion -> vehicle only
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 2.0)
        assert f.companion.supervisor.release_cause in ("commands not arriving", "thrusters not following")
        assert f.emu.time - t0 <= 1.0


def test_a_slow_link_releases_and_refuses_to_engage():
    """The round trip itself is measured through the fault proxy in real time (test_link: 100 ms
    each way reads 0.2 s) and end to end by ``rov-bench faults`` (the delay cells); here the
    service's rule: a median round trip above link.max_rtt releases at once ("link latency")."""
    with flight() as f:
        _engage(f, 2.0)
        rep = f.step()
        assert rep.rtt_ms is not None and rep.rtt_ms <= 2 * f.period * 1e3 + 1   # lockstep: a tick
        link = f.companion.link
        link._rtts.extend([0.5] * 9)                  # as TIMESYNC reports with 225 ms each way
        rep = f.step()
        assert rep.mode is not Mode.ACTIVE and f.companion.supervisor.release_cause == "link latency"
        assert rep.rtt_ms == 500.0
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 5.0)
        f.gcs.set_mode(0)                             # the pilot clears the failsafe (STABILIZE)
        f.run_until(lambda r: r.mode is Mode.STANDBY, 2.0)
        link._rtts.extend([0.5] * 9)
        f.gcs.set_mode(GUIDED)
        f.step(int(1.5 / f.period))                  # the heartbeat shows GUIDED within 1 s
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert "link round trip 500 ms > link.max_rtt 400 ms" in f.companion.supervisor._refused
