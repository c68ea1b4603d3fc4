"""companion.estimation.kalman: the Kalman filter on the vehicle model, offline against the model itself
as the truth (DVL-like fixes, noise, latency, thruster lag), plus one lockstep flight on the
emulator's realistic sensors. Numbers quoted in comments were measured with these seeds."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pytest

from companion.config import ConfigError, read_yaml, resolve
from companion.estimation.kalman import (
    ACTIVE_ATTITUDE_REINIT,
    FUSE_STEPS,
    NS,
    KalmanEstimator,
    KalmanTuning,
    TickBatch,
    command_delay,
    delay_estimate,
    _functions,
    parse_tuning,
)
from companion.model import Rzyx, rk4
from companion.vehicle.ardusub import GUIDED

DT = 0.005          # truth step (s)
TICK = 0.05         # the companion's 20 Hz
STREAM = 0.02       # ATTITUDE / LOCAL_POSITION_NED at 50 Hz
FIX = 0.2           # DVL fixes at 5 Hz
LAG = 0.1           # T200 first-order lag (s)


def wrench(t: float) -> np.ndarray:
    """An open-loop wrench that keeps every axis moving (N, N m)."""
    return np.array([8.0 * math.sin(0.5 * t), 4.0 * math.cos(0.3 * t), 5.0 * math.sin(0.4 * t),
                     0.05 * math.sin(0.9 * t), 0.05 * math.cos(0.6 * t), 0.3 * math.sin(0.7 * t)])


@dataclass
class Run:
    """A simulated run: the truth every step, the ticks' wrenches, the samples with stamps."""

    times: np.ndarray
    truth: np.ndarray                       # (n, 12)
    ticks: list[tuple[float, np.ndarray]]   # (tick time, commanded wrench)
    samples: list[tuple[float, float, str, np.ndarray]] = field(default_factory=list)
    # (arrival, stamp, kind, values)

    def x_at(self, t: float) -> np.ndarray:
        return self.truth[round(t / DT)]


def simulate(vehicle, *, seconds=20.0, seed=0, current=(0.2, -0.1, 0.05), latency=0.0,
             cmd_latency=0.0, noise=True, x0=None, lag=LAG, jitter=0.0, process=None) -> Run:
    """The model (companion.model.rk4 at 5 ms) driven by :func:`wrench` through a thruster lag,
    in a current the filter does not know; telemetry as the emulator's realistic profile makes it
    (50 Hz, DVL fixes at 5 Hz held between them, depth noise per message), arriving ``latency``
    (+ U(0, jitter)) after it was measured. ``process``: (accel, alpha, force_walk, torque_walk)
    densities of a random truth to match the filter's own process model (NEES)."""
    rng = np.random.default_rng(seed)
    F = rk4(vehicle, DT)
    vc = np.asarray(current, dtype=float)
    x = np.zeros(12) if x0 is None else np.asarray(x0, dtype=float).copy()
    x[2] = max(x[2], 5.0)
    n = round(seconds / DT)
    truth = np.zeros((n + 1, 12))
    truth[0] = x
    ticks = []
    cmd = np.zeros(6)
    applied = np.zeros(6)
    pending: list[tuple[float, np.ndarray]] = []
    dist = np.zeros(6)
    M = np.diag(vehicle.M_RB + vehicle.M_A)
    samples = []
    fix_pos = fix_vel = None
    att_n, rate_n = (0.003, 0.005) if noise else (0.0, 0.0)
    pos_n, vel_n, dep_n = (0.01, 0.01, 0.005) if noise else (0.0, 0.0, 0.0)
    for k in range(n + 1):
        t = k * DT
        if k % round(TICK / DT) == 0:
            c = wrench(t)
            ticks.append((t, c))
            pending.append((t + cmd_latency, c))
        while pending and pending[0][0] <= t + 1e-9:
            cmd = pending.pop(0)[1]
        if k % round(FIX / DT) == 0:
            R = Rzyx(*x[3:6])
            fix_pos = x[0:2] + rng.normal(0, pos_n, 2)
            fix_vel = R @ x[6:9] + rng.normal(0, vel_n, 3)
        if k % round(STREAM / DT) == 0:
            d = latency + (rng.uniform(0, jitter) if jitter else 0.0)
            att = np.r_[x[3:6] + rng.normal(0, att_n, 3), x[9:12] + rng.normal(0, rate_n, 3)]
            att[2] = (att[2] + math.pi) % (2 * math.pi) - math.pi
            pos = np.r_[fix_pos, x[2] + rng.normal(0, dep_n), fix_vel]
            samples.append((t + d, t, "attitude", att))
            samples.append((t + d, t, "position", pos))
        if k == n:
            break
        applied = applied + (DT / (lag + DT) if lag > 0 else 1.0) * (cmd - applied)
        tau = applied.copy()
        if process is not None:
            a, al, fw, tw = process
            dist = dist + rng.normal(0, 1, 6) * np.r_[[fw] * 3, [tw] * 3] * math.sqrt(DT)
            white = rng.normal(0, 1, 6) * np.r_[[a] * 3, [al] * 3] / math.sqrt(DT)
            tau = tau + dist + M * white
        x = np.asarray(F(x, tau, vc)).ravel()
        truth[k + 1] = x
    samples.sort(key=lambda s: (s[0], s[1]))     # arrival order (FIFO: stamps stay ordered)
    return Run(np.arange(n + 1) * DT, truth, ticks, samples)


