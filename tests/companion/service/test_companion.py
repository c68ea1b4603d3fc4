"""rov-companion against rov-sitl over loopback MAVLink, in lockstep.

The bound on tracking error comes from `rov-bench paper --preset tracking` (sine, no
disturbance: well under 0.1 m mean once converged); here the vehicle also starts at rest on
the reference, so 0.15 m over the first 15 s is a generous but meaningful bound (an untracked
sine drifts metres away within seconds, see `rov-bench plant --condition current`).
"""

import logging

import numpy as np
import pytest
from pymavlink import mavutil

from companion.control.controller import ControlResult
from companion.vehicle.preflight import PreflightError
from companion.safety.supervisor import Mode
from sitl.harness.lockstep import flight

GUIDED, MANUAL, STABILIZE = 4, 19, 0
MOTORS = list(range(33, 41))
PASSTHROUGH = list(range(59, 67))
M = mavutil.mavlink


def engage(f, via_mode=True):
    f.engage(via_mode)


def all_neutral(pwm):
    return bool(np.all(np.asarray(pwm) == 1500))


def time_to_neutral(f, start_index):
    """Simulated time from the cause to the tick that sent neutral for good.

    The emulator applies an override at its next physics step, so the thrusters it reports one
    period later must be neutral too (checked here), and stay neutral while the companion is
    releasing (after the SERVO functions are restored, ArduSub's own mode drives them).
    """
    for i in range(start_index, len(f.reports) - 1):
        if f.reports[i].pwm is not None and all_neutral(f.reports[i].pwm):
            j = i + 1
            assert all_neutral(f.thruster_pwm[j]), "thrusters not at 1500"
            while j < len(f.reports) and f.reports[j].mode is Mode.RELEASING:
                assert all_neutral(f.thruster_pwm[j]), "thrusters not held at 1500"
                j += 1
            return f.times[i] - f.times[start_index - 1]
    raise AssertionError("the companion never sent neutral")


@pytest.mark.integration
def test_end_to_end_tracks_sine():
    with flight() as f:
        engage(f)
        f.step(int(15 / f.period))
        err = f.position_errors()
        assert err.mean() < 0.15, err.mean()
        assert f.companion.counters.solver_failures == 0
        # the thrusters were really driven by the companion
        assert max(np.abs(np.array(f.thruster_pwm[-50:]) - 1500).max(axis=1)) > 20
        # the vehicle went where the reference went: 0.5 m/s along x for 15 s
        x = f.reports[-1].x
        assert x[0] - f.reports[0].x[0] > 6.0


CAUSES = {
    # cause -> (how to trigger, bound on time to neutral: control period + telemetry period)
    "pilot mode change": (lambda f: f.gcs.set_mode(MANUAL), 0.05 + 1.0),
    "disarmed": (lambda f: f.gcs.disarm(), 0.05 + 1.0),
    "stop requested": (lambda f: setattr(f.companion, "stop_requested", True), 0.05 + 0.02),
    "stale telemetry": (lambda f: f.gcs.set_message_interval(M.MAVLINK_MSG_ID_ATTITUDE, -1),
                        0.05 + 0.3 + 0.05),
}


@pytest.mark.integration
@pytest.mark.parametrize("cause", sorted(CAUSES))
def test_release_causes_end_neutral_and_restored(cause):
    trigger, bound = CAUSES[cause]
    with flight() as f:
        engage(f)
        assert not all_neutral(f.thruster_pwm[-1])
        trigger(f)
        start = len(f.thruster_pwm)
        f.run_until(lambda r: r.mode in (Mode.STANDBY, Mode.FAILSAFE), 3.0)
        assert f.companion.supervisor.release_cause == cause
        assert time_to_neutral(f, start) <= bound + 1e-9
        assert f.servo_functions() == MOTORS
        if cause in ("stale telemetry", "stop requested"):
            # not the pilot's decision: the vehicle is left in MANUAL (neutral without sticks),
            # not in GUIDED, whose own controller would fly to its stale target
            assert f.emu.snapshot().mode == MANUAL
        f.step(5)
        # never resumes by itself
        assert f.companion.supervisor.mode is not Mode.ACTIVE


