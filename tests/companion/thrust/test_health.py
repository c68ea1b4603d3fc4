"""A dead or stuck thruster (issue 15 item 2): injected by the emulator, named by
companion.thruster_health from the L1 estimate within 2 s, flown around on the seven others.

Closed loop: the companion's controller (the realtime preset at the companion's 20 Hz) on the
truth plant, its wrench through the eight-thruster allocation with motor j zeroed from T on
(sitl.world.closed_loop's ``actuator``). Lockstep: the companion flying rov-sitl, which fails the
motor itself (``fail_thruster``); the service is not wired to the detector yet, so the test
wraps the controller's step to feed it and builds the new allocator on detection.
"""

import numpy as np
import pytest

from companion.thrust.allocation import Allocator, pwm_to_wrench
from companion.config import ConfigError
from companion.control.controller import load_controller_config
from companion.model import load_vehicle
from companion.mission.reference import load_trajectory
from companion.service.companion import at_rate
from companion.safety.supervisor import Mode
from companion.thrust.health import (HealthConfig, ThrusterFailure, ThrusterHealth,
                                       column_fits, replan_allocator)
from companion.thrust.thrusters import load_thrusters
from sitl.emulator.cli import build_parser
from sitl.world.closed_loop import simulate
from sitl.world.disturbances import load_condition
from sitl.emulator.core import parse_fail_thruster, thruster_failures
from sitl.harness.lockstep import flight
from sitl.harness.clients import running_emulator

PERIOD = 0.05          # the companion's tick (loop.rate_hz 20)
THR = load_thrusters()
B = Allocator(THR).B


# -- the fit and the detector on synthetic data ------------------------------------------------
def test_column_fits_find_the_column_and_the_gain():
    rng = np.random.default_rng(1)
    f = rng.uniform(-20, 20, (40, 8))
    w = np.array([1, 1, 1, 25, 25, 25.0])
    for j in range(8):
        y = -np.outer(f[:, j], B[:, j]) + 0.05 * rng.standard_normal((40, 6))
        a, r2, e = column_fits(y, f, B, w)
        assert a[j] == pytest.approx(1.0, abs=0.02) and r2[j] > 0.99 and e[j] > 5
        others = [r2[k] for k in range(8) if k != j]
        assert max(others) < 0.6, (j, others)   # the other columns explain much less
    # a deficit orthogonal to the column is not explained by it
    a, r2, _ = column_fits(np.outer(f[:, 0], np.array([0, 0, 1, 0, 0, 0.])), f, B, w)
    assert r2[0] < 1e-9
    assert all(np.array_equal(v, np.zeros(8)) for v in column_fits(np.zeros((40, 6)), f, B, w))
    # a column whose thrusts never vary explains nothing (and is not divided by zero)
    held = f.copy()
    held[:, 3] = 7.0
    a, r2, e = column_fits(-np.outer(f[:, 0], B[:, 0]), held, B, w)
    assert (a[3], r2[3], e[3]) == (0.0, 0.0, 0.0) and r2[0] > 0.99


def test_the_compiled_fit_is_column_fits_to_rounding_degenerate_windows_included():
    """The watch's fit runs as one compiled call (fits_function); over random windows, windows
    whose deficit is zero and windows where one thruster's thrust never varies, it gives
    column_fits' a, R2 and E to 1e-12, and the detector built on it the same ``last`` fits."""
    from companion.codegen import FastCall, compiled
    from companion.thrust.health import fits_function, wrench_weights
    w = wrench_weights(0.2)
    fc = FastCall(compiled(fits_function(B, w, 20))[0])
    rng = np.random.default_rng(5)
    for trial in range(300):
        y = rng.normal(0, 5, (20, 6))
        f = rng.uniform(-30, 30, (20, 8))
        if trial % 3 == 0:
            f[:, trial % 8] = 4.0
        if trial % 5 == 0:
            y[:] = 0.0
        if trial % 4 == 0:
            j = trial % 8
            y = -np.outer(f[:, j], B[:, j]) + 0.1 * rng.standard_normal((20, 6))
        fc.args[0][:] = y.ravel(order="F")
        fc.args[1][:] = f.ravel(order="F")
        fc()
        for want, got in zip(column_fits(y, f, B, w), fc.res):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    det = ThrusterHealth(B, PERIOD)
    for k in range(60):
        det.update(k * PERIOD, rng.normal(0, 3, 6), rng.uniform(-20, 20, 8), rng.normal(0, 3, 6))
    d, F = det._d.view(), det._f.view()
    nb = len(d) - det._nw
    y = d[nb:] - (d[:nb] if nb >= det._nb else d[nb:]).mean(axis=0)
    a, r2, e = column_fits(y, F[nb:], B, det._w)
    for m, (am, r2m, em) in det.last.items():
        assert (am, r2m, em) == pytest.approx((a[m - 1], r2[m - 1], e[m - 1]), abs=1e-12)