def fly(kf: KalmanEstimator, run: Run, *, cmd_latency=0.0, look=0.0, feed_wrench=True):
    """Feed ``run`` tick by tick as the service would: the samples that have arrived, then the
    tick's wrench; returns per tick (t, estimate at t + look, the last raw sample's 12-state)."""
    out = []
    i = 0
    last_att = last_pos = None
    for t, c in run.ticks:
        while i < len(run.samples) and run.samples[i][0] <= t + 1e-9:
            _, stamp, kind, vals = run.samples[i]
            if kind == "attitude":
                kf.on_attitude(stamp, vals)
                last_att = vals
            else:
                kf.on_position(stamp, vals)
                last_pos = vals
            i += 1
        if feed_wrench:
            kf.on_wrench(t, c, delay=cmd_latency)
        if last_att is not None and last_pos is not None:
            R = Rzyx(*last_att[:3])
            raw = np.r_[last_pos[:3], last_att[:3], R.T @ last_pos[3:6], last_att[3:]]
            out.append((t, kf.state(t + look), raw))
    return out


def errors(run: Run, out, *, look=0.0, skip=2.0):
    """Mean errors (position m, angles rad, linear velocity m/s, rates rad/s) of the estimates
    and of the raw samples against the truth at the estimate's time, after ``skip`` s."""
    est, raw = [], []
    for t, x, r in out:
        if t < skip or t + look > run.times[-1]:
            continue
        tr = run.x_at(t + look)
        for acc, v in ((est, x), (raw, r)):
            e = v - tr
            e[3:6] = (e[3:6] + math.pi) % (2 * math.pi) - math.pi
            acc.append([np.linalg.norm(e[0:3]), np.linalg.norm(e[3:6]), np.linalg.norm(e[6:9]),
                        np.linalg.norm(e[9:12])])
    return np.mean(est, axis=0), np.mean(raw, axis=0)


@pytest.fixture(scope="module")
def run(vehicle):
    """20 s of the realistic profile: 30 ms + U(0, 10 ms) each way, 0.1 s thruster lag."""
    return simulate(vehicle, seconds=20.0, seed=1, latency=0.03, cmd_latency=0.03, jitter=0.01)


# -- delays (pure) ------------------------------------------------------------------------------
def test_delay_estimate_is_half_the_round_trip_plus_half_a_period():
    assert command_delay(0.07) == pytest.approx(0.035)
    assert command_delay(0.07, compute_s=0.01) == pytest.approx(0.045)
    assert command_delay(None) == 0.0 and command_delay(float("nan")) == 0.0
    assert command_delay(-1.0) == 0.0
    assert delay_estimate(0.07, 0.05) == pytest.approx(0.035 + 0.025)
    assert delay_estimate(0.2, 0.05, zoh=0.0) == pytest.approx(0.1)
    assert delay_estimate(None, 0.05) == pytest.approx(0.025)


# -- tuning ---------------------------------------------------------------------------------------
def test_the_documented_tuning_block_parses_to_the_defaults(tmp_path):
    """config/companion.yaml documents every key of estimator.kalman with its default."""
    text = resolve("companion.yaml").read_text()
    block = text[text.index("  # kalman:"):].splitlines()
    lines = ["kalman:"] + ["  " + ln.strip()[1:].strip() for ln in block[2:]
                           if ln.strip().startswith("#") and ":" in ln and not ln.strip()[1:].strip().startswith("#")]
    (tmp_path / "k.yaml").write_text("\n".join(lines) + "\n")
    assert parse_tuning(read_yaml(tmp_path / "k.yaml").section("kalman")) == KalmanTuning()
    (tmp_path / "bad.yaml").write_text("kalman: {force_walk: -1}\n")
    with pytest.raises(ConfigError, match="force_walk"):
        parse_tuning(read_yaml(tmp_path / "bad.yaml").section("kalman"))
    with pytest.raises(ValueError):
        KalmanTuning(position_std=0.0)


