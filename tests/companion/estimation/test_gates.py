"""Telemetry to 12-state with sanity checks."""

import math

import numpy as np
import pytest

from companion.estimation.gates import TelemetryGates


def test_body_velocity_through_rotation():
    s = TelemetryGates()
    assert s.on_attitude(0.0, 100, 0.0, 0.0, math.pi / 2, 0.1, 0.2, 0.3)
    assert s.on_position(0.0, 100, 1.0, 2.0, 3.0, 0.0, 1.0, 0.0)  # moving east
    x = s.state()
    assert np.allclose(x[:3], [1, 2, 3])
    # heading east: the east velocity is pure surge
    assert np.allclose(x[6:9], [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(x[9:], [0.1, 0.2, 0.3])


@pytest.mark.parametrize("bad", [
    (math.nan, 0, 0, 0, 0, 0), (0, math.inf, 0, 0, 0, 0), (0, 0, 4.0, 0, 0, 0), (0, 0, 0, 50.0, 0, 0),
])
def test_bad_attitude_rejected(bad):
    s = TelemetryGates()
    assert s.on_attitude(0.0, 100, 0.1, 0.0, 0.0, 0, 0, 0)
    assert not s.on_attitude(0.1, 200, *bad)
    assert s.att.rejected == 1
    assert s.state()[3] == pytest.approx(0.1)


def test_position_jump_and_time_backwards_rejected():
    s = TelemetryGates()
    assert s.on_position(0.0, 1000, 0, 0, 0, 0, 0, 0)
    assert not s.on_position(0.1, 1100, 50.0, 0, 0, 0, 0, 0)        # 50 m in 0.1 s
    assert not s.on_position(0.2, 900, 0.01, 0, 0, 0, 0, 0)         # time went back
    assert s.on_position(0.3, 1300, 0.2, 0, 0, 0.5, 0, 0)
    assert s.pos.rejected == 2 and s.pos.accepted == 2
    assert not s.on_position(0.4, 1400, 0, 0, 0, 9.0, 0, 0)         # absurd speed
    assert s.on_position(0.5, 500, 0.0, 0, 0, 0, 0, 0) is False     # small step back
    assert s.on_position(0.5, 1500, 0.25, 0, 0, 0, 0, 0)


def test_yaw_wrap_is_not_a_jump():
    s = TelemetryGates()
    assert s.on_attitude(0.0, 100, 0, 0, math.pi - 0.01, 0, 0, 0)
    assert s.on_attitude(0.1, 200, 0, 0, -math.pi + 0.01, 0, 0, 0)


def test_ages_and_reboot():
    s = TelemetryGates()
    assert s.ages(5.0) == (math.inf, math.inf) and not s.has_position
    s.on_attitude(1.0, 50_000, 0, 0, 0, 0, 0, 0)
    assert s.ages(1.5)[0] == pytest.approx(0.5)
    # autopilot reboot: time_boot_ms restarts; believed after REBOOT_CONFIRM samples
    accepted = [s.on_attitude(2.0 + 0.02 * k, 100 + 20 * k, 0, 0, 0, 0, 0, 0) for k in range(5)]
    assert accepted == [False] * 4 + [True] and s.reboots == 1


def test_one_forged_reboot_frame_is_rejected_but_a_real_reboot_is_believed():
    s = TelemetryGates()
    assert s.on_position(0.0, 60_000, 0.0, 0, 0, 0, 0, 0)
    # a forged frame claiming time_boot_ms = 0 and 20 m away: rejected, counted
    assert not s.on_position(0.02, 0, 20.0, 0, 0, 0, 0, 0)
    assert s.on_position(0.04, 60_040, 0.01, 0, 0, 0, 0, 0)
    assert s.reboots == 0 and s.pos.rejected == 1
    # a real reboot: samples keep coming, forward, on the new timeline
    results = [s.on_position(0.1 + 0.02 * k, 100 + 20 * k, 0.0, 0, 0, 0, 0, 0) for k in range(6)]
    assert results[:4] == [False] * 4 and results[4] and results[5]
    assert s.reboots == 1


def test_a_reboot_seconds_after_boot_is_believed_but_a_late_frame_of_the_old_boot_is_not():
    """An autopilot that reboots 6 s after its boot steps time_boot_ms back by only ~4 s. The new
    timeline began during the silence since the last sample, which is what tells it from a
    stray frame of the old boot (before: only a step of more than 10 s was a candidate, and every
    later sample was refused as 'went backwards' for good)."""
    s = TelemetryGates()
    assert all(s.on_attitude(0.02 * k, 20 * k, 0, 0, 0, 0, 0, 0) for k in range(1, 300))   # 6 s
    # late frames of the old boot, 1 s back, five in a row: refused, and no reboot from them
    assert not any(s.on_attitude(5.99 + 0.002 * k, 4_980 + 2 * k, 0, 0, 0, 0, 0, 0) for k in range(6))
    assert s.reboots == 0
    # the reboot: 2 s of silence, then a new timeline from 2 s
    res = [s.on_attitude(8.0 + 0.02 * k, 2_000 + 20 * k, 0, 0, 0, 0, 0, 0) for k in range(6)]
    assert res == [False] * 4 + [True, True] and s.reboots == 1
    assert s.ages(8.11)[0] < 0.03


def test_a_reboot_of_a_vehicle_at_rest_whose_first_fixes_repeat_the_held_one_is_believed():
    """A vehicle at rest reboots: its first fixes on the new clock are bit-identical to the last
    one of the old boot (a held fix, as ArduSub repeats it). They are judged whole, not as the
    held fix's repeats (whose check needs the track a confirmed reboot empties: before, the
    fifth raised IndexError in the tick, and a forger could do the same)."""
    s = TelemetryGates()
    fix = (2.0, -1.0, 5.0, 0.0, 0.0, 0.0)
    assert s.on_position(0.0, 30_000, 1.9999, -1.0, 5.0, 0, 0, 0)
    assert s.on_position(0.2, 30_200, *fix)
    res = [s.on_position(2.5 + 0.2 * k, 2_000 + 200 * k, *fix) for k in range(6)]
    assert res[:4] == [False] * 4 and res[4] and res[5] and s.reboots == 1


def test_rate_meter():
    s = TelemetryGates()
    for k in range(100):
        s.on_attitude(k * 0.02, 1000 + 20 * k, 0, 0, 0, 0, 0, 0)
    assert s.att.rate(99 * 0.02) == pytest.approx(50, abs=1)
    assert s.att.rate(10.0) == 0


# -- the vehicle clock, timestamp plausibility, physics gates (issue 13) ----------------------
OFF = 500.0      # companion time at the vehicle's boot
LAT = 0.003      # link latency (s)
HZ = 50


def hover(s, t_from, t_to, *, pos=(0.0, 0.0, 5.0), vel=(0.0, 0.0, 0.0), now=None, active=None):
    """Genuine samples of a vehicle hovering (or gliding at ``vel``) measured over vehicle time
    [t_from, t_to); they arrive LAT later unless ``now`` (one read time for all: a backlog).
    Each is a new DVL fix (x off by 0.1 or 0.2 mm, in turn: a bit-identical one would be
    a held fix, see test_a_dvl_dropout_held_for_2_s_is_ridden_through)."""
    ok = []
    for k in range(round((t_to - t_from) * HZ)):
        t = t_from + k / HZ
        p = np.asarray(pos) + np.asarray(vel) * t + np.array([1e-4 * (1 + k % 2), 0.0, 0.0])
        arrive = OFF + t + LAT if now is None else now
        ms = round(t * 1000)
        ok.append(s.on_attitude(arrive, ms, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))
        ok.append(s.on_position(arrive, ms, *p, *vel))
    return ok


@pytest.fixture(scope="module")
def heavy_limits():
    from companion.thrust.allocation import Allocator
    from companion.model import load_vehicle
    from companion.estimation.gates import StateLimits
    from companion.thrust.thrusters import load_thrusters

    alloc = Allocator(load_thrusters("vehicle/bluerov2_heavy.yaml"))
    return StateLimits.from_vehicle(load_vehicle(), alloc.wrench_limits())


def test_limits_from_the_vehicle(heavy_limits):
    from companion.estimation.gates import StateLimits

    lim = heavy_limits
    # the Heavy's top speed through the water is ~2.6 m/s with its pure-surge thrust (129 N
    # against X_u u + X_uu u^2): with the margins and the scenarios' 0.51 m/s of current
    assert 3.0 < lim.max_speed < 4.5 and 4.0 < lim.max_rate < 8.0
    assert lim.max_accel > 129.2 / 17.0 and lim.max_alpha > 34.3 / 0.28   # at least thrust / mass
    # the defaults are the Heavy's, rounded up
    d = StateLimits()
    assert lim.max_speed <= d.max_speed < 1.05 * lim.max_speed
    assert lim.max_accel <= d.max_accel < 1.05 * lim.max_accel
    with pytest.raises(ValueError):
        StateLimits.from_vehicle(None, [1.0, 2.0])   # type: ignore[arg-type]


def test_a_backlog_read_late_is_stale():
    s = TelemetryGates()
    assert all(hover(s, 10.0, 12.0))
    assert max(s.ages(OFF + 12.0)) < 0.03
    # the companion is stopped 5 s (SIGSTOP); its first read gets samples stamped 5 s ago
    now = OFF + 17.0
    assert all(hover(s, 12.0, 12.5, now=now))
    att_age, pos_age = s.ages(now)
    assert att_age > 4.4 and pos_age > 4.4
    # reading on, the backlog's newest samples are fresh again
    assert all(hover(s, 12.5, 17.0, now=now))
    assert max(s.ages(now)) < 0.03 and s.rejected == 0


def test_teleport_with_a_far_future_stamp_is_refused_without_locking_out():
    s = TelemetryGates()
    assert all(hover(s, 10.0, 12.0))
    # 5 m away, stamped 9 s ahead, arriving with the genuine stream
    now = OFF + 12.0 + LAT
    assert not s.on_position(now, 21_000, 5.0, 0.0, 5.0, 0, 0, 0)
    assert s.reasons == {"position timestamp in the future": 1}
    # and the same jump stamped plausibly (next sample): the physics gate refuses it
    assert not s.on_position(now, 12_000, 5.0, 0.0, 5.0, 0, 0, 0)
    assert s.reasons["position jump"] == 1
    # the genuine samples of the next 9 s are all taken (no "backwards" lockout)
    assert all(hover(s, 12.0, 21.0))
    assert s.pos.rejected == 2 and s.ages(OFF + 21.0)[1] < 0.03


def test_a_pairwise_stamp_step_beyond_the_arrival_step_is_refused():
    s = TelemetryGates()
    assert all(hover(s, 10.0, 11.0))
    s.clock.reset()          # leave only the pairwise check to catch it
    # 0.8 s of vehicle time in 0.02 s of arrival time
    assert not s.on_position(OFF + 11.0 + LAT, 11_800, 0.0, 0.0, 5.0, 0, 0, 0)
    assert s.reasons == {"position timestamp ahead of its arrival": 1}


@pytest.mark.parametrize("vx", [4.5, 2.0])
def test_forged_velocity_held_is_refused_and_the_source_goes_stale(vx):
    s = TelemetryGates(active=True)
    assert all(hover(s, 10.0, 12.0))
    accepted = []
    for k in range(5 * HZ):        # 5 s of forged LOCAL_POSITION_NED, nothing genuine
        t = 12.0 + k / HZ
        accepted.append(s.on_position(OFF + t + LAT, round(t * 1000), 0, 0, 5.0, vx, 0, 0))
    # 4.5 m/s is beyond the vehicle's top speed: all refused, the source goes stale. 2 m/s: the
    # first is refused, and once one is taken the forger's constant samples are repeats of a
    # held DVL fix: only their depth is taken (the filter fuses only z), and the fix ages until
    # telemetry.fix_stale_after releases (companion.service.engage_gates)
    if vx > 4.1:
        assert sum(accepted) == 0 and s.ages(OFF + 17.0)[1] > 4.5 and np.allclose(s.position[3:], 0.0)
    else:
        assert not accepted[0] and s.pos.held >= sum(accepted) - 1
        assert s.fix_age(OFF + 17.0) > 4.5
    # never re-seeded while ACTIVE, whatever the forger keeps sending
    assert s.reseeds == 0


def test_genuine_maneuvers_at_the_vehicles_limits_are_accepted(heavy_limits):
    lim = heavy_limits
    s = TelemetryGates(lim)
    a, alpha = 0.95 * lim.max_accel, 0.95 * lim.max_alpha
    dt = 1e-3                         # integration step; a sample every 20 steps (50 Hz)

    def push(k, n, m=200):
        """Full push for n steps to +V, coast m, full push back to 0, coast, to -V, coast, to 0."""
        phase, i = divmod(k % (4 * (n + m)), n + m)
        return 0.0 if i >= n else (1.0, -1.0, -1.0, 1.0)[phase]

    # along a diagonal up to 90 % of max_speed
    n_lin = int(0.9 * lim.max_speed / a / dt)
    u = np.array([1.0, -1.0, 0.5]) / 1.5
    # roll and yaw up to 90 % of max_rate, yaw crossing +-pi
    n_ang = int(0.9 * lim.max_rate / alpha / dt)
    p0, v0, ang0, w0 = np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 3.0]), np.zeros(3)
    ok, vmax, yaw_max = [], 0.0, 0.0
    for k in range(int(3.0 / dt)):
        acc = push(k, n_lin) * a * u
        wdot = push(k, n_ang, 170) * alpha * np.array([0.3, 0.0, 1.0])
        p0, v0 = p0 + v0 * dt + 0.5 * acc * dt ** 2, v0 + acc * dt
        ang0, w0 = ang0 + w0 * dt + 0.5 * wdot * dt ** 2, w0 + wdot * dt   # theta = 0: T = I
        vmax, yaw_max = max(vmax, float(np.linalg.norm(v0))), max(yaw_max, ang0[2])
        if (k + 1) % 20 == 0:
            t, ms = (k + 1) * dt, k + 1
            wrapped = (ang0 + math.pi) % (2 * math.pi) - math.pi
            ok.append(s.on_position(OFF + t + LAT, ms, *p0, *v0))
            ok.append(s.on_attitude(OFF + t + LAT, ms, *wrapped, *w0))
    assert all(ok), s.reasons
    assert vmax > 0.8 * lim.max_speed and yaw_max > math.pi + 0.5     # yaw wrapped past +-pi


