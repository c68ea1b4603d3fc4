"""The position against independent sensors (companion.estimation.crosscheck): depth against the
pressure sensor, displacement against the integral of velocity."""

import math

import numpy as np
import pytest

from companion.estimation.crosscheck import PositionCrossCheck

RHO, G, P_ATM = 1000.0, 9.80665, 101325.0


def _hpa(depth):
    return (P_ATM + RHO * G * depth) / 100.0


def _fly(check, seconds, *, rate=5.0, speed=0.3, drift=lambda t: 0.0, depth_spoof=lambda t: 0.0,
         seed=0, noise=0.01, vnoise=0.01, walk=0.005, dropout_at=None, t0=0.0):
    """A vehicle flying a circle at ``speed`` with DVL-like fixes: white noise ``noise``, a random
    walk ``walk`` m/sqrt(s), velocity noise ``vnoise``; ``drift(t)`` m added to x (a spoof);
    ``depth_spoof(t)`` m added to z; the pressure sensor at 10 Hz with 5 mm noise."""
    rng = np.random.default_rng(seed)
    r = 5.0
    w = speed / r
    rw = np.zeros(2)
    held = None
    for k in range(int(seconds * rate)):
        t = t0 + k / rate
        rw += rng.normal(0.0, walk / math.sqrt(rate), 2)
        x, y = r * math.cos(w * t) + rw[0] + drift(t), r * math.sin(w * t) + rw[1]
        vx, vy = -r * w * math.sin(w * t), r * w * math.cos(w * t)
        depth = 10.0 + 2.0 * math.sin(0.1 * t)
        fix = (x + rng.normal(0, noise), y + rng.normal(0, noise), depth + depth_spoof(t),
               vx + rng.normal(0, vnoise), vy + rng.normal(0, vnoise))
        if dropout_at is not None and dropout_at <= t < dropout_at + 3.0:
            held = held or fix          # the DVL's x, y and velocity held; z from the pressure sensor
            fix = (held[0], held[1], fix[2], held[3], held[4])
        else:
            held = None
        check.on_position(t, t, *fix)
        check.on_pressure(t, _hpa(depth + rng.normal(0, 0.005)))
        check.on_pressure(t + 0.1, _hpa(depth + rng.normal(0, 0.005)))
    return t


@pytest.mark.parametrize("seed", range(5))
def test_a_clean_dvl_with_noise_walk_and_a_dropout_raises_nothing(seed):
    c = PositionCrossCheck()
    t = _fly(c, 600.0, seed=seed, dropout_at=120.0)
    assert c.calibrated and c.findings == 0 and not c.doubtful(t)


def test_a_slow_horizontal_spoof_is_found_within_its_window():
    """Issue 23.5: a DVL position drifting 5 cm/s with its velocity left genuine moved the true
    vehicle 1.2 m unseen; the check finds it once the drift passes drift_tol (0.3 m: ~6 s)."""
    c = PositionCrossCheck()
    t = _fly(c, 60.0)
    assert c.findings == 0
    found = None
    for k in range(60):                 # one second at a time
        _fly(c, 1.0, t0=t + k + 0.2, drift=lambda s: 0.05 * (s - t))
        if c.doubtful(t + k + 1):
            found = k + 1
            break
    assert found is not None and found <= 10, found
    assert "moved" in c.finding and "more than its velocity" in c.finding


def test_a_depth_that_leaves_the_pressure_sensor_is_found():
    c = PositionCrossCheck()
    t = _fly(c, 30.0)
    assert c.findings == 0
    _fly(c, 5.0, t0=t + 0.2, depth_spoof=lambda s: 0.1 * (s - t))      # 10 cm/s shallower or deeper
    assert c.doubtful(t + 5.0) and "pressure sensor says" in c.finding


def test_the_findings_clear_when_the_sensors_agree_again():
    c = PositionCrossCheck()
    t = _fly(c, 30.0)
    _fly(c, 5.0, t0=t + 0.2, depth_spoof=lambda s: 1.0)
    assert c.doubtful(t + 5.2)
    t2 = _fly(c, 30.0, t0=t + 5.4)
    assert not c.doubtful(t2) and c.findings == 1


