"""The compiled tick (issue 26): reference + feed-forward compiled, shift + QP data + HPIPM in C.

Each test flies two controllers in lockstep on the same state (the reference controller's
wrench drives an RK4 model of the vehicle): the fast path and the reference path (Python
reference and CasADi's HPIPM conic, :meth:`TrackingController.use_reference_path`). The cold
start gets a generous time budget so that both run the same number of SQP iterations (with the
preset's 20 ms, how many fit depends on the machine's load).
"""

import dataclasses

import numpy as np
import pytest

from companion.control.controller import TrackingController, load_controller_config
from companion.control.rti_direct import DirectRti
from companion.mission.reference import load_trajectory
from companion.model import load_vehicle, rk4

pytestmark = pytest.mark.skipif(not DirectRti.available(),
                                reason="no HPIPM headers or library in the CasADi wheel")


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "rov-cache"))


def _config(preset):
    cfg = load_controller_config(preset=preset)
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_cpu_time=10.0))


def _lockstep(preset, duration, traj=None, x0=None, each=None):
    cfg = _config(preset)
    veh = load_vehicle()
    traj = traj or load_trajectory("sine")
    fast = TrackingController(veh, cfg, traj, use_l1=True)
    ref = TrackingController(veh, cfg, traj, use_l1=True)
    ref.use_reference_path()
    assert fast.nmpc.backend.direct is not None and ref.nmpc.backend.direct is None
    F = rk4(veh, cfg.control_dt)
    x = np.concatenate([traj.eta0, np.zeros(6)]) if x0 is None else np.asarray(x0, float)
    fast.reset(x)
    ref.reset(x)
    worst = {"tau": 0.0, "f": 0.0, "compiled_ticks": 0}
    for k in range(int(round(duration / cfg.control_dt))):
        t = k * cfg.control_dt
        if each is not None:
            each(k, fast, ref)
        a, b = ref.step(t, x), fast.step(t, x)
        assert (a.ok, a.status, a.solved) == (b.ok, b.status, b.solved), t
        worst["tau"] = max(worst["tau"], float(np.max(np.abs(a.tau - b.tau))))
        if a.f is not None:
            worst["f"] = max(worst["f"], float(np.max(np.abs(a.f - b.f))))
        worst["compiled_ticks"] += int(b.solved and fast.compiled_ms > 0)
        x = np.array(F(x, a.tau, np.zeros(3))).ravel()
    assert fast.reanchored == ref.reanchored
    return worst, fast


@pytest.mark.integration
@pytest.mark.parametrize("preset", ["realtime", "thrusters"])
def test_the_compiled_tick_gives_the_same_wrench_and_thrusts_as_the_python_path(preset):
    worst, _ = _lockstep(preset, 3.0)
    assert worst["compiled_ticks"] >= 59
    assert worst["tau"] <= 1e-6 and worst["f"] <= 1e-6


@pytest.mark.integration
def test_the_services_approach_and_hold_are_compiled_too_with_the_same_wrench():
    """What the service flies: an Approach from an engage pose off the path (0.4 m, 1 rad) into
    the mission, held after 0.5 s (HoldAfter); the compiled reference evaluates it (no Python
    reference), through the approach's end at 3.75 s and the hold's at 4.25 s."""
    from companion.mission.reference import Approach, HoldAfter
    inner = HoldAfter(load_trajectory("sine"), 0.5)
    p1 = inner.position(0.0)
    traj = Approach.from_pose(inner, p1 + np.array([0.4, 0.0, 0.0]), 1.0, 0.2, 0.5)
    assert traj.t_approach == pytest.approx(3.75)
    worst, fast = _lockstep("thrusters", 5.0, traj=traj)
    assert fast._ref_fast is not None and fast._ref_fast.approach is traj
    assert worst["compiled_ticks"] >= 99
    assert worst["tau"] <= 1e-6 and worst["f"] <= 1e-6


@pytest.mark.integration
def test_a_failed_thruster_reaches_the_compiled_feedforward():
    def fail_at_half_second(k, fast, ref):
        if k == 100:
            for c in (fast, ref):
                c.set_failed([3])

    worst, fast = _lockstep("thrusters", 1.0, each=fail_at_half_second)
    assert 3 in fast.thrusters.failed
    assert worst["tau"] <= 1e-6 and worst["f"] <= 1e-6


@pytest.mark.integration
def test_a_heading_across_180_degrees_is_re_anchored_as_in_python():
    traj = load_trajectory("sine").placed(np.zeros(3), yaw=3.0)
    x0 = np.concatenate([traj.eta0, np.zeros(6)])
    x0[5] = -3.0          # the measured yaw on the wrapped branch, 0.28 rad from the reference

    def lose_a_turn(k, fast, ref):   # as if the last heading had been a whole turn off
        if k == 40:
            for c in (fast, ref):
                c._psi_prev += 2 * np.pi

    worst, fast = _lockstep("realtime", 0.5, traj=traj, x0=x0, each=lose_a_turn)
    assert fast.reanchored == 1
    assert worst["tau"] <= 1e-6


def test_a_fractional_shift_takes_the_python_guess_into_the_same_c_call():
    cfg = _config("realtime")
    veh, traj = load_vehicle(), load_trajectory("sine")
    c = TrackingController(veh, cfg, traj, use_l1=False)
    x = np.concatenate([traj.eta0, np.zeros(6)])
    x_ref, tau_ref = c.reference(0.0, float(x[5]))
    n = c.nmpc
    assert n.solve(0.0, x, x_ref, tau_ref).ok
    x_ref, tau_ref = c.reference(0.0125, float(x[5]))
    r = n.solve(0.0125, x, x_ref, tau_ref)       # a quarter interval: not a whole shift
    assert r.ok and n.backend.compiled_ms > 0
    ref = TrackingController(veh, cfg, traj, use_l1=False)
    ref.use_reference_path()
    m = ref.nmpc
    m.solve(0.0, x, *ref.reference(0.0, float(x[5])))
    q = m.solve(0.0125, x, *ref.reference(0.0125, float(x[5])))
    assert np.max(np.abs(r.tau - q.tau)) <= 1e-9