@pytest.mark.integration
@pytest.mark.parametrize("ppm", [100.0, -100.0])
def test_clock_drift_of_100_ppm_is_followed(ppm):
    s = TelemetryGates()
    rate = 1.0 + ppm * 1e-6
    worst = 0.0
    for k in range(20 * 600):      # 600 s at 20 Hz: 60 ms of drift
        t = k / 20.0
        now = OFF + t + LAT
        ms = int(t * rate * 1000)
        assert s.on_attitude(now, ms, 0, 0, 0, 0, 0, 0)
        assert s.on_position(now, ms, 0, 0, 5.0, 0, 0, 0)
        worst = max(worst, max(s.ages(now)))
    assert worst < 0.01 and s.rejected == 0


def test_timesync_is_preferred_and_reveals_a_constant_latency():
    s = TelemetryGates()
    lat = 0.12
    for k in range(100):
        t = 10.0 + k / HZ
        s.on_attitude(OFF + t + lat, round(t * 1000), 0, 0, 0, 0, 0, 0)
    now = OFF + 10.0 + 99 / HZ + lat
    assert s.ages(now)[0] < 0.01            # arrivals alone cannot see a constant delay
    # TIMESYNC: a 10 ms round trip; the vehicle read its clock 5 ms before `now`
    assert s.on_timesync(now, int((now - 0.005 - OFF) * 1e9), 0.010)
    assert s.ages(now)[0] == pytest.approx(lat, abs=0.006)