@pytest.mark.integration
def test_a_slow_position_spoof_through_the_link_releases_before_the_vehicle_moves_far():
    """In lockstep through the fault proxy: LOCAL_POSITION_NED's x drifting 5 cm/s (velocity
    genuine), with ``estimator.velocity_check`` on (off by default: ArduSub's EKF output is not
    velocity-consistent enough, see the module). Before, the true vehicle was moved 1.2 m with no
    release or warning; now the companion releases naming the cause, with the true vehicle moved
    well under that."""
    from companion.safety.supervisor import Mode
    from sitl.harness.lockstep import engage_by_pilot
    from sitl.link_faults.attacks import FieldTamper
    from sitl.link_faults.proxy import proxied_flight

    start = {}

    def drift(x):
        return x + 0.05 * (start["clock"]() - start["t"])

    tamper = FieldTamper("LOCAL_POSITION_NED", active=False, x=drift)
    with proxied_flight(emulator=dict(params={"FS_PILOT_INPUT": 0}), tamper_down=tamper, velocity_check=True,
                        trajectory="hold") as f:
        engage_by_pilot(f)
        f.step(int(25.0 / f.period))                       # a clean window first
        assert f.companion.supervisor.mode is Mode.ACTIVE
        true0 = f.emu.snapshot().x[:3].copy()
        start.update(clock=lambda: f.emu.time, t=f.emu.time)
        tamper.start()
        released = None
        for k in range(int(30.0 / f.period)):
            if f.step().mode is not Mode.ACTIVE:
                released = k * f.period
                break
        assert released is not None, "no release within 30 s of the spoof"
        assert f.companion.supervisor.release_cause == "position disagrees with independent sensors"
        moved = float(np.linalg.norm(f.emu.snapshot().x[:2] - true0[:2]))
        assert moved < 0.6, (released, moved)


def test_the_velocity_check_can_be_off_and_the_depth_check_stays_on():
    c = PositionCrossCheck(velocity_check=False)
    t = _fly(c, 60.0, drift=lambda s: 0.05 * s)          # 3 m of horizontal drift: not judged
    assert c.findings == 0
    _fly(c, 5.0, t0=t + 0.2, depth_spoof=lambda s: 1.0)
    assert c.doubtful(t + 5.2) and "pressure sensor says" in c.finding


def test_the_depth_to_fuse_is_the_pressure_sensors_carried_to_the_fix_by_its_vertical_speed():
    """The filter flies on the pressure depth once calibrated: the latest one, moved to the fix's
    stamp at the fix's vz; a fix's own z before calibration, without a stamp, or when the pressure
    sample is more than max_pressure_age from the fix (a dropout of the sensor's stream)."""
    c = PositionCrossCheck(max_pressure_age=0.25)
    assert c.depth_for_fix(0.0, 5.0, 0.0) == 5.0                     # nothing calibrated yet
    for k in range(22):
        c.on_position(0.1 * k, 0.1 * k, 0.0, 0.0, 5.0, 0.0, 0.0)
        c.on_pressure(0.1 * k, _hpa(5.0), 0.1 * k)
    assert c.calibrated
    c.on_pressure(2.5, _hpa(5.2), 2.5)
    assert c.depth_for_fix(2.6, 4.0, 0.5) == pytest.approx(5.25, abs=1e-6)   # 5.2 + 0.5 m/s * 0.1 s
    assert c.depth_for_fix(2.4, 4.0, 0.5) == pytest.approx(5.15, abs=1e-6)
    assert c.depth_for_fix(2.8, 4.0, 0.5) == 4.0                     # 0.3 s away: the fix's own
    assert c.depth_for_fix(2.6, 4.0, float("nan")) == 4.0
    c.on_pressure(2.7, _hpa(5.2))                                    # no stamp: checked, not fused
    assert c.depth_for_fix(2.7, 4.0, 0.0) == 4.0


def test_a_pressure_sensor_that_scatters_more_than_fuse_noise_is_checked_but_not_flown_on():
    """ArduSub 4.7 SITL's SCALED_PRESSURE2 at the surface scatters ~0.1 m against the EKF's z:
    fused as the filter's depth, its innovations were refused and the position went stale at
    engage. Such a sensor only checks the depth."""
    rng = np.random.default_rng(1)
    c = PositionCrossCheck(fuse_noise=0.03)
    for k in range(22):
        c.on_position(0.1 * k, 0.1 * k, 0.0, 0.0, 5.0, 0.0, 0.0)
        c.on_pressure(0.1 * k, _hpa(5.0 + rng.normal(0.0, 0.1)), 0.1 * k)
    assert c.calibrated and c.pressure_noise > 0.05 and not c.flies_on_pressure
    c.on_pressure(2.3, _hpa(5.1), 2.3)
    assert c.depth_for_fix(2.3, 5.0, 0.0) == 5.0
