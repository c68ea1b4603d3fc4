"""The thrust-level NMPC preset (issue 15 item 1): the NMPC plans the eight thrusts."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

import companion.control.controller as control_mod
import companion.control.nmpc as nmpc_mod
from companion.thrust.allocation import Allocator, thrusts_to_pwm
from companion.config import ConfigError, config_dir
from companion.control.controller import TrackingController, load_controller_config
from companion.model import load_vehicle, rk4
from companion.mission.reference import load_trajectory
from companion.thrust.thrusters import load_thrusters
from sitl.world.closed_loop import simulate
from sitl.world.disturbances import load_condition


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "rov-cache"))


@pytest.fixture(scope="module")
def cfg():
    return load_controller_config(preset="thrusters")


def _fly(ctrl, cfg, x0, seconds, on_tick=None):
    """Run the controller on its own model (RK4 at the tick); yields (k, result) per tick."""
    F = rk4(ctrl.vehicle, cfg.control_dt)
    x = x0.copy()
    out = []
    for k in range(int(round(seconds / cfg.control_dt))):
        if on_tick is not None:
            on_tick(k, ctrl)
        r = ctrl.step(k * cfg.control_dt, x)
        out.append(r)
        x = np.array(F(x, r.tau, np.zeros(3))).ravel()
    return out


def _far_start(dx=2.0):
    """2 m further off than the sine's own start in x, y and z: the plan saturates. (From 4 m,
    or with a yaw offset, the cold start's SQP fails for realtime and thrusters alike.)"""
    tr = load_trajectory("sine")
    return tr, np.concatenate([tr.eta0 + np.array([dx, -dx, dx, 0, 0, 0]), np.zeros(6)])


def test_preset_is_realtime_on_thrusts(cfg):
    rt = load_controller_config(preset="realtime")
    assert cfg.nmpc.inputs == "thrusts" and rt.nmpc.inputs == "wrench"
    for f in ("solver", "sqp_iterations", "N", "dt", "Q1", "Q2", "input_cost", "terminal"):
        assert getattr(cfg.nmpc, f) == getattr(rt.nmpc, f)
    assert cfg.l1 == rt.l1 and cfg.nmpc.thrust_rate_max is not None


@pytest.mark.integration
def test_tracks_sine_in_current_at_least_as_well_as_realtime(cfg):
    """Closed loop (sitl.world.closed_loop), L1 on, 12 s of the sine in the current: the thrust-level
    preset's mean error is within 1 % of realtime's or better (measured: +0.01 % at 20 s;
    the margin covers the start transient, where the two reach different wrenches)."""
    veh, tr, cond = load_vehicle(), load_trajectory("sine"), load_condition("current")
    errs = {}
    for name, c in (("thrusters", cfg), ("realtime", load_controller_config(preset="realtime"))):
        r = simulate(veh, c, tr, cond, use_l1=True, duration=12.0)
        assert r.metrics["solver_failures"] == 0
        errs[name] = r.metrics["mean_error_m"]
    assert errs["thrusters"] <= 1.01 * errs["realtime"], errs


@pytest.mark.integration
def test_thrusts_within_asymmetric_bounds_at_the_voltage_and_tau_is_B_f(vehicle, cfg):
    th = dataclasses.replace(load_thrusters(), voltage=12.0)
    alloc = Allocator(th)
    assert alloc.upper.max() != -alloc.lower.min()          # asymmetric
    tr, x0 = _far_start()
    ctrl = TrackingController(vehicle, cfg, tr, use_l1=True, thrusters=th)
    lo, hi = ctrl.nmpc.input_bounds
    assert np.array_equal(lo, alloc.lower) and np.array_equal(hi, alloc.upper)
    res = _fly(ctrl, cfg, x0, 3.0)
    F = np.array([r.f for r in res])
    assert all(r.ok for r in res)
    assert np.all(F >= alloc.lower - 1e-9) and np.all(F <= alloc.upper + 1e-9)
    assert np.any(np.isclose(F, alloc.upper) | np.isclose(F, alloc.lower))   # saturated
    for r in res:
        assert np.allclose(r.tau, alloc.B @ r.f, atol=1e-9)
    # the wrench goes beyond the wrench presets' box where the thrusters can (surge 4 x 45 deg)
    assert np.abs(np.array([r.tau for r in res])[:, :3]).max() > 50.0