@pytest.mark.parametrize("late", [0.3, 2.0])
def test_a_clock_seeded_from_a_backlog_is_rebased_outside_active(late):
    from companion.estimation.gates import RESEED_CONFIRM, RESEED_SPAN

    s = TelemetryGates()
    # the very first sample read was `late` s old (a stall before the first read)
    assert s.on_position(OFF + 12.0, round((12.0 - late) * 1000), 0, 0, 5.0, 0, 0, 0)
    pos = hover(s, 12.02, 15.0)[1::2]
    # the fresh samples look `late` s "ahead": refused until RESEED_CONFIRM in a row re-base
    # the clock; after a 2 s gap the position has no anchor left: a re-seed (RESEED_SPAN)
    first = pos.index(True)
    assert first == RESEED_CONFIRM - 1 if late < 0.5 else \
        RESEED_CONFIRM - 1 < first <= RESEED_CONFIRM + RESEED_SPAN * HZ + 1
    assert all(pos[first:]) and s.clock_rebases == 1
    assert max(s.ages(OFF + 15.0)) < 0.03


def test_an_ekf_reset_while_idle_reseeds_but_never_while_active():
    from companion.estimation.gates import RESEED_SPAN

    for active in (False, True):
        s = TelemetryGates(active=active)
        assert all(hover(s, 10.0, 12.0))
        # the EKF resets its position by 3 m and carries on from there
        ok = hover(s, 12.0, 15.0, pos=(3.0, 0.0, 5.0))
        pos = ok[1::2]
        if active:
            assert not any(pos) and s.reseeds == 0 and s.ages(OFF + 15.0)[1] > 2.9
            # released (not ACTIVE any more): the next second of consistent samples re-seeds
            s.active = False
            assert all(hover(s, 15.0, 15.0 + RESEED_SPAN + 0.1, pos=(3.0, 0.0, 5.0))[-1::-2][:3])
        else:
            n_refused = pos.index(True)
            assert RESEED_SPAN * HZ <= n_refused <= RESEED_SPAN * HZ + 2 and all(pos[n_refused:])
        assert s.reseeds == 1 and s.position[0] == pytest.approx(3.0, abs=1e-3)