# -- accuracy -------------------------------------------------------------------------------------
@pytest.mark.integration
def test_steady_state_errors_against_the_truth(vehicle, run):
    """Realistic noise, DVL fixes at 5 Hz, latency both ways, a current the filter does not
    know. Measured (mean norm, estimate vs raw samples at the tick) with the shipped tuning:
    position 0.006 vs 0.068 m, angles 0.0010 vs 0.022 rad, velocity 0.021 vs 0.030 m/s, rates
    0.015 vs 0.015 rad/s. (The tighter tuning before issue 22, accel_noise 0.05 and alpha_noise
    0.05, gave 0.017 m/s and 0.011 rad/s here, with an exact model, but refused the fixes of a
    vehicle whose model is 15 % off and lost its position: the rates now follow the samples.)"""
    kf = KalmanEstimator(vehicle)
    out = fly(kf, run, cmd_latency=0.03)
    est, raw = errors(run, out)
    assert est[0] < 0.015 and est[0] < 0.25 * raw[0]
    assert est[1] < 0.002 and est[1] < 0.2 * raw[1]
    assert est[2] < 0.025 and est[2] < 0.8 * raw[2]
    assert est[3] < 0.017 and est[3] < 1.1 * raw[3]
    assert kf.rejected == 0 and kf.ready
    # 9 in 10 position messages repeat a held fix: only their depth is fused
    assert kf.pos.held == pytest.approx(0.9 * (kf.pos.fused + 1), rel=0.02)
    # the current's drag is in the disturbance estimate, a body wrench like the L1's sigma
    assert np.linalg.norm(kf.disturbance[:3]) > 1.0


@pytest.mark.integration
def test_without_the_applied_wrench_the_estimate_is_worse(vehicle, run):
    """The wrench history is what the prediction stands on (measured: velocity 0.021 / 0.030 m/s,
    rates 0.015 / 0.021 rad/s with / without it: the disturbance state then carries the thrust)."""
    with_w = errors(run, fly(KalmanEstimator(vehicle), run, cmd_latency=0.03))[0]
    without = errors(run, fly(KalmanEstimator(vehicle), run, feed_wrench=False))[0]
    assert without[2] > 1.3 * with_w[2] and without[3] > 1.2 * with_w[3]


@pytest.mark.integration
def test_a_delayed_stream_fused_at_its_own_time_gives_the_same_estimate(vehicle):
    """The same samples arriving 100 ms late: the estimate at a stamp is the one the undelayed
    stream gave there (the wrench history is the same)."""
    prompt = simulate(vehicle, seconds=8.0, seed=2)
    late = simulate(vehicle, seconds=8.0, seed=2, latency=0.1)
    assert [s[1:3] for s in prompt.samples] == [s[1:3] for s in late.samples]
    a, b = KalmanEstimator(vehicle), KalmanEstimator(vehicle)
    ea = {round(t, 3): x for t, x, _ in fly(a, prompt)}
    eb = {round(t - 0.1, 3): x for t, x, _ in fly(b, late, look=-0.1)}
    common = sorted(set(ea) & set(eb))
    assert len(common) > 100
    d = np.array([np.abs(ea[t] - eb[t]) for t in common if t > 1.0])
    assert d[:, 0:3].max() < 1e-6 and d[:, 6:12].max() < 1e-6


@pytest.mark.integration
def test_out_of_order_sources_are_fused_in_time_order(vehicle):
    """Position 100 ms behind attitude: every position sample is older than the attitude
    already fused, so the filter goes back and fuses again; the result is the in-order one."""
    prompt = simulate(vehicle, seconds=6.0, seed=3)
    skew = simulate(vehicle, seconds=6.0, seed=3)
    skew.samples = sorted(((a + (0.1 if k == "position" and s > 0.5 else 0.0), s, k, v)
                           for a, s, k, v in skew.samples), key=lambda q: (q[0], q[1]))
    a, b = KalmanEstimator(vehicle), KalmanEstimator(vehicle)
    fly(a, prompt)
    fly(b, skew)
    t_end = prompt.ticks[-1][0]
    for arrival, stamp, kind, vals in skew.samples:        # the last 100 ms of position
        if arrival > t_end + 1e-9:
            b.on_position(stamp, vals)
    assert b.replays > 200 and b.rejected == 0
    xa, xb = a.state(t_end), b.state(t_end)
    assert np.abs(xa - xb)[0:3].max() < 1e-6 and np.abs(xa - xb)[6:12].max() < 1e-6