def _one_dominant(cfg, dead):
    """Motor 5 commanded 30 N, the seven others 8 N at their own frequencies; the evidence is the
    environment plus either a dead ``dead`` or (None) every thruster giving 70 % less, a model
    error (mass, added mass) that mostly looks like motor 5. Returns the motor named, or None."""
    det = ThrusterHealth(B, PERIOD, config=cfg)
    rng = np.random.default_rng(0)
    prev = None
    for k in range(int(20 / PERIOD)):
        t = k * PERIOD
        f = np.array([8 * np.sin(w * t + j) for j, w in enumerate([0.7, 1.1, 1.9, 2.3, 1.3, 2.9, 3.1, 1.7])])
        f[4] = 30 * np.sin(1.3 * t)
        sigma = np.array([8.0, 3.0, 2.0, 0.2, 0.4, 0.1]) + np.r_[rng.normal(0, 0.3, 3), np.zeros(3)]
        if prev is not None:
            sigma = sigma - (0.7 * (B @ prev) if dead is None else B[:, dead - 1] * prev[dead - 1])
        prev = f
        named = det.update(t, sigma, f, B @ f)
        if named is not None:
            return named
    return None


def test_a_loss_shared_by_every_thruster_is_not_named_as_the_one_commanded_most():
    """The watch compares the one-column fit with every working thruster losing a common
    fraction: a model error is not a dead thruster. Without that check the model error is named
    as motor 5; a truly dead motor 5 under the same commands is still named."""
    assert _one_dominant(HealthConfig(uniform_margin=None), None) == 5     # the false naming
    assert _one_dominant(HealthConfig(), None) is None
    assert _one_dominant(HealthConfig(), 5) == 5


def _synthetic(motor, mode, T, seconds=20.0, seed=0, declared=(), lag_s=0.0, response_s=0.0,
               config=None):
    """sigma_hat as (1) of the module doc: a constant current, noise, and the failure; with
    ``lag_s`` the failure's deficit reaches the evidence through a first-order lag (the filter's
    disturbance estimate), and ``response_s`` is what the detector is told of it."""
    rng = np.random.default_rng(seed)
    seen = np.zeros(6)
    det = ThrusterHealth(B, PERIOD, declared=declared, config=config)
    alloc = Allocator(THR)
    d = np.array([8.0, 3.0, 2.0, 0.2, 0.4, 0.1])
    prev, stuck, named = None, None, []
    for k in range(int(seconds / PERIOD)):
        t = k * PERIOD
        tau = np.array([20 * np.sin(2.1 * t), 15 * np.cos(1.7 * t), 30 * np.sin(1.3 * t),
                        2 * np.sin(2.9 * t), 1.5 * np.cos(2.3 * t), 3 * np.sin(1.9 * t)])
        f = alloc.thrusts(tau)
        sigma = d + rng.normal(0, 1, 6) * [0.3, 0.3, 0.3, 0.05, 0.05, 0.05]
        if prev is not None and motor and t - PERIOD >= T:
            stuck = prev[motor - 1] if stuck is None else stuck
            lost = B[:, motor - 1] * (prev[motor - 1] - (stuck if mode == "stuck" else 0.0))
            seen = lost if lag_s <= 0 else seen - np.expm1(-PERIOD / lag_s) * (lost - seen)
            sigma = sigma - seen
        m = det.update(t, sigma, f, tau, response_s=response_s)
        if m is not None:
            named.append((m, t))
        prev = f
    return det, named