def test_reseed_on_request_and_refused_while_active():
    s = TelemetryGates()
    assert all(hover(s, 10.0, 11.0))
    s.active = True
    assert not s.reseed()
    s.active = False
    assert s.reseed()
    assert s.on_position(OFF + 11.0 + LAT, 11_000, 30.0, 0.0, 5.0, 0, 0, 0)   # taken as it is


def test_reboot_rebases_the_clock_and_the_other_source():
    s = TelemetryGates()
    assert all(hover(s, 100.0, 101.0))
    # reboot: a new timeline from 0.1 s, arriving now
    t0 = OFF + 120.0
    res = [s.on_attitude(t0 + 0.02 * k, 100 + 20 * k, 0, 0, 0, 0, 0, 0) for k in range(6)]
    assert res == [False] * 4 + [True, True] and s.reboots == 1
    att_age, pos_age = s.ages(t0 + 0.1)
    assert att_age < 0.03 and pos_age == math.inf     # position waits for its own new sample
    assert s.on_position(t0 + 0.11, 210, 1.0, 0, 5.0, 0, 0, 0)
    assert s.ages(t0 + 0.11)[1] < 0.03


@pytest.mark.integration
def test_lockstep_sine_in_a_current_with_noise_has_no_rejections():
    import dataclasses

    from companion.estimation.gates import StateLimits
    from companion.safety.supervisor import Mode
    from sitl.emulator.core import load_sitl_config
    from sitl.harness.lockstep import flight

    cfg = dataclasses.replace(load_sitl_config(), noise=(0.005, 0.02, 0.05, 0.05, 0.0))
    with flight(emulator={"config": cfg, "scenario": "current"}) as f:
        comp = f.companion
        f.engage()
        comp.gates.limits = StateLimits.from_vehicle(comp.vehicle, comp.allocator.wrench_limits())
        for _ in range(int(10.0 / f.period)):
            comp.gates.active = comp.supervisor.mode is Mode.ACTIVE
            f.step()
            assert max(comp.gates.ages(f.emu.time)) < 0.05
        assert comp.supervisor.mode is Mode.ACTIVE
        assert comp.gates.rejected == 0, comp.gates.reasons
        assert comp.gates.att.accepted > 400 and comp.gates.pos.accepted > 400
        assert f.position_errors().mean() < 0.3