@pytest.mark.integration
def test_set_voltage_rebounds_without_recompiling(vehicle, cfg, monkeypatch):
    tr, x0 = _far_start()
    ctrl = TrackingController(vehicle, cfg, tr, use_l1=True)
    assert ctrl.thrusters.voltage == pytest.approx(16.0)
    calls = []
    for mod in (nmpc_mod, control_mod):
        monkeypatch.setattr(mod, "compiled", lambda fn, **kw: calls.append(fn.name()))
    data_fn = ctrl.nmpc.backend.direct      # the compiled QP (shift, data, HPIPM) in use
    assert data_fn is not None
    hi16 = ctrl.nmpc.input_bounds[1].copy()

    def drop(k, c):
        if k == 40:
            assert c.set_voltage(12.0) == 12.0
    res = _fly(ctrl, cfg, x0, 2.0, drop)
    assert calls == [] and ctrl.nmpc.backend.direct is data_fn
    lo12, hi12 = ctrl.nmpc.input_bounds
    assert np.all(hi12 < hi16)
    F = np.array([r.f for r in res[40:]])
    assert np.all(F <= hi12 + 1e-9) and np.all(F >= lo12 - 1e-9)
    assert np.any(np.isclose(F, hi12)) and np.array([r.f for r in res[:40]]).max() > hi12.max()
    # untrusted voltages: ignored or clamped to the published curve range
    assert ctrl.set_voltage(float("nan")) is None and ctrl.thrusters.voltage == 12.0
    assert ctrl.set_voltage(1000.0) == pytest.approx(ctrl.thrusters.voltage)
    assert ctrl.thrusters.voltage < 1000.0


@pytest.mark.integration
@pytest.mark.parametrize("motor", [5, 1])
def test_set_failed_zeroes_that_thruster(vehicle, cfg, motor):
    tr, x0 = _far_start(1.0)
    ctrl = TrackingController(vehicle, cfg, tr, use_l1=True)

    def fail(k, c):
        if k == 20:
            assert c.set_failed([motor])
    res = _fly(ctrl, cfg, x0, 2.0, fail)
    before = np.array([r.f[motor - 1] for r in res[:20]])
    assert np.abs(before).max() > 0.1                      # it was working
    assert all(r.f[motor - 1] == 0.0 for r in res[20:])
    assert all(r.ok for r in res[20:])
    assert ctrl.nmpc.input_bounds[0][motor - 1] == ctrl.nmpc.input_bounds[1][motor - 1] == 0.0
    pwm, _ = thrusts_to_pwm(res[-1].f, ctrl.thrusters)
    assert pwm[motor - 1] == 1500
    assert ctrl.set_failed([]) and ctrl.thrusters.failed == frozenset()


def test_set_thrusters_takes_mot_directions(vehicle, cfg):
    tr, _ = _far_start()
    ctrl = TrackingController(vehicle, cfg, tr, use_l1=True)
    flipped = ctrl.thrusters.with_directions([1, -1, 1, 1, 1, 1, 1, 1])
    assert ctrl.set_thrusters(flipped)
    lo, hi = ctrl.nmpc.input_bounds
    a = Allocator(flipped)
    assert np.array_equal(lo, a.lower) and np.array_equal(hi, a.upper)
    assert lo[1] == -a.curve.max_forward and hi[1] == a.curve.max_reverse   # mirrored
    with pytest.raises(ValueError):
        ctrl.set_thrusters(_moved(flipped))


def _moved(th):
    """The same config with motor 1 placed elsewhere (a different B)."""
    from companion.thrust.thrusters import Thruster
    t0 = th.thrusters[0]
    return dataclasses.replace(th, thrusters=(Thruster(1, t0.position + 0.05, t0.direction),)
                               + th.thrusters[1:])


@pytest.mark.integration
def test_thrust_rate_bound_holds(vehicle, cfg):
    # the cold start runs all of its SQP iterations whatever the machine's load: within the
    # preset's 20 ms budget how many fit decides whether this far start's later QPs fail
    cfg = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_cpu_time=10.0))
    slow = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, thrust_rate_max=100.0))
    step = 100.0 * slow.nmpc.dt                           # 5 N per NMPC interval
    tr, x0 = _far_start()
    ctrl = TrackingController(vehicle, slow, tr, use_l1=False)
    res = _fly(ctrl, slow, x0, 2.0)
    fb = np.array([r.f for r in res if r.solved])
    d = np.abs(np.diff(np.vstack([np.zeros(8), fb]), axis=0))
    assert d.max() <= step + 1e-6
    assert d.max() > 0.99 * step                          # active: it would move faster
    # unbounded, the same start moves the thrusts faster
    ctrl2 = TrackingController(vehicle, cfg, tr, use_l1=False)
    fb2 = np.array([r.f for r in _fly(ctrl2, cfg, x0, 0.2) if r.solved])
    assert np.abs(np.diff(np.vstack([np.zeros(8), fb2]), axis=0)).max() > 2 * step