@pytest.mark.parametrize("motor", range(1, 9))
@pytest.mark.parametrize("mode", ["zero", "stuck"])
def test_detector_names_each_motor_within_2_s(motor, mode):
    det, named = _synthetic(motor, mode, T=8.0)
    assert len(named) == 1 and named[0][0] == motor, named
    assert 0.0 < named[0][1] - 8.0 <= 2.0, named
    assert det.failed == {motor} and isinstance(det.failures[0], ThrusterFailure)
    assert f"thruster {motor} failed" in det.failures[0].message()


def test_evidence_that_lags_like_the_filters_disturbance_is_named_sooner_once_the_lag_is_known():
    """NMPC alone gives the watch the filter's disturbance, which follows a lost thrust as a
    first-order lag (~1 s). Fitted against the thrusts as commanded, a dead motor was named
    0.7-6.3 s after it died (3 s in the mean over the eight); against the thrusts through the same
    lag, each within 1 s."""
    from companion.thrust.health import FILTER_RESPONSE_S
    late, known = [], []
    for motor in range(1, 9):
        for out, response in ((late, 0.0), (known, FILTER_RESPONSE_S)):
            named = _synthetic(motor, "zero", T=8.0, lag_s=FILTER_RESPONSE_S, response_s=response)[1]
            assert [m for m, _ in named] == [motor], (motor, response, named)
            out.append(named[0][1] - 8.0)
    assert max(known) <= 1.0 < max(late), (known, late)
    assert sum(late) > 2.5 * sum(known), (known, late)


@pytest.mark.parametrize("motor", [1, 5])
def test_a_motor_dead_from_the_start_is_judged_before_a_baseline_exists(motor):
    """Dead from the start (the campaign's case): the deficit is there from the first tick, so no
    baseline of "normal" before the window exists. The watch judges the window against its own
    mean until the baseline is full: named within window + confirmation + 0.5 s. Waiting for the
    baseline (start_centred false) names it only after window_s + baseline_s (3 s)."""
    cfg = HealthConfig()
    assert cfg.start_centred
    early = _synthetic(motor, "zero", T=0.0, config=cfg)[1]
    late = _synthetic(motor, "zero", T=0.0, config=HealthConfig(start_centred=False))[1]
    assert [m for m, _ in early] == [motor] and [m for m, _ in late] == [motor], (early, late)
    assert early[0][1] <= cfg.window_s + cfg.confirm_s + 0.5, early
    assert late[0][1] >= cfg.window_s + cfg.baseline_s, late


@pytest.mark.integration
def test_detector_quiet_without_a_failure_and_skips_declared_motors():
    assert _synthetic(0, "zero", T=0.0, seconds=60.0)[1] == []
    det, named = _synthetic(5, "zero", T=8.0, declared=[5])
    assert named == [] and det.failed == {5}
    with pytest.raises(ValueError, match="do not exist"):
        ThrusterHealth(B, PERIOD, declared=[9])


def test_detector_input_checks():
    det = ThrusterHealth(B, PERIOD)
    with pytest.raises(ValueError):
        det.update(0.0, np.zeros(5), np.zeros(8))
    assert det.update(0.0, np.full(6, np.nan), np.zeros(8)) is None     # skipped, not raised
    with pytest.raises(ValueError):
        HealthConfig(window_s=0.0)
    with pytest.raises(ValueError):
        ThrusterHealth(B[:5], PERIOD)


def test_replan_allocator_keeps_declared_failures():
    cfg = THR.with_failed([2])
    a = replan_allocator(cfg, cfg.motor_directions, [5])
    assert a.cfg.failed == frozenset({2, 5})
    assert a.upper[1] == a.lower[1] == a.upper[4] == a.lower[4] == 0.0