def test_a_dvl_dropout_held_for_2_s_is_ridden_through():
    """A DVL that loses bottom lock for 2 s while the vehicle moves at 0.72 m/s (the lockstep
    soak's release at 35 s): ArduSub repeats the last fix (x, y and velocity) with a new depth.
    Before, the repeats joined the consistency track and the first fix after the dropout was
    "inconsistent with its rate" (held velocity over a held position), and so was every one
    after it until the position went stale. Now the repeats bring depth only and the next fix
    is judged against the last one over the 2 s between them."""
    s = TelemetryGates(active=True)
    vel = np.array([0.52, 0.50, -0.2])
    ok = hover(s, 10.0, 12.0, pos=(0.0, 0.0, 8.0), vel=tuple(vel))
    assert all(ok)
    held = s.position.copy()                  # the last fix, repeated
    for k in range(100):                      # 2 s of repeats, the depth moving on
        t = 12.0 + k / HZ
        assert s.on_position(OFF + t + LAT, round(t * 1000), held[0], held[1], 8.0 + vel[2] * t, *vel)
    assert s.pos.held == 100 and s.fix_age(OFF + 14.0 + LAT) == pytest.approx(2.02, abs=0.03)
    # the fixes after it: all taken, the fix age back to a stream period
    assert all(hover(s, 14.0, 15.0, pos=(0.0, 0.0, 8.0), vel=tuple(vel))[1::2])
    assert s.fix_age(OFF + 15.0) < 0.05 and s.pos.rejected == 0