def test_pwm_straight_from_thrusts_matches_the_allocation_path():
    th = load_thrusters().with_directions([1, -1, 1, -1, 1, 1, -1, 1])
    alloc = Allocator(th)
    rng = np.random.default_rng(3)
    for _ in range(50):
        f = rng.uniform(alloc.lower, alloc.upper)
        pwm, delivered = thrusts_to_pwm(f, th)
        assert pwm.dtype.kind == "i" and np.all((pwm >= 1100) & (pwm <= 1900))
        assert np.array_equal(pwm, alloc.pwm(f))
        assert np.array_equal(pwm, alloc.thrusts_to_pwm(f)[0])
        assert np.allclose(delivered, alloc.delivered(pwm))
    assert np.array_equal(thrusts_to_pwm(np.zeros(8), th)[0], [1500] * 8)
    with pytest.raises(ValueError):
        thrusts_to_pwm([np.nan] * 8, th)


def test_rate_bound_only_for_thrusts(tmp_path):
    data = yaml.safe_load((config_dir() / "controller.yaml").read_text())
    data["realtime"]["nmpc"]["thrust_rate_max"] = 100
    p = Path(tmp_path) / "controller.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="realtime.nmpc.thrust_rate_max"):
        load_controller_config(p, preset="realtime")


def test_when_the_plan_and_the_l1_do_not_both_fit_the_plan_is_kept_and_the_l1_scaled(vehicle, cfg):
    """Per tick f = f_b + P tau_L1 when it fits; when it does not, the NMPC's thrusts stay as
    planned and the L1's share is scaled, in its own direction, into the slack they leave: the
    thruster that binds ends at its bound, none goes past one, and tau = B f."""
    ctrl = TrackingController(vehicle, cfg, load_trajectory("sine"), use_l1=True)
    alloc = ctrl.allocator
    x = np.zeros(12)
    f_b = 0.5 * (alloc.lower + alloc.upper) + 0.3 * (alloc.upper - alloc.lower) * np.sin(np.arange(8))
    f_b[1] = alloc.upper[1] - 1.0                          # 1 N of slack left on thruster 2
    ctrl.f_b, ctrl.tau_b = f_b.copy(), alloc.B @ f_b
    small = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    g = alloc.pseudo_inverse @ small
    r = ctrl._thrust_tick(x, small, -small, 0.0, True, True)
    np.testing.assert_allclose(r.f, f_b + g, atol=1e-12)     # fits: the sum as it is
    g2 = alloc.pseudo_inverse @ alloc.B[:, 1]
    big = alloc.B[:, 1] * 40.0 / max(g2[1], 1e-9)          # pushes thruster 2 far past its bound
    g = alloc.pseudo_inverse @ big
    assert (f_b + g)[1] > alloc.upper[1] + 10.0
    r = ctrl._thrust_tick(x, big, -big, 0.0, True, True)
    d = r.f - f_b
    k = float(d @ g / (g @ g))
    np.testing.assert_allclose(d, k * g, atol=1e-9)           # the L1's direction, scaled
    assert 0.0 < k < 1.0
    assert np.all(r.f >= alloc.lower - 1e-9) and np.all(r.f <= alloc.upper + 1e-9)
    assert np.isclose(r.f, alloc.upper).any() or np.isclose(r.f, alloc.lower).any()
    np.testing.assert_allclose(r.tau, alloc.B @ r.f, atol=1e-9)


@pytest.mark.integration
def test_the_cold_start_from_far_off_the_path_solves_with_a_stiffer_position_weight(vehicle, cfg):
    """The cold start's SQP takes damped steps (companion.control.nmpc._COLD_DAMPING): from 4.4 m
    off the path with the position weight at 30, full Gauss-Newton steps swung the thrusts
    between their bounds from one QP to the next and a QP failed within 10 iterations (HPIPM
    status 2), so the controller had no plan at all; with half steps every tick of the first
    0.3 s has one, within the thrust bounds, and the vehicle heads for the path."""
    stiff = dataclasses.replace(cfg, nmpc=dataclasses.replace(
        cfg.nmpc, Q1=(30.0, 30.0, 30.0) + tuple(cfg.nmpc.Q1[3:]), max_cpu_time=10.0))
    tr, x0 = _far_start()
    ctrl = TrackingController(vehicle, stiff, tr, use_l1=False)
    res = _fly(ctrl, stiff, x0, 0.3)
    assert all(r.ok for r in res), [r.status for r in res if not r.ok][:3]
    lo, hi = ctrl.nmpc.input_bounds
    F = np.array([r.f for r in res])
    assert np.all(F >= lo[0] - 1e-6) and np.all(F <= hi[0] + 1e-6)
    # the first wrench pushes towards the path's start (the reference at t = 0 is behind x0)
    towards = tr.position(0.0) - x0[:3]
    assert float(np.dot(res[0].tau[:3], towards)) > 0.0
