"""The fast NMPC path: real-time iteration, compiled code cache, fallback, bench."""

import dataclasses
import json
import logging

import numpy as np
import pytest

import companion.codegen as codegen_mod
from companion.control.controller import TrackingController, load_controller_config
from companion.model import load_vehicle
from companion.codegen import compiled
from companion.control.nmpc import OCP, RtiBackend
from companion.mission.reference import load_trajectory
from sitl.world.closed_loop import simulate
from sitl.world.disturbances import load_condition


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "rov-cache"))


def test_realtime_preset_is_tracking_with_rti():
    rt, tr = load_controller_config(preset="realtime"), load_controller_config(preset="tracking")
    assert rt.nmpc.solver == "rti" and rt.nmpc.sqp_iterations == 1
    for f in ("N", "dt", "Q1", "Q2", "input_cost", "tau_max", "terminal"):
        assert getattr(rt.nmpc, f) == getattr(tr.nmpc, f)


@pytest.mark.integration
def test_rti_tracks_like_the_full_solve():
    base = load_controller_config(preset="tracking")
    veh, tr, cond = load_vehicle(), load_trajectory("sine"), load_condition("current")
    errs = {}
    for solver in ("ipopt", "rti"):
        cfg = dataclasses.replace(base, nmpc=dataclasses.replace(base.nmpc, solver=solver))
        r = simulate(veh, cfg, tr, cond, use_l1=True, duration=8.0)
        assert r.metrics["solver_failures"] == 0
        assert np.max(np.abs(r.tau)) <= 50.0 + 1e-9
        errs[solver] = r.metrics["mean_error_m"]
    assert errs["rti"] == pytest.approx(errs["ipopt"], rel=0.02)


@pytest.mark.integration
def test_compiled_code_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path))
    cfg = load_controller_config(preset="realtime").nmpc
    veh = load_vehicle()
    b1 = RtiBackend(OCP(veh, cfg))
    assert b1.build_info["compiled"] and not b1.build_info["cached"]
    assert b1.build_info["compile_s"] < 60.0
    b2 = RtiBackend(OCP(veh, cfg))
    assert b2.build_info["cached"] and b2.build_info["path"] == b1.build_info["path"]
    # a different config is a different key
    other = dataclasses.replace(cfg, Q1=(10.0,) * 6)
    b3 = RtiBackend(OCP(veh, other))
    assert b3.build_info["path"] != b1.build_info["path"]


def test_no_compiler_falls_back_with_one_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("ROV_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    monkeypatch.setattr(codegen_mod, "_warned_no_compiler", False)
    import casadi as ca
    x = ca.SX.sym("x")
    f = ca.Function("probe_fn", [x], [x * 2])
    with caplog.at_level(logging.WARNING):
        g1, info1 = compiled(f)
        g2, info2 = compiled(f)
    assert not info1["compiled"] and not info2["compiled"]
    assert float(g1(3.0)) == 6.0
    assert sum("no C compiler" in r.message for r in caplog.records) == 1


@pytest.mark.integration
def test_failed_qp_is_not_applied_and_falls_back(vehicle):
    cfg = load_controller_config(preset="realtime")
    tr = load_trajectory("sine")
    ctrl = TrackingController(vehicle, cfg, tr, use_l1=False)
    x = np.concatenate([tr.eta0, np.zeros(6)])
    first = ctrl.step(0.0, x)
    assert first.ok and first.solved
    plan_tau = ctrl.nmpc.fallback(cfg.nmpc.dt)
    # roll far outside the state bounds [-1.4, 1.4]: no input reaches them at the next node
    bad = x.copy()
    bad[3] = 3.0
    for k in range(1, cfg.nmpc_every):
        ctrl.step(k * cfg.control_dt, x)
    r = ctrl.step(cfg.nmpc.dt, bad)
    assert r.solved and not r.ok and r.status.startswith("QP failed")
    assert np.allclose(r.tau_b, plan_tau)          # the shifted previous plan
    assert np.all(np.isfinite(r.tau)) and np.max(np.abs(r.tau)) <= 50.0


@pytest.mark.integration
def test_solver_bench_writes_json(tmp_path):
    from sitl.bench.cli import main
    out = tmp_path / "solver.json"
    rc = main(["solver", "--duration", "1.0", "--no-dompc", "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    names = [s["name"] for s in rep["setups"]]
    assert {"ipopt", "fast", "step", "thrusters_step"} <= set(names)
    for s in rep["setups"]:
        assert list(s) == ["name", "N", "dt", "median_ms", "p99_ms", "max_ms", "mean_error_m",
                           "fallbacks"]
    assert 0 < rep["peak_rss_mb"] < 1000


def test_fastcall_matches_an_ordinary_call_on_every_call():
    """FastCall (Function.buffer) on HPIPM: each evaluation sees the current inputs and writes
    fresh outputs (CasADi 3.8.2's conic consumes its result pointers: they are re-bound)."""
    import casadi as ca
    from companion.codegen import FastCall
    H = ca.diag(ca.DM([2.0, 4.0]))
    A = ca.DM([[1.0, -1.0]])     # one stage: x_1 = u_0 (nx = [0, 1], nu = [1, 0])
    qp = ca.conic("probe_qp", "hpipm", {"h": H.sparsity(), "a": A.sparsity()}, {
        "N": 1, "nx": [0, 1], "nu": [1, 0], "ng": [0, 0], "error_on_fail": False,
        "print_time": False, "hpipm": {"mode": "speed_abs"}})
    fc = FastCall(qp)
    names = qp.name_in()
    fc.args[names.index("h")][:] = np.array(H.nonzeros())
    fc.args[names.index("a")][:] = np.array(A.nonzeros())
    for g, ub in (([-2.0, -4.0], 5.0), ([4.0, 0.0], 0.5), ([-20.0, 0.0], 0.5)):
        fc.args[names.index("g")][:] = g
        fc.args[names.index("lbx")][:] = -ub
        fc.args[names.index("ubx")][:] = ub
        fc()
        want = qp(h=H, g=g, a=A, lba=0, uba=0, lbx=-ub, ubx=ub)
        assert fc.stats()["success"]
        np.testing.assert_allclose(fc.res[0], np.array(want["x"]).ravel(), atol=1e-7)


def test_fastcall_binds_a_compiled_functions_results_once_and_they_follow_every_call():
    """Any function but a conic keeps its result pointers: FastCall binds them once (a
    set_res per output per call cost a few microseconds in every filter and controller call),
    and each call still writes fresh outputs, into arrays bound later too."""
    import casadi as ca
    from companion.codegen import FastCall, compiled
    x = ca.SX.sym("x", 3)
    fn, _ = compiled(ca.Function("fastcall_bind_probe", [x], [2 * x, ca.sum1(x)]))
    fc = FastCall(fn)
    assert not fc._rebind
    for v in ([1.0, 2.0, 3.0], [4.0, -5.0, 6.0], [0.5, 0.0, -1.0]):
        fc.args[0][:] = v
        fc()
        np.testing.assert_array_equal(fc.res[0], 2 * np.array(v))
        assert fc.res[1][0] == sum(v)
    later = np.zeros(1)
    fc.bind_res(1, later)
    fc.args[0][:] = [7.0, 8.0, 9.0]
    fc()
    assert later[0] == 24.0 and fc.res[0][2] == 18.0