@pytest.mark.integration
def test_predicting_150_ms_ahead_beats_holding_the_last_sample(vehicle, run):
    """state(now + 150 ms) with the applied wrench (held past now) against the truth 150 ms
    later. Measured: position 0.009 vs 0.149 m, angles 0.004 vs 0.096 rad, velocity 0.026 vs
    0.056 m/s, rates 0.034 vs 0.054 rad/s (raw = the last samples, held)."""
    out = fly(KalmanEstimator(vehicle), run, cmd_latency=0.03, look=0.15)
    est, raw = errors(run, out, look=0.15)
    assert est[0] < 0.2 * raw[0] and est[1] < 0.2 * raw[1]
    assert est[2] < 0.7 * raw[2]
    assert est[3] < raw[3]


# -- gating ---------------------------------------------------------------------------------------
def _settled(vehicle, run, seconds=6.0):
    kf = KalmanEstimator(vehicle)
    short = Run(run.times, run.truth, [tk for tk in run.ticks if tk[0] <= seconds],
                [s for s in run.samples if s[0] <= seconds])
    fly(kf, short, cmd_latency=0.03)
    return kf


@pytest.mark.integration
def test_the_gate_rejects_a_teleport_and_a_forged_velocity(vehicle, run):
    kf = _settled(vehicle, run)
    kf.active = True
    t = kf.t + 0.02
    x = kf.state(t)
    v_ned = Rzyx(*x[3:6]) @ x[6:9]
    good = np.r_[x[0:3], v_ned]
    before = kf.state(t)
    assert not kf.on_position(t, good + np.r_[5.0, 0, 0, 0, 0, 0])            # 5 m teleport
    assert kf.reasons == {"position position innovation": 1}
    forged = good.copy()
    forged[3:6] = v_ned + 4.5 * np.array([0.0, 1.0, 0.0])                    # 4.5 m/s sideways
    forged[0] += 0.001                                                         # a new fix
    assert not kf.on_position(t + 0.01, forged)
    assert kf.reasons["position velocity innovation"] == 1
    assert not kf.on_attitude(t, np.r_[x[3:5], x[5] + 0.5, x[9:12]])            # yaw jump
    assert kf.reasons["attitude angles innovation"] == 1
    assert np.allclose(kf.state(t), before)                  # nothing of them was fused
    assert kf.on_position(t + 0.02, good + np.r_[0.01, 0, 0, 0.01, 0, 0])   # a genuine one is
    # while engaged, a run of rejections never re-initialises: the source only ages
    for i in range(10):
        assert not kf.on_position(t + 0.04 + 0.02 * i, good + np.r_[5.0 + 0.01 * i, 0, 0, 0, 0, 0])
    assert kf.ages(t + 0.3)[1] == pytest.approx(0.28, abs=1e-9)
    kf.active = False                        # not engaged: a consistent jump re-initialises
    for i in range(5):
        kf.on_position(t + 0.3 + 0.02 * i, good + np.r_[5.0 + 0.01 * i, 0, 0, 0, 0, 0])
    assert kf.state(kf.t)[0] == pytest.approx(good[0] + 5.04, abs=0.05)


@pytest.mark.integration
def test_while_engaged_a_run_of_attitude_samples_the_model_misses_re_initialises_the_attitude(vehicle, run):
    """rov-bench latency at 150 ms each way: the vehicle yawed at 0.6 rad/s that the model did not
    predict; the filter refused every ATTITUDE sample, the attitude went stale and the companion
    released. The AHRS is the better witness: after ``ACTIVE_ATTITUDE_REINIT`` rejections in a row the
    attitude is taken from the samples (a single outlier is still refused)."""
    kf = _settled(vehicle, run)
    kf.active = True
    t = kf.t + 0.02
    x = kf.state(t)
    att = np.r_[x[3:5], x[5], x[9:11], x[11]]
    outlier = att + np.r_[0, 0, 0, 0, 0, 0.6]
    assert not kf.on_attitude(t, outlier)                     # one outlier: refused
    assert kf.on_attitude(t + 0.02, att)                      # and the run ends
    n = ACTIVE_ATTITUDE_REINIT
    fused = [kf.on_attitude(t + 0.04 + 0.02 * i, att + np.r_[0, 0, 0.6 * 0.02 * i, 0, 0, 0.6])
             for i in range(n + 1)]
    assert fused == [False] * (n - 1) + [True, True]       # the n-th re-initialises from itself
    last = t + 0.04 + 0.02 * n
    assert kf.state(last)[11] == pytest.approx(att[5] + 0.6, abs=0.02)    # it follows the AHRS
    assert sum(v for k, v in kf.reasons.items() if k.startswith("attitude")) >= n