def _fake_failure(kind):
    def step(t, x, disturbance=None):
        z = np.zeros(6)
        if kind == "solver":
            return ControlResult(z, z, z, z, False, "Maximum_Iterations_Exceeded", 1.0, solved=True)
        if kind == "nan":
            return ControlResult(np.full(6, np.nan), z, z, z, True, "Solve_Succeeded", 1.0)
        raise RuntimeError("CasADi crashed")
    return step


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["solver", "nan", "exception"])
def test_controller_failures_release_within_one_period(kind):
    with flight(max_failed_solves=0) as f:
        engage(f)
        f.companion.controller.step = _fake_failure(kind)
        start = len(f.thruster_pwm)
        rep = f.step()
        assert all_neutral(rep.pwm)
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 2.0)
        assert f.companion.supervisor.release_cause == "controller failure"
        assert time_to_neutral(f, start) <= 0.05 + 1e-9
        assert f.servo_functions() == MOTORS
        # latched: the companion's own switch to MANUAL is not the pilot clearing it
        assert f.emu.snapshot().mode == MANUAL
        f.step(int(2.0 / f.period))
        assert f.companion.supervisor.mode is Mode.FAILSAFE
        # cleared only by the pilot (another mode), then a fresh engage works again
        f.gcs.set_mode(STABILIZE)
        f.run_until(lambda r: r.mode is Mode.STANDBY, 2.0)


@pytest.mark.integration
def test_single_failed_solve_is_bridged_by_the_previous_plan():
    """A failed solve is never applied, but the shifted previous plan flies up to
    controller.max_failed_solves (3) ticks; the 4th failure in a row releases."""
    with flight() as f:
        engage(f)
        real_step = f.companion.controller.step
        fail = _fake_failure("solver")
        calls = {"n": 0}

        def flaky(t, x, disturbance=None):
            calls["n"] += 1
            res = real_step(t, x, disturbance)   # keeps the plan and L1 going
            if calls["n"] == 1:
                return ControlResult(res.tau, res.tau_b, res.tau_l1, res.sigma_hat, False,
                                     "Maximum_Iterations_Exceeded", res.solve_ms, solved=True)
            return res

        f.companion.controller.step = flaky
        rep = f.step()
        assert rep.mode is Mode.ACTIVE and not all_neutral(rep.pwm)
        f.step(5)
        assert f.companion.supervisor.mode is Mode.ACTIVE
        assert f.companion.counters.solver_failures == 1
        f.companion.controller.step = fail
        start = len(f.reports)
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 1.0)
        assert len(f.reports) - start == 4
        assert all_neutral(f.reports[-1].pwm)


@pytest.mark.integration
def test_depth_limit_releases():
    """A mission that fits (a hold at 12 m, max_depth 12.6 m), then the vehicle is kicked below
    the limit (5 m/s down at once: a jump in depth would be refused). The filter refuses such a
    kick as an outlier (its samples then go stale within stale_after, 0.3 s); the limits are
    judged on the gated samples as well, which cross 12.6 m within 0.2 s: release to neutral on
    the depth."""
    with flight(max_depth=12.6, trajectory="hold") as f:
        engage(f)
        f.emu.plant.x[8] += 5.0
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 5.0)
        assert f.companion.supervisor.release_cause.startswith("limit: depth")
        start = len(f.thruster_pwm) - 1
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 2.0)
        assert time_to_neutral(f, start) <= 0.05 + 0.02 + 1e-9
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_heartbeat_loss_releases():
    with flight() as f:
        engage(f)
        f.gcs.set_message_interval(M.MAVLINK_MSG_ID_HEARTBEAT, -1)
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 5.0)       # link.heartbeat_timeout 3.5 s
        assert f.companion.supervisor.release_cause == "heartbeat lost"
        assert all_neutral(f.companion.output.last_pwm)
        # the socket is still open: the release goes on and the SERVO functions come back
        f.run_until(lambda r: not f.companion.output.in_passthrough, 5.0)
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_exception_inside_the_tick_holds_neutral(monkeypatch):
    import companion.service.flight as flight_module

    with flight() as f:
        engage(f)

        def broken(*args):
            raise RuntimeError("allocation bug")

        # the PWM of either preset kind: the wrench's allocation, or a thrust-level plan's pulses
        f.companion.allocator.wrench_to_pwm = broken
        monkeypatch.setattr(flight_module, "thrusts_to_pwm", broken)
        rep = f.step()
        assert all_neutral(rep.pwm) and f.companion.counters.tick_errors >= 1
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 3.0)
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_engage_far_from_the_local_origin():
    """The radius limit is measured from the engage point from the first ACTIVE tick."""
    with flight(emulator=dict(x0=[250.0, 0.0, 12.0] + [0.0] * 9)) as f:
        engage(f)
        f.step(20)
        assert f.companion.supervisor.mode is Mode.ACTIVE