# -- the emulator and its CLI ------------------------------------------------------------------
def test_fail_thruster_parsing_and_one_line_errors(capsys):
    assert parse_fail_thruster("5@20") == (5, 20.0, "zero")
    assert parse_fail_thruster("1@12.5:stuck") == (1, 12.5, "stuck")
    assert thruster_failures([(1, 9.0), "5@2"]) == ((5, 2.0, "zero"), (1, 9.0, "zero"))
    for bad in ["9@2", "5", "5@-1", "5@nan", "x@2", "5@2:melt"]:
        with pytest.raises(ConfigError):
            parse_fail_thruster(bad)
    with pytest.raises(ConfigError, match="named twice"):
        thruster_failures(["5@2", "5@3"])
    args = build_parser().parse_args(["--fail-thruster", "5@20", "--fail-thruster", "1@3:stuck"])
    assert args.fail_thruster == [(5, 20.0, "zero"), (1, 3.0, "stuck")]
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--fail-thruster", "5@2:melt"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mode 'melt'" in err[0]


PASSTHROUGH = {f"SERVO{n}_FUNCTION": 58 + n for n in range(1, 9)}


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["zero", "stuck"])
def test_emulator_fails_the_thruster_at_T(mode):
    with running_emulator(lockstep=True, params={"RC_OVERRIDE_TIME": -1},
                          fail_thruster=[(5, 1.0, mode)]) as emu:
        emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])

        def verticals(pwm):
            chans = [65535] * 8 + [1500] * 4 + [pwm] * 4 + [0, 0]
            emu.call(lambda e: e.sub.rc_override(255, chans, e.time))

        def at_pack(pwm):     # the thrust at the emulated pack's voltage (it sags by ~0.01 V a step)
            return pwm_to_wrench(pwm, emu.thrusters, curve=emu.battery.curve())

        verticals(1700)
        emu.advance(0.9)
        before = emu.snapshot()
        assert np.allclose(before.tau, at_pack([1500] * 4 + [1700] * 4), rtol=1e-3, atol=1e-9)
        emu.advance(0.2)
        verticals(1800)
        emu.advance(0.5)
        after = emu.snapshot()
        assert after.thruster_pwm[4] == 1800          # what it is sent, not what it does
        m5 = 1500 if mode == "zero" else 1700
        assert np.allclose(after.tau, at_pack([1500] * 4 + [m5] + [1800] * 3), rtol=1e-3, atol=1e-9)


# -- closed loop: the companion's controller on the truth plant --------------------------------
CTRL = at_rate(load_controller_config("controller.yaml", "realtime"), PERIOD)


def _fly(condition, motor=None, T=0.0, duration=60.0, replan=True):
    """The sine in ``condition``; motor ``motor`` gives no thrust from T on. Returns the run,
    the first (motor, t) named and the detector."""
    st = {"alloc": Allocator(THR), "named": None}
    det = ThrusterHealth(B, PERIOD)

    def actuator(t, r):
        f = st["alloc"].thrusts(r.tau)
        m = det.update(t, r.sigma_hat, f, r.tau)
        if m is not None:
            st["named"] = st["named"] or (m, t)
            if replan:
                st["alloc"] = replan_allocator(THR, THR.motor_directions, det.failed)
        if motor is not None and t >= T:
            f = f.copy()
            f[motor - 1] = 0.0
        return st["alloc"].B @ f

    res = simulate(load_vehicle(), CTRL, load_trajectory("sine"), load_condition(condition),
                   use_l1=True, duration=duration, actuator=actuator)
    return res, st["named"], det


@pytest.fixture(scope="module")
def clean_current():
    return _fly("current")


@pytest.mark.integration
@pytest.mark.parametrize("condition", ["none", "waves", "random"])
def test_closed_loop_clean_runs_name_no_thruster(condition):
    res, named, _ = _fly(condition)
    assert named is None and res.metrics["solver_failures"] == 0