# -- consistency ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_nees_is_consistent_on_a_run_that_matches_the_process_model(vehicle):
    """Truth driven by the filter's own process model (white accelerations, random-walk
    disturbance, no current), measurements with the filter's noise and no held fixes: the
    normalised estimation error squared of the 12-state, averaged over the run, is near its
    dimension (measured 11.3 over 10 s; 99.5 % of single NEES below chi2(0.99, 12) = 26.2)."""
    tc = KalmanTuning()
    tr = simulate(vehicle, seconds=12.0, seed=4, current=(0, 0, 0), noise=True, lag=LAG,
                  process=(tc.accel_noise, tc.alpha_noise, tc.force_walk, tc.torque_walk))
    kf = KalmanEstimator(vehicle, KalmanTuning(angle_std=0.003, rate_std=0.005,
                                               position_std=0.01, velocity_std=0.01,
                                               depth_std=0.005))
    nees = []
    i = 0
    for t, c in tr.ticks:
        while i < len(tr.samples) and tr.samples[i][0] <= t + 1e-9:
            _, st, kind, vals = tr.samples[i]
            (kf.on_attitude if kind == "attitude" else kf.on_position)(st, vals)
            i += 1
        kf.on_wrench(t, c)
        if t > 2.0:
            e = kf.s[:12] - tr.x_at(kf.t)
            e[5] = (e[5] + math.pi) % (2 * math.pi) - math.pi
            nees.append(float(e @ np.linalg.solve(kf.P[:12, :12], e)))
    nees = np.array(nees)
    assert 0.5 * 12 < nees.mean() < 1.6 * 12, nees.mean()
    assert np.mean(nees < 26.2) > 0.9


# -- the emulator: TIMESYNC through the link's delays -------------------------------------------
def _advance(gcs, seconds):
    """Lockstep over MAVLink: everything the vehicle sent until ``seconds`` later, in order."""
    from sitl.emulator.core import MAV_CMD_LOCKSTEP_ADVANCE
    gcs.mav.command_long_send(1, 1, MAV_CMD_LOCKSTEP_ADVANCE, 0, seconds, 0, 0, 0, 0, 0, 0)
    seen = []
    while True:
        m = gcs.conn.recv_match(blocking=True, timeout=10)
        assert m is not None, "no lockstep ACK"
        if m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_LOCKSTEP_ADVANCE:
            return seen
        seen.append(m)


@pytest.mark.integration
@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_timesync_answers_travel_the_delayed_link(sensors):
    """The request is read after the command latency, the answer leaves with the telemetry:
    the round trip measures the link (realistic: 30 + 30 ms + jitter); ideal: at once."""
    from sitl.harness.clients import MavClient, running_emulator
    with running_emulator(lockstep=True, sensors=sensors, seed=5) as emu, \
            MavClient(emu.ports[0]) as gcs:
        _advance(gcs, 0.5)
        sent = emu.time
        gcs.mav.timesync_send(0, 4242)
        msgs = _advance(gcs, 0.2)
        if sensors == "ideal":          # answered before the advance even starts
            ts = [m for m in msgs if m.get_type() == "TIMESYNC"]
            assert ts and ts[0].tc1 == round(sent * 1e9) and msgs.index(ts[0]) == 0
            return
        ts = [i for i, m in enumerate(msgs) if m.get_type() == "TIMESYNC" and m.ts1 == 4242]
        assert len(ts) == 1
        read = msgs[ts[0]].tc1 * 1e-9 - sent       # the vehicle read its clock this late
        assert 0.03 - 1e-9 <= read <= 0.04 + 0.0025 + 1e-9
        # in the telemetry's FIFO: after the ATTITUDE built with it, before later ones
        before = [m.time_boot_ms for m in msgs[:ts[0]] if m.get_type() == "ATTITUDE"]
        after = [m.time_boot_ms for m in msgs[ts[0]:] if m.get_type() == "ATTITUDE"]
        assert before and max(before) <= msgs[ts[0]].tc1 / 1e6 + 1 and after