@pytest.mark.integration
def test_disarmed_passthrough_vehicle_gets_only_neutral():
    """The vehicle was left in passthrough (SERVO = RCIN9..16) and is disarmed: ArduSub would
    pass any PWM through. The companion restores the functions and sends nothing but 1500."""
    with flight(emulator=dict(params={f"SERVO{s}_FUNCTION": 58 + s for s in range(1, 9)} | {"SCR_ENABLE": 0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert f.servo_functions() == MOTORS
        f.gcs.set_mode(GUIDED)            # asks for engage, but the vehicle is disarmed
        f.step(int(2 / f.period))
        assert f.companion.supervisor.mode is Mode.STANDBY
        for rep in f.reports:
            assert rep.pwm is None or all_neutral(rep.pwm)
        # no pulse (0 us, passthrough without override) or neutral: never thrust
        assert all(set(np.asarray(p).tolist()) <= {0.0, 1500.0} for p in f.thruster_pwm)
        assert all(all_neutral(p) for p in f.thruster_pwm[-10:])


@pytest.mark.integration
def test_engage_now_with_reversed_motor_3():
    """MOT_3_DIRECTION = -1 (motor 3 physically reversed): the companion applies it and tracks."""
    with flight(engage_now=True, emulator=dict(params={"MOT_3_DIRECTION": -1})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.run_until(lambda r: r.mode is Mode.ACTIVE, 2.0)
        assert f.companion.setup.motor_directions[2] == -1
        f.step(int(10 / f.period))
        assert f.position_errors().mean() < 0.15
        assert f.companion.supervisor.mode is Mode.ACTIVE


@pytest.mark.integration
def test_ignoring_mot_direction_would_fail():
    """Control experiment: the same reversed motor with the companion told it is normal."""
    with flight(engage_now=True, emulator=dict(params={"MOT_3_DIRECTION": -1})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        comp = f.companion
        comp.allocator = type(comp.allocator)(comp.thrusters.with_directions([1] * 8))
        f.gcs.arm()
        f.run_until(lambda r: r.mode is Mode.ACTIVE, 2.0)
        err = []
        for _ in range(int(10 / f.period)):
            rep = f.step()
            if rep.mode is not Mode.ACTIVE:
                break
            if rep.x_ref is not None:     # None while the SERVO functions are read back
                err.append(np.linalg.norm(rep.x[:3] - rep.x_ref[:3]))
        assert rep.mode is not Mode.ACTIVE or np.mean(err) > 0.15


@pytest.mark.integration
def test_preflight_refuses_with_one_line_fix():
    with flight(emulator=dict(params={"RC_OVERRIDE_TIME": -1})) as f:
        with pytest.raises(PreflightError) as info:
            f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        msg = str(info.value)
        assert "set RC_OVERRIDE_TIME = 1" in msg and "\n" not in msg


@pytest.mark.integration
def test_mixer_output_tracks_and_releases():
    """output: mixer: the wrench as ArduSub channels 1-6 in MANUAL; SERVO functions untouched."""
    with flight(output="mixer") as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        assert f.emu.snapshot().mode == MANUAL      # the companion switched to MANUAL
        assert f.servo_functions() == MOTORS
        f.step(int(8 / f.period))
        assert f.companion.supervisor.mode is Mode.ACTIVE
        assert f.position_errors().mean() < 0.3
        assert not all_neutral(f.thruster_pwm[-1])
        f.gcs.set_mode(2)                            # pilot selects ALT_HOLD: takes over
        f.run_until(lambda r: r.mode is Mode.STANDBY, 2.0)
        assert f.companion.supervisor.release_cause == "pilot mode change"


@pytest.mark.integration
def test_waypoint_mission_holds_the_last_point():
    """mission: waypoints (relative to the engage pose), then holds the last point."""
    with flight(engage_now=True, trajectory="waypoints") as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 3.0)
        start = f.reports[-1].x[:3].copy()
        # config/companion.yaml: (0,0,0) -> (2,0,0) at 0.3 m/s -> (2,2,1) at 0.3 m/s: ~14.1 s
        f.step(int(22 / f.period))
        last = f.reports[-1]
        assert np.allclose(last.x_ref[:3], start + [2.0, 2.0, 1.0], atol=1e-6)
        assert np.linalg.norm(last.x[:3] - last.x_ref[:3]) < 0.1
        assert np.allclose(last.x_ref[6:9], 0.0)


@pytest.mark.parametrize("pose,limit", [
    ([0, 0, 120.0, 0, 0, 0], "depth 120.0 m > max_depth"),
    ([0, 0, -1.0, 0, 0, 0], "depth -1.0 m < min_depth"),
    ([0, 0, 5.0, 1.2, 0, 0], "tilt 1.20 rad > max_tilt"),
    ([300.0, 0, 5.0, 0, 0, 0], "from the engage point > max_radius"),
])
def test_limits(pose, limit):
    from companion.service.companion import Companion
    from companion.service.settings import load_companion_config

    comp = Companion(load_companion_config(connect="tcp:127.0.0.1:9"))
    x = np.zeros(12)
    x[:6] = pose
    ok, why = comp.engage_gates.limits(x, active=True)
    assert not ok and limit in why
    assert comp.engage_gates.limits(np.r_[0, 0, 5.0, np.zeros(9)], active=True) == (True, "")


@pytest.mark.integration
def test_lost_rate_request_is_asked_again(caplog):
    """A SET_MESSAGE_INTERVAL that did not take leaves ArduSub's default rate: the companion
    notices, refuses to engage on slow telemetry, asks again and gets the rate back. (No joystick
    here: the pilot-input failsafe is off so the late arming is not undone.)"""
    with flight(emulator=dict(params={"FS_PILOT_INPUT": 0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.step(int(1.5 / f.period))
        caplog.clear()
        caplog.set_level(logging.INFO, logger="companion.service")
        f.gcs.set_message_interval(M.MAVLINK_MSG_ID_ATTITUDE, 5)   # as if ours had been lost
        f.gcs.arm()
        f.step(2)
        f.gcs.set_mode(GUIDED)
        f.step(10)
        assert f.companion.supervisor.mode is Mode.STANDBY        # slow telemetry: no engage
        f.run_until(lambda r: r.mode is Mode.ACTIVE, 4.0)
        said = [r for r in caplog.records if "below the requested rates" in r.getMessage()]
        assert len(said) == 1 and said[0].levelno == logging.WARNING      # once, at WARNING
        assert "requesting them again" in said[0].getMessage()
        assert f.companion.gates.att.rate(f.emu.time) >= 40


@pytest.mark.integration
def test_preflight_survives_lost_parameter_answers():
    """30 % of the vehicle's frames lost: preflight asks again instead of giving up."""
    from sitl.link_faults.proxy import FaultSpec, proxied_flight

    with proxied_flight(down=FaultSpec(loss=0.3, seed=3)) as f:
        f.run_until(lambda rep: rep.mode is Mode.STANDBY, 30.0)
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert f.companion.setup is not None


@pytest.mark.integration
def test_a_dvl_fix_held_past_fix_stale_after_releases_as_stale_telemetry():
    """The DVL loses bottom lock for good mid-flight and ArduSub keeps repeating its last fix
    (x, y and velocity; the depth stays live): the filter dead-reckons, and once the fix is
    telemetry.fix_stale_after old the companion releases as stale telemetry. Before, the
    repeats kept the position fresh for ever."""
    import math
    with flight(emulator={"sensors": "realistic", "seed": 3}, fix_stale_after=2.0,
                tuning={"actuator_lag": 0.1}) as f:
        engage(f)
        f.step(20)
        assert f.companion.supervisor.mode is Mode.ACTIVE

        def lose_lock(e):
            e._fixes._dropout_end = e._fixes._next_dropout = math.inf
        f.emu.call(lose_lock)
        t0, start = f.emu.time, len(f.thruster_pwm)
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 6.0)
        assert f.companion.supervisor.release_cause == "stale telemetry"
        assert 2.0 <= f.emu.time - t0 <= 2.3      # the last fix was at most one 0.2 s period old
        assert f.companion.session.gates.pos.held > 80
        # judged at the vehicle: its thrusters at 1500 from the release on, its motors given back
        f.run_until(lambda r: r.mode in (Mode.STANDBY, Mode.FAILSAFE), 3.0)
        assert time_to_neutral(f, start) <= 2.3 + 0.05 + 1e-9
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_a_depth_spoofed_slowly_is_released_with_the_true_vehicle_held_at_its_depth():
    """Issue 23.5: LOCAL_POSITION_NED z drifting 5 cm/s shallower, the pressure sensor genuine.
    The filter flies on the pressure sensor's depth, so the true vehicle stays where it was
    while the check waits for the drift to pass its tolerance; then a release for 'position
    disagrees with independent sensors'. Before, the filter fused the drifting z against a
    genuine vz and the true vehicle went 1 m deeper before the release (at 4x the drift)."""
    from companion.safety.causes import Cause

    with flight(trajectory="hold") as f:
        engage(f)
        f.step(40)
        assert f.companion.supervisor.mode is Mode.ACTIVE
        session = f.companion.session
        assert session.crosscheck.calibrated
        t0, z0 = f.emu.time, float(f.emu.plant.x[2])
        genuine = session.handle

        def spoofed(msg, now):
            if msg.get_type() == "LOCAL_POSITION_NED":
                msg.z -= 0.05 * (f.emu.time - t0)
            genuine(msg, now)
        session.handle = spoofed
        moved = []
        f.run_until(lambda r: moved.append(abs(float(f.emu.plant.x[2]) - z0)) or r.mode is not Mode.ACTIVE,
                    12.0)
        assert f.companion.supervisor.release_cause == Cause.POSITION_DISAGREES.value
        assert 6.0 <= f.emu.time - t0 <= 9.0          # 0.3 m of drift, then 1 s of it
        assert max(moved) < 0.1, max(moved)
        start = len(f.thruster_pwm) - 1               # the release's tick
        f.run_until(lambda r: r.mode in (Mode.STANDBY, Mode.FAILSAFE), 3.0)
        assert time_to_neutral(f, start) <= 0.05 + 1e-9
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_an_engaged_tick_reports_its_split_and_the_parts_add_up():
    """rov-bench loop's split (issue 26, item 3) comes from the tick itself: every part is
    there, none negative, the controller's is the solve's call, and the parts before the
    tick's end add up to tick_ms (the state's wrench input comes after it)."""
    from companion.service.flight import TICK_PHASES

    with flight() as f:
        engage(f)
        for _ in range(10):
            rep = f.step()
            ph = rep.phases_ms
            assert rep.mode is Mode.ACTIVE and set(ph) == set(TICK_PHASES)
            assert all(v >= 0.0 for v in ph.values()), ph
            assert ph["controller"] >= rep.result.solve_ms > 0.0
            inside = ph["link"] + ph["checks"] + ph["controller"] + ph["output"]
            assert inside <= rep.tick_ms + 1e-6 <= inside + ph["state"] + 2e-6


@pytest.mark.integration
@pytest.mark.parametrize("guard", [False, True], ids=["no-guard", "guard"])
def test_an_ardusub_reboot_mid_flight_gives_the_pilot_the_motors_and_a_fresh_engage_flies(guard):
    """Issue 23.6 over a link that stays up (a serial or UDP link through mavlink-router): the
    autopilot reboots while ACTIVE, is silent for its boot, and comes back disarmed in MANUAL with
    time_boot_ms started again and the passthrough functions stored. Judged at the vehicle: the
    companion stops driving it, Motor1..8 are back (from the companion's repair, or from the reboot
    guard at boot), it never engages by itself, and the pilot's next GUIDED flies again on the new
    boot's clock."""
    # no joystick in this test (4.5's MANUAL_CONTROL writes channels 9-11, issue 24.5): without it
    # ArduSub's pilot-input failsafe would disarm the second arm, FS_PILOT_TIMEOUT after the boot
    params = {"SCR_ENABLE": 1 if guard else 0, "FS_PILOT_INPUT": 0}
    with flight(emulator={"params": params}) as f:
        engage(f)
        f.step(40)
        assert f.companion.supervisor.mode is Mode.ACTIVE and f.servo_functions() == PASSTHROUGH
        f.gcs.mav.command_long_send(1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0,
                                    M.REBOOT_SHUTDOWN_CONDITIONS_FORCE, 0)     # armed: as a watchdog reset
        t0 = f.emu.time
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 3.0)
        f.run_until(lambda r: r.mode is Mode.STANDBY and f.servo_functions() == MOTORS, 15.0)
        assert f.emu.time - t0 <= f.emu.cfg.reboot_s + 8.0
        assert f.companion.session.gates.reboots == 1          # seen as a reboot, not as an attack
        assert not f.emu.sub.armed and f.emu.sub.mode == MANUAL
        released = len(f.reports)
        f.step(40)                                             # it does not engage by itself
        assert all(r.mode is not Mode.ACTIVE for r in f.reports[released:])
        assert all(p is None or set(p.tolist()) <= {0.0, 1500.0} for p in f.thruster_pwm[released:])
        assert f.servo_functions() == MOTORS
        engage(f)                                              # the pilot arms and selects GUIDED
        f.step(60)
        assert f.companion.supervisor.mode is Mode.ACTIVE, f.companion.supervisor.transitions[-3:]
        assert not all_neutral(f.thruster_pwm[-1])
        assert f.position_errors()[-20:].mean() < 0.3


@pytest.mark.integration
def test_frames_handled_just_before_the_tick_are_the_ticks_telemetry():
    """companion.service.loop: the frames read by lead(period) before a tick are handled
    then (between_ticks), at that time, and once; the tick's own poll takes what came after."""
    from companion.service.loop import lead
    from sitl.harness.lockstep import advance_reading

    with flight() as f:
        engage(f)
        comp, link, period = f.companion, f.companion.link, f.period
        advance_reading(f.emu, link, period - lead(period))
        before, att = link.received, comp.gates.att.accepted
        comp.between_ticks(f.emu.time + lead(period))
        handled = link.received - before
        assert handled >= 2 and comp.gates.att.accepted > att       # ATTITUDE at 50 Hz among them
        assert comp.gates.att.last_time == pytest.approx(f.emu.time, abs=1e-9)   # stamped then
        n_att = comp.gates.att.accepted
        comp.between_ticks(f.emu.time + lead(period))                  # nothing new: nothing handled
        assert link.received - before == handled and comp.gates.att.accepted == n_att
        advance_reading(f.emu, link, lead(period))
        rep = comp.tick(f.emu.time)
        assert rep.mode is Mode.ACTIVE and rep.between_ms > 0.0
        assert comp.gates.att.last_time == pytest.approx(f.emu.time, abs=1e-9)   # the rest, at the tick


@pytest.mark.integration
def test_an_exception_handling_frames_before_the_tick_holds_neutral_at_the_vehicle(monkeypatch):
    """A handler that raises between ticks is raised by the next tick: its one error path sends
    neutral, and the vehicle's thrusters are at 1500 the period after, then released."""
    with flight() as f:
        engage(f)
        session = f.companion.session
        real = session.handle
        calls = []

        def broken(msg, now):
            calls.append(now)
            if len(calls) == 1:
                raise RuntimeError("handler bug")
            return real(msg, now)

        monkeypatch.setattr(session, "handle", broken)
        errors = f.companion.counters.tick_errors
        rep = f.step()
        assert calls and f.companion.counters.tick_errors == errors + 1
        assert rep.pwm is not None and all_neutral(rep.pwm)
        f.step()
        assert all_neutral(f.thruster_pwm[-1])                 # at the vehicle
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 3.0)
        assert f.servo_functions() == MOTORS