@pytest.mark.integration
@pytest.mark.parametrize("motor", [5, 1])
def test_closed_loop_names_and_flies_around_a_dead_thruster(motor, clean_current):
    base, named_base, _ = clean_current
    assert named_base is None                       # the clean 60 s in the current
    T = 20.0
    res, named, det = _fly("current", motor, T)
    assert named is not None and named[0] == motor and 0 < named[1] - T <= 2.0, named
    assert det.failed == {motor}
    k = int(round(named[1] / PERIOD))
    after, eight = res.error[k:].mean(), base.error[k:].mean()
    assert after <= 2.0 * eight, (after, eight)
    assert res.metrics["solver_failures"] == 0
    if motor == 5:
        # without the re-plan the eight-thruster allocation keeps using the dead one: far worse
        res_no, _, _ = _fly("current", motor, T, replan=False)
        assert res_no.error[k:].mean() > 10 * eight


# -- lockstep: the companion flying rov-sitl, which fails the motor ----------------------------
GUIDED = 4


def _lockstep(motor=None, T=0.0, seconds=35.0):
    """Engage, fly the sine in the current; returns (times, errors, named, modes)."""
    fails = [(motor, T, "zero")] if motor else []
    with flight(emulator=dict(scenario="current", fail_thruster=fails)) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        comp = f.companion
        det = ThrusterHealth(comp.allocator.B, comp.cfg.period, declared=comp.thrusters.failed)
        named = []
        inner = comp.controller.step

        def step(t, x, disturbance=None):
            r = inner(t, x, disturbance)
            m = det.update(t, r.sigma_hat, comp.allocator.thrusts(r.tau), r.tau)
            if m is not None:
                named.append((m, f.emu.time))
                comp.allocator = replan_allocator(comp.thrusters, comp.setup.motor_directions,
                                                  det.failed)
            return r

        comp.controller.step = step
        n0 = len(f.reports)
        f.step(int(round(seconds / f.period)))
        reps = f.reports[n0:]
        err = np.array([np.linalg.norm(r.x[:3] - r.x_ref[:3]) for r in reps])
        return np.array(f.times[n0:]), err, named, {r.mode for r in reps}, comp


def test_a_vertical_motor_has_its_diagonal_twin_and_a_horizontal_one_none():
    from companion.thrust.health import diagonal_twin, left_out

    B = Allocator(load_thrusters()).B
    assert [diagonal_twin(B, m) for m in range(1, 9)] == [None, None, None, None, 8, 7, 6, 5]
    flipped = B.copy()
    flipped[:, 7] *= -1                        # the same line of thrust, counted the other way
    assert diagonal_twin(flipped, 5) == 8
    assert left_out(B, [5], twins_of=[5]) == {5, 8} and left_out(B, [5]) == {5}
    assert left_out(B, [1], twins_of=[1]) == {1} and left_out(B, [1, 7], twins_of=[1, 7]) == {1, 6, 7}


def test_the_diagonal_pair_left_gives_pure_heave_within_its_two_thrusters():
    """With 5 and 8 out, 6 and 7 at equal thrust give heave with no roll or pitch moment: the
    allocation reaches a pure heave command of up to twice one thruster's thrust, exactly."""
    from companion.thrust.health import left_out

    from companion.thrust.allocation import thrust_bounds

    th = load_thrusters()
    full = Allocator(th)
    pair_cfg = th.with_failed(sorted(left_out(full.B, [5], twins_of=[5])))
    pair = Allocator(pair_cfg)
    lo, hi = thrust_bounds(pair_cfg)
    for fz in (0.95 * 2 * lo[5], 0.95 * 2 * hi[5]):      # B's heave row is +1 per vertical thruster
        tau = np.array([0.0, 0.0, fz, 0.0, 0.0, 0.0])
        f = pair.thrusts(tau)
        assert f[4] == 0.0 and f[7] == 0.0
        assert np.allclose(pair.B @ f, tau, atol=1e-6)
        assert np.isclose(f[5], f[6])
    assert not np.allclose(pair.B @ pair.thrusts([0, 0, 2.1 * hi[5], 0, 0, 0]), [0, 0, 2.1 * hi[5], 0, 0, 0])