# -- one lockstep flight on the realistic sensors -------------------------------------------------
@pytest.mark.integration
def test_lockstep_flight_estimate_beats_the_raw_samples():
    """The companion flies the sine on the realistic profile (on its own filter, the default);
    a second filter is fed alongside as the service feeds its own: every sample the gated store
    accepts, at its vehicle stamp on the companion clock, and the delivered wrench of each
    command. Against the emulator's truth at the tick, measured over the last 10 of 12 s:
    position 0.015 vs 0.094 m, velocity 0.029 vs 0.021 m/s (mean norms). The raw velocity is
    good here (an exact model, a smooth flight on the filter); the filter's, tuned for a model
    that is up to 40 % off (issue 22), follows the samples within 1.5 times their error, while
    its position, between 5 Hz fixes and over the latency, is six times better."""
    from companion.safety.supervisor import Mode
    from sitl.harness.lockstep import flight

    with flight(emulator={"sensors": "realistic"}, trajectory="sine") as f:
        comp = f.companion
        kf = KalmanEstimator(comp.vehicle)
        store = comp.gates
        real_att, real_pos = store.on_attitude, store.on_position

        def on_attitude(now, boot_ms, *vals):
            ok = real_att(now, boot_ms, *vals)
            if ok:
                kf.on_attitude(store.clock.to_local(boot_ms / 1e3), vals)
            return ok

        def on_position(now, boot_ms, *vals):
            ok = real_pos(now, boot_ms, *vals)
            if ok:
                kf.on_position(store.clock.to_local(boot_ms / 1e3), vals)
            return ok

        store.on_attitude, store.on_position = on_attitude, on_position
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)                                # GUIDED engages the companion
        f.run_until(lambda r: r.mode is Mode.ACTIVE and comp.output.ready, 3.0)
        alloc = comp.allocator
        real_w2p = alloc.wrench_to_pwm

        def wrench_to_pwm(w):
            pwm, delivered = real_w2p(w)
            kf.on_wrench(f.emu.time, delivered, delay=command_delay(comp.link.rtt_median_s))
            return pwm, delivered

        alloc.wrench_to_pwm = wrench_to_pwm
        kf.active = True
        rows = []
        for _ in range(int(12.0 / f.period)):
            rep = f.step()
            assert rep.mode is Mode.ACTIVE
            truth = f.emu.snapshot().x
            rows.append((kf.state(f.emu.time) - truth, store.state() - truth))
        rtt = comp.link.rtt_median_s
    e = np.array([[np.linalg.norm(a[0:3]), np.linalg.norm(a[6:9]), np.linalg.norm(b[0:3]),
                   np.linalg.norm(b[6:9])] for a, b in rows[40:]])
    est_pos, est_vel, raw_pos, raw_vel = e.mean(axis=0)
    print(f"lockstep: position {est_pos:.3f} vs {raw_pos:.3f} m, velocity {est_vel:.3f} vs "
          f"{raw_vel:.3f} m/s, rtt {rtt}, rejected {kf.reasons}, held {kf.pos.held}")
    assert rtt is not None and rtt > 0.05          # TIMESYNC now measures the delayed link
    assert est_pos < 0.3 * raw_pos and est_vel < 1.5 * raw_vel
    # the raw-fed controller's engage transient (roll torques up to 30 N m, changing each tick
    # while the sample times carry lockstep's 10-17 ms offset error) leaves a few refused
    # attitude samples (measured 19 of ~600). No position sample is refused by the gates. On a
    # loaded machine (2 of 6 runs in the full suite, 0 of 9 alone) this test's own filter also
    # dropped 2 + 2 samples "older than the history": fed by the test at the store's clock
    # mapping of the moment, not by the service, and not a judgement of the samples.
    late = {k: v for k, v in kf.reasons.items() if "older than the history" in k}
    gated = kf.rejected - sum(late.values())
    assert gated < 0.05 * kf.att.fused and sum(late.values()) <= 6, kf.reasons
    assert not any(k.startswith("position") for k in kf.reasons if k not in late), kf.reasons


def _fly(filter_, seconds=20.0, **overrides):
    """The service flying the sine in the current on realistic sensors; true error while ACTIVE."""
    from companion.safety.supervisor import Mode
    from sitl.harness.lockstep import flight

    with flight(emulator=dict(sensors="realistic", scenario="current", params={"FS_PILOT_INPUT": 0}),
                state_filter=filter_, trajectory="sine", **overrides) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 10.0)
        errs = []
        for _ in range(int(seconds / f.period)):
            rep = f.step()
            assert rep.mode is Mode.ACTIVE, f.companion.supervisor.release_cause
            # against the reference now (x_ref is taken the look-ahead ahead of it)
            errs.append(float(np.linalg.norm(f.emu.snapshot().x[:3] - rep.p_ref_now)))
        return float(np.mean(errs))


@pytest.mark.integration
def test_the_service_flies_realistic_sensors_better_with_the_filter():
    """Wired into the service (estimator.filter: kalman): on 5 Hz held DVL fixes with noise the
    filter's velocities make the tracking better than the raw samples (measured here, thrusters
    preset, 20 s: 0.052 m against 0.119 m; against the look-ahead's reference, as this test once
    judged, the filter's run read 0.097 m)."""
    raw = _fly("none")
    kf = _fly("kalman")
    assert kf < 0.8 * raw, (kf, raw)