@pytest.mark.integration
def test_the_ahead_of_time_build_leaves_nothing_for_the_controller_to_compile(tmp_path,
                                                                             monkeypatch):
    import types

    import companion.codegen as codegen
    from companion.control.controller import build_controller_code

    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path / "empty-cache"))
    cfg = types.SimpleNamespace(vehicle="vehicle/bluerov2_heavy.yaml",
                                controller_file="controller.yaml", controller_preset="thrusters")
    assert build_controller_code(cfg)["compiled"]

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled after the ahead-of-time build")

    monkeypatch.setattr(codegen, "_run_compiler", no_compiler)
    c = TrackingController(load_vehicle(), load_controller_config(preset="thrusters"),
                           load_trajectory("sine"), use_l1=True)
    assert c.nmpc.backend.direct is not None and c._prep is not None


def _thrusters_after(solves):
    """A thrusters controller (thrust-rate bound on) after ``solves`` NMPC solves on the sine,
    and the time of its next solve (a whole interval after the stored plan)."""
    cfg = _config("thrusters")
    veh, traj = load_vehicle(), load_trajectory("sine")
    c = TrackingController(veh, cfg, traj, use_l1=False)
    F = rk4(veh, cfg.control_dt)
    x = np.concatenate([traj.eta0, np.zeros(6)])
    ticks = solves * cfg.nmpc_every
    for k in range(ticks):
        r = c.step(k * cfg.control_dt, x)
        x = np.array(F(x, r.tau, np.zeros(3))).ravel()
    t = ticks * cfg.control_dt
    assert c.nmpc._rate is not None and c.nmpc._plan_shift(t) == 1.0
    return c, x, t


def test_a_tick_off_the_grid_is_shifted_in_c_as_python_interpolates_it():
    """Real-time ticks start a little late and the look-ahead follows the round trip, so the
    service's solves are never exactly on the NMPC grid. The C call then interpolates the
    stored plan as NMPC._shifted does: the same QP solution, bit for bit, as the guess formed
    in Python and handed to the same call; on the grid it is the whole-interval shift."""
    c, x, t = _thrusters_after(5)
    n, d = c.nmpc, c.nmpc.backend.direct
    dt = c.config.nmpc.dt
    assert n._plan_shift(t) == 1.0 and n._plan_shift(t - 2 * dt) is None
    stored = n._w.copy()
    for late in (0.003, 0.4 * dt, 0.6 * dt, 1.5 * dt):
        k = n._plan_shift(t + late)
        assert k is not None and abs(k - (1 + late / dt)) < 1e-9
        d.p[:] = 0.0
        d.p[:12] = x
        d.wprev[:] = stored
        assert d(k, False) == 0
        in_c = d.wout.copy()
        X, U = n._shifted(t + late)
        X[0] = x
        d.wprev[:] = n.ocp.join(X, U)
        assert d(-1, False) == 0
        assert np.array_equal(d.wout, in_c), late
        assert not np.array_equal(in_c[:12 * 21], stored[:12 * 21])


def test_the_rate_bound_formed_in_c_is_the_python_rule():
    c, x, t = _thrusters_after(5)
    n, d = c.nmpc, c.nmpc.backend.direct
    rng = np.random.default_rng(3)
    for _ in range(5):
        u_prev = rng.uniform(n._u_lo * 1.2, n._u_hi * 1.2)   # some beyond the bounds
        d.p[-n.nu:] = u_prev
        d.wprev[:] = n._w
        assert d(1, True) == 0
        lo = np.minimum(np.maximum(n._u_lo, u_prev - n._reach_dt), n._u_hi)
        hi = np.maximum(np.minimum(n._u_hi, u_prev + n._reach_dt), n._u_lo)
        assert np.array_equal(d.stage_lo.reshape(lo.shape), lo)
        assert np.array_equal(d.stage_hi.reshape(hi.shape), hi)
        u = d.wout[12 * (n.ocp.N + 1): 12 * (n.ocp.N + 1) + n.nu]
        assert np.all(u >= lo[0] - n._tol) and np.all(u <= hi[0] + n._tol)
        assert np.array_equal(d.u0, np.minimum(np.maximum(u, lo[0]), hi[0]))
        assert d.info[4] == 1.0 and d.info[5] == 1.0


def test_a_non_finite_parameter_is_refused_in_c_without_a_solve():
    c, x, t = _thrusters_after(3)
    n, d = c.nmpc, c.nmpc.backend.direct
    w_before = n._w.copy()
    p = d.p.copy()
    p[40] = np.nan
    r = n.solve_params(t, p)
    assert (r.ok, r.status) == (False, "non-finite input") and d.info[0] == -2
    assert np.array_equal(n._w, w_before)          # the stored plan is kept for the next tick


def test_a_first_input_the_c_check_finds_outside_its_bounds_is_not_ok():
    c, x, t = _thrusters_after(3)
    n, d = c.nmpc, c.nmpc.backend.direct
    p = d.p.copy()
    tau_prev = n.tau_prev.copy()
    d.tol[:] = -1e3        # no input can lie 1000 N inside its bounds
    r = n.solve_params(t, p)
    assert not r.ok and d.info[5] == 0.0 and np.array_equal(n.tau_prev, tau_prev)
    n._set_tol()           # the NMPC's own tolerance back into the C call
    assert n.solve_params(t, p).ok