def test_a_fix_held_at_rest_never_ages():
    """On ideal sensors a vehicle at rest (a station hold, minutes in STANDBY) repeats its fix
    bit for bit: held at under HELD_AT_REST_M_S it stays young (CI saw a hold released as stale
    telemetry 10 s in, and an engage after 10 s in PREFLIGHT released at once)."""
    s = TelemetryGates(active=True)
    for k in range(20 * HZ):                       # 20 s of the same fix, at rest
        t = 10.0 + k / HZ
        assert s.on_position(OFF + t + LAT, round(t * 1000), 1.0, 2.0, 5.0, 0.0, 0.0, 0.0)
    assert s.pos.held == 20 * HZ - 1 and s.fix_age(OFF + 30.0) < 0.05


def test_the_gates_euler_rates_are_the_models_transform():
    """The gates turn body rates into Euler rates in scalars, for speed; eq. (5) lives in
    companion.model.Tzyx: both must give the same rates, up to the gimbal margin."""
    from companion.estimation.gates import _GIMBAL, _euler_rates
    from companion.model import Tzyx

    rng = np.random.default_rng(5)
    for _ in range(200):
        phi, theta = rng.uniform(-math.pi, math.pi), rng.uniform(-_GIMBAL, _GIMBAL)
        w = rng.normal(size=3)
        ref = np.asarray(Tzyx(phi, theta), dtype=float) @ w
        assert np.allclose(_euler_rates(phi, theta, *w), ref, rtol=1e-12, atol=1e-12)


def test_a_sample_given_as_numpy_scalars_or_ints_is_judged_like_floats():
    a, b = TelemetryGates(), TelemetryGates()
    for k in range(20):
        ms = 1000 + 20 * k
        assert a.on_attitude(0.02 * k, ms, 0, 0, 0, 0, 0, 0) == b.on_attitude(
            0.02 * k, np.int64(ms), np.float32(0), np.float64(0), 0.0, 0.0, np.float32(0), 0.0)
        assert a.on_position(0.02 * k, ms, 1, 2, 3, 0, 0, 0) == b.on_position(
            0.02 * k, ms, np.float32(1), 2.0, np.float64(3), 0, 0, 0.0)
    assert np.array_equal(a.state(), b.state()) and a.rejected == b.rejected == 0