# -- compiled code and the tick batch ---------------------------------------------------------------
@pytest.mark.integration
def test_the_compiled_filter_gives_the_interpreted_numbers(vehicle, run):
    """KalmanEstimator.compile swaps in the same functions as C (the service does it in the
    controller's build): the same run, the same estimate to rounding."""
    a, b = KalmanEstimator(vehicle), KalmanEstimator(vehicle)
    info = b.compile()
    assert set(info) == {"compiled", "compile_s"}
    short = Run(run.times, run.truth, [tk for tk in run.ticks if tk[0] <= 3.0],
                [s for s in run.samples if s[0] <= 3.0])
    fly(a, short, cmd_latency=0.03)
    fly(b, short, cmd_latency=0.03)
    assert (a.att.fused, a.pos.fused) == (b.att.fused, b.pos.fused) and a.reasons == b.reasons
    assert np.allclose(a.state(a.t + 0.1), b.state(b.t + 0.1), atol=1e-9)
    assert np.allclose(a.covariance(), b.covariance(), atol=1e-9)


def test_one_fusing_call_is_its_steps_and_its_update_exactly(vehicle):
    """A sample's propagation and update in one call (kf_fuse_<kind>N, issue 26) gives, bit
    for bit, N single kf_predict steps followed by kf_update_<kind>, for every N it is built
    for and every kind; kf_predicts is FUSE_STEPS such steps."""
    fns = _functions(vehicle)
    rng = np.random.default_rng(3)
    s0 = np.concatenate([rng.normal(0, 0.3, 12), rng.normal(0, 2.0, 6)])
    A = rng.normal(0, 0.1, (NS, NS))
    P0 = A @ A.T + np.eye(NS) * 0.01
    for n in range(FUSE_STEPS + 1):
        taus = rng.normal(0, 20.0, (6, n))
        hs = rng.uniform(0.001, 0.02, n)
        qs = rng.uniform(0.0, 1e-3, (NS, n))
        s, P = ca.DM(s0), ca.DM(P0)
        for k in range(n):
            s, P = fns["kf_predict"](s, P, taus[:, k], hs[k], qs[:, k])
        if n == FUSE_STEPS:
            sb, Pb = fns["kf_predicts"](s0, P0, taus, hs, qs)
            assert np.array_equal(np.array(sb), np.array(s)) and np.array_equal(np.array(Pb), np.array(P))
        for kind, m in (("attitude", 6), ("position", 6), ("depth", 1)):
            z, r = rng.normal(0, 0.5, m), rng.uniform(1e-4, 1e-2, m)
            want = fns[f"kf_update_{kind}"](s, P, z, r)
            got = fns[f"kf_fuse_{kind}{n}"](s0, P0, taus, hs, qs, z, r)
            for w, g in zip(want, got):
                assert np.array_equal(np.array(w), np.array(g)), (kind, n)


def test_each_steps_noise_and_mean_wrench_are_the_scalar_formulas_to_the_bit(vehicle):
    """The batch inputs of one call, filled a call at a time, are per step ``rate h + cube
    h^3 / 3`` (the walk densities of a known or an unknown wrench) and the lagged wrench's
    mean ``tau + (lag0 - tau) e``, exactly as computed one step at a time with Python floats:
    steps whose h^3 numpy's SIMD power rounds otherwise are among them (a last-bit change
    moved campaign rows)."""
    import companion.estimation.kalman as K
    kf = KalmanEstimator(vehicle)
    kf.compile()
    T = kf.tuning.actuator_lag
    assert T > 0
    rng = np.random.default_rng(7)
    hs = rng.uniform(0.001, 0.02, 4000)
    odd = [h for h in hs if float(np.power(np.array([h]), 3)[0]) != h ** 3]
    chosen = (odd + list(hs))[:FUSE_STEPS]
    known = K._Input(0.0, rng.normal(0, 20, 6), rng.normal(0, 20, 6), True)
    unknown = K._Input(0.0, np.zeros(6), np.zeros(6), False)
    for inp in (known, unknown):
        a, chunk = 0.013, []
        for h in chosen:
            chunk.append((a, a + h, inp))
            a += h
        fn = kf._fn[f"kf_fuse_attitude{FUSE_STEPS}"]
        kf._fill(fn, chunk)
        qs = fn.args[4].reshape(FUSE_STEPS, NS)
        taus = fn.args[2].reshape(FUSE_STEPS, 6)
        for k, (a, b, _) in enumerate(chunk):
            h = b - a
            assert fn.args[3][k] == h
            assert np.array_equal(qs[k], kf._q_rates[inp.known] * h + kf._q_cube * h ** 3 / 3)
            want = np.zeros(6)
            if inp.known:
                e = T / h * (math.exp(-(a - inp.t) / T) - math.exp(-(b - inp.t) / T))
                want = inp.tau + (inp.lag0 - inp.tau) * e
            assert np.array_equal(taus[k], want)