@pytest.fixture(scope="module")
def lockstep_eight():
    return _lockstep()


@pytest.mark.integration
@pytest.mark.parametrize("motor", [5, 1])
def test_lockstep_dead_thruster_named_and_flown_around(motor, lockstep_eight):
    t8, e8, named8, modes8, _ = lockstep_eight
    assert named8 == [] and modes8 == {Mode.ACTIVE}
    # emulator time; the mission starts ~1.2 s after boot: the sine at ~20 s, both thrusters
    # commanded (a thruster commanded ~0 N fails unseen, and harmlessly, until it is used)
    T = 21.0
    t, e, named, modes, comp = _lockstep(motor, T)
    assert [m for m, _ in named] == [motor] and 0 < named[0][1] - T <= 2.0, named
    assert modes == {Mode.ACTIVE}                              # no release
    assert comp.counters.solver_failures == 0
    assert comp.allocator.cfg.failed == frozenset({motor})     # named by the watch: its twin stays
    after, eight = e[t >= named[0][1]].mean(), e8[t8 >= named[0][1]].mean()
    assert after <= 2.0 * eight, (after, eight)


@pytest.mark.integration
@pytest.mark.parametrize("motor", [5, 1])
def test_the_service_names_a_dead_thruster_and_flies_on_the_others(motor, caplog):
    """Wired into the service: the emulator kills a thruster mid-sine in the current; the
    companion names it within 2 s (a log line), re-plans on the seven and keeps flying."""
    from companion.safety.supervisor import Mode
    from sitl.harness.lockstep import flight

    t_fail = 24.0
    with flight(emulator=dict(scenario="current", fail_thruster=[(motor, t_fail, "zero")],
                              params={"FS_PILOT_INPUT": 0}), trajectory="sine") as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(4)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 10.0)
        assert f.emu.time < t_fail - 10.0
        named = None
        while f.emu.time < t_fail + 8.0:
            rep = f.step()
            assert rep.mode is Mode.ACTIVE, f.companion.supervisor.release_cause
            if named is None and motor in f.companion.health.failed:
                named = f.emu.time
        assert named is not None and named - t_fail <= 2.0, named
        assert motor in f.companion.allocator.cfg.failed
        assert any(r.name == "companion.service" and f"thruster {motor} failed" in r.getMessage()
                   for r in caplog.records)


# -- a motor named dead: the estimates that took its thrust for a disturbance drop it ----------
class _Filter:
    ready = True

    def __init__(self):
        self.corrections = []

    def correct_actuation(self, phantom):
        self.corrections.append(np.array(phantom))


class _Health:
    """Names ``motor`` (loss gain 1.2, clipped to all of its thrust) at the 40th tick, as the
    engage check would (``by_check``) or as the watch does."""

    def __init__(self, motor=3, by_check=False):
        self.calls, self.failed, self.failures = 0, set(), []
        self.motor, self.by_check = motor, by_check

    def update(self, t, sigma, f_cmd, tau, response_s=0.0):
        self.calls += 1
        if self.calls < 40:
            return None
        self.failed.add(self.motor)
        self.failures.append(ThrusterFailure(self.motor, t, 0.9, 1.2, 5.0, by_check=self.by_check))
        return self.motor