def test_tick_batch_keeps_the_latest_attitude_every_new_fix_and_the_latest_repeat():
    batch = TickBatch()
    fix1 = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.0])
    batch.position(0.00, fix1)
    batch.attitude(0.01, np.zeros(6))
    batch.position(0.02, fix1 + np.r_[0, 0, 0.01, 0, 0, 0])       # a repeat (only z new)
    batch.attitude(0.03, np.ones(6))
    fix2 = fix1 + np.r_[0.05, 0, 0.02, 0, 0, 0]
    batch.position(0.04, fix2)                                     # a new fix
    batch.position(0.06, fix2 + np.r_[0, 0, 0.01, 0, 0, 0])        # its repeat
    batch.position(0.08, fix2 + np.r_[0, 0, 0.02, 0, 0, 0])        # the latest repeat
    out = batch.flush()
    assert [(t, k) for t, k, _ in out] == [(0.00, "position"), (0.03, "attitude"),
                                           (0.04, "position"), (0.08, "position")]
    assert np.array_equal(out[1][2], np.ones(6)) and out[3][2][2] == pytest.approx(3.04)
    assert batch.flush() == []
    batch.position(0.10, fix2)                                     # still the same fix: a repeat
    assert [(t, k) for t, k, _ in batch.flush()] == [(0.10, "position")]


def test_an_attitude_sample_never_moves_a_position_that_held_fixes_left_unobserved(vehicle):
    """The engage a real-time service saw on the emulator at rest (the CI's browser test): six
    seconds of STANDBY (the wrench unknown) with every LOCAL_POSITION_NED bit-identical, so each
    is a held fix and only z is fused; x and y grow to hundreds of m^2 of variance. The first
    commanded wrench then correlated them with the attitude, and the next ATTITUDE sample (the
    vehicle still at rest, zero innovation to a few mrad) moved x by -11 m: the controller
    answered with 134 N of surge and the QPs failed. Consider updates keep x and y put."""
    kf = KalmanEstimator(vehicle, KalmanTuning())
    at_rest, level = np.array([0.0, 0.0, 12.0, 0.0, 0.0, 0.0]), np.zeros(6)
    t = 0.0
    for _ in range(125):                              # 6.25 s of STANDBY at 20 Hz
        kf.on_wrench(t, None)
        kf.on_position(t + 0.01, at_rest)
        kf.on_attitude(t + 0.01, level)
        t += 0.05
    assert kf.pos.held > 100 and kf.P[0, 0] > 10.0    # x unobserved (measured: 459 m^2)
    kf.active = True
    for tau in (np.zeros(6), np.array([21.6, 24.6, 62.7, -4.1, 2.9, 0.2]),
                np.array([133.7, 2.5, 31.3, -1.4, 22.0, -0.6])):
        kf.on_wrench(t, tau)
        t += 0.05
        kf.on_position(t, at_rest)
        assert kf.on_attitude(t, level)
        assert np.linalg.norm(kf.s[:2]) < 0.1, kf.s[:3]    # the old update: -11.3, -1.6


def test_a_phantom_wrench_is_moved_out_of_the_disturbance_and_its_history(vehicle):
    """KalmanEstimator.correct_actuation: d += phantom now and in every kept posterior (a late
    sample re-fused from the history must not bring the phantom back); bad input is ignored."""
    kf = KalmanEstimator(vehicle, KalmanTuning())
    x = np.zeros(12)
    for k in range(10):
        t = k * STREAM
        kf.on_wrench(t, np.zeros(6))
        kf.on_attitude(t, np.r_[x[3:6], x[9:12]])
        kf.on_position(t, np.r_[x[0:3], x[6:9]])
    before = kf.disturbance
    posts = [p.s[12:].copy() for p in kf._posts]
    phantom = np.array([-12.0, 3.0, 0.0, 0.0, 0.0, 0.8])
    assert kf.correct_actuation(phantom)
    np.testing.assert_allclose(kf.disturbance, before + phantom)
    assert len(kf._posts) == len(posts) > 0
    for p, old in zip(kf._posts, posts):
        np.testing.assert_allclose(p.s[12:], old + phantom)
    assert not kf.correct_actuation(np.array([np.inf, 0, 0, 0, 0, 0]))
    assert not kf.correct_actuation(np.zeros(3))
    np.testing.assert_allclose(kf.disturbance, before + phantom)