def test_a_motor_named_dead_moves_its_commanded_thrust_out_of_the_filter_and_the_l1():
    """The filter was told every tick that motor 3 pushed (it never did), so its disturbance
    absorbed minus that thrust, through its response lag; at the naming both the filter's and
    the L1's estimate are corrected by exactly that (B column times the lagged thrust), once."""
    from types import SimpleNamespace
    from companion.control.l1 import L1Adaptive
    from companion.service.flight import Flight
    from companion.thrust.health import FILTER_RESPONSE_S
    from sitl.campaign.sim import _watch

    class _Ctrl:
        use_l1 = True

        def __init__(self):
            self.l1 = SimpleNamespace(corrections=[])
            self.l1.correct_actuation = lambda d: self.l1.corrections.append(np.array(d))
            self.failed = None

        def set_failed(self, motors):
            self.failed = motors

    kalman, ctrl = _Filter(), _Ctrl()
    fl: Flight = _watch(16.0, 20.0, ctrl, kalman)
    fl.health = _Health()
    k = -np.expm1(-PERIOD / FILTER_RESPONSE_S)
    lagged = None
    for i in range(40):
        f = np.full(8, 2.0)
        f[2] = 10.0 + 5.0 * np.sin(0.3 * i)          # motor 3's commanded thrust varies
        lagged = f.copy() if lagged is None else lagged + k * (f - lagged)
        r = SimpleNamespace(sigma_hat=np.zeros(6), f=f, tau=B @ f)
        fl._watch_thrusters(i * PERIOD, r, np.zeros(6))
    assert ctrl.failed == [3] and len(kalman.corrections) == 1
    want = B[:, 2] * lagged[2]
    np.testing.assert_allclose(kalman.corrections[0], want, rtol=1e-12)
    np.testing.assert_allclose(ctrl.l1.corrections[0], want, rtol=1e-12)
    # the L1 drops the phantom from its estimate; its low-pass follows at its bandwidth
    l1 = L1Adaptive(load_vehicle(), load_controller_config(preset="thrusters").l1, PERIOD,
                    np.full(6, 100.0))
    l1.sigma_hat, l1.tau_l1 = -want.copy(), want.copy()
    l1.correct_actuation(want)
    assert np.allclose(l1.sigma_hat, 0.0) and np.allclose(l1.tau_l1, want)
    l1.correct_actuation(np.full(6, np.nan))             # untrusted: ignored
    assert np.allclose(l1.sigma_hat, 0.0)
    tau, _ = l1.adopt(np.zeros(6))                       # no disturbance left: tau_L1 decays
    assert np.linalg.norm(tau) < np.linalg.norm(want)


def test_the_campaign_flies_on_when_a_vertical_motor_named_by_the_check_takes_its_twin_out():
    """The campaign's flight (sitl.campaign.sim._watch) has no vehicle link; a check naming of
    motor 5 leaves its diagonal twin 8 out of the plan and tells the pilot's GCS so: the line
    is kept by the campaign's link, not raised, and the controller re-plans without both."""
    from types import SimpleNamespace
    from companion.service.flight import Flight
    from sitl.campaign.sim import _watch

    class _Ctrl:
        use_l1 = False
        failed = None

        def set_failed(self, motors):
            self.failed = motors

    ctrl = _Ctrl()
    fl: Flight = _watch(16.0, 20.0, ctrl, _Filter())
    fl.health = _Health(motor=5, by_check=True)
    for i in range(40):
        f = np.full(8, 2.0)
        fl._watch_thrusters(i * PERIOD, SimpleNamespace(sigma_hat=np.zeros(6), f=f, tau=B @ f),
                            np.zeros(6))
    assert ctrl.failed == [5, 8]
    assert set(fl.allocator.cfg.failed) == {5, 8}
    assert [text for _, text in fl.session.link.lines] == ["thruster 8 out too: 5's twin"]


def test_the_watch_window_holds_the_last_rows_oldest_first_as_a_deque_would():
    """The watch's ring (companion.thrust.health._Rows) against a deque of the same length,
    over appends past its capacity many times and a clear in the middle: the same rows, in
    the same order, as one contiguous array."""
    from collections import deque
    from companion.thrust.health import _Rows

    rng = np.random.default_rng(3)
    ring, ref = _Rows(7, 3), deque(maxlen=7)
    for k in range(60):
        if k == 25:
            ring.clear()
            ref.clear()
        row = rng.normal(size=3)
        ring.append(row)
        ref.append(row)
        v = ring.view()
        assert len(ring) == len(ref) and v.shape == (len(ref), 3)
        assert np.array_equal(v, np.array(ref)) and v.flags["C_CONTIGUOUS"]
