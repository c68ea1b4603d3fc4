"""The campaign's actuators, thruster watch, feasibility and report (sitl/campaign)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.model import inverse_dynamics
from companion.safety.causes import Cause
from companion.safety.supervisor import Inputs, Supervisor
from sitl.campaign.spec import MODEL_PARAMETERS, RELEASE_REASONS, load_campaign, run_spec

IDEAL = dict(failed_thruster=0, sensors="ideal", estimator="none", delay_s=0.0, model_error=0.0,
             model_factors=(1.0,) * len(MODEL_PARAMETERS), current_speed_m_s=0.0,
             heading_deg=math.nan)


def _spec(index: int = 0, **kw):
    return dataclasses.replace(run_spec(load_campaign("campaigns/quick.yaml"), index),
                               **{**IDEAL, **kw})


def _fly_with_wrench(monkeypatch, tau, **kw):
    """fly() with a controller that always asks for ``tau``: (row, [(pwm, allocator failed)],
    [wrench the plant got])."""
    import sitl.campaign.sim as sim
    from companion.control.controller import ControlResult

    tau = np.asarray(tau, dtype=float)
    z = np.zeros(6)
    monkeypatch.setattr(sim.TrackingController, "step",
                        lambda self, t, x, disturbance=None: ControlResult(tau.copy(), tau.copy(), z, z, True, "ok", 0.0))
    sent, got = [], []
    real_pwm = sim.Allocator.wrench_to_pwm

    def wrench_to_pwm(self, w):
        out = real_pwm(self, w)
        sent.append((out[0].copy(), set(self.cfg.failed)))
        return out

    class Spy(sim.Plant):
        def advance(self, w, duration):
            got.append(np.array(w, dtype=float))
            return super().advance(w, duration)

    monkeypatch.setattr(sim.Allocator, "wrench_to_pwm", wrench_to_pwm)
    monkeypatch.setattr(sim, "Plant", Spy)
    row = sim.fly(_spec(**{"duration_s": 0.2, "transient_s": 0.0, **kw}))
    return row, sent, got


def test_a_dead_motor_gives_no_thrust_at_the_plant(monkeypatch) -> None:
    """Heave asked of all four verticals; motor 5 dead: the plant gets B f with f the T200
    thrusts of the pulses sent and f_5 = 0, although motor 5 was sent a pulse."""
    from sitl.campaign.sim import thrusters

    row, sent, got = _fly_with_wrench(monkeypatch, [0, 0, 40.0, 0, 0, 0], failed_thruster=5)
    cfg = thrusters(row["battery_v"])
    assert len(sent) == len(got) > 0
    for (pwm, _), w in zip(sent, got):
        f = cfg.curve.thrust(pwm.astype(float)) * np.asarray(cfg.motor_directions)
        assert pwm[4] != 1500 and abs(f[4]) > 5.0          # the allocator still asks motor 5
        alive = f.copy()
        alive[4] = 0.0
        assert np.allclose(w, cfg.matrix @ alive, atol=1e-9)
        assert not np.allclose(w, cfg.matrix @ f, atol=1.0)


def test_the_allocator_bounds_reach_the_plant(monkeypatch) -> None:
    """The NMPC box's corner (K = M = N = 50 N m) is beyond what eight T200s give (K 34, M 19,
    N 31 N m at 16 V): the plant gets a wrench inside the thrusters' set (bounded least
    squares on the T200 bounds, scipy), not the one asked."""
    from scipy.optimize import lsq_linear

    from companion.thrust.allocation import thrust_bounds
    from sitl.campaign.sim import thrusters

    asked = np.array([0, 0, 0, 50.0, 50.0, 50.0])
    row, _, got = _fly_with_wrench(monkeypatch, asked)
    cfg = thrusters(row["battery_v"])
    lo, hi = thrust_bounds(cfg)
    assert np.max(lo) < 0 < np.min(hi)
    best = lsq_linear(cfg.matrix, asked, bounds=(lo, hi))     # the closest the thrusters get
    assert np.linalg.norm(cfg.matrix @ best.x - asked) > 10.0
    for w in got:
        fit = lsq_linear(cfg.matrix, w, bounds=(lo - 1e-9, hi + 1e-9))
        assert np.linalg.norm(cfg.matrix @ fit.x - w) < 1e-3         # deliverable
        assert np.abs(w[3:]).max() < 35.0                           # not what was asked
        assert np.allclose(w, cfg.matrix @ best.x, atol=1.0)        # the best the set has


@pytest.mark.integration
def test_nmpc_alone_names_a_dead_motor_from_the_filters_disturbance() -> None:
    """NMPC without the L1 has no sigma_hat: its thruster watch reads the filter's disturbance
    estimate, as the service's does. Motor 5 dies at 6 s: named within ~1.5 s (before: never;
    the full campaign's NMPC named no motor in 336 dead-motor runs)."""
    import sitl.campaign.sim as sim

    row = sim.fly(_spec(1, controller="nmpc", estimator="kalman", failed_thruster=5, failure_t_s=6.0,
                        current_speed_m_s=0.2, duration_s=8.0))
    assert row["controller"] == "nmpc" and row["estimator"].startswith("kalman")
    assert row["thruster_named"] == 5 and 6.0 < row["thruster_named_t_s"] < 7.5


@pytest.mark.integration
def test_the_detector_names_motor_5_in_a_dead_5_run_and_the_allocation_is_replanned(monkeypatch) -> None:
    """L1 + NMPC, motor 5 dies at 6 s: the companion's thruster watch names it within ~1 s,
    replan_allocator gets motor 5, and from then on the allocation sends it neutral."""
    import companion.service.flight as flight
    import sitl.campaign.sim as sim

    replans = []
    real = flight.replan_allocator

    def replan(thr, dirs, failed):
        replans.append(set(failed))
        return real(thr, dirs, failed)

    pulses = []
    real_pwm = sim.Allocator.wrench_to_pwm

    def wrench_to_pwm(self, w):
        out = real_pwm(self, w)
        pulses.append((set(self.cfg.failed), int(out[0][4])))
        return out

    monkeypatch.setattr(flight, "replan_allocator", replan)
    monkeypatch.setattr(sim.Allocator, "wrench_to_pwm", wrench_to_pwm)
    # the wrench preset, whose pulses come from the allocation (the thrusters preset's come
    # from its own thrusts, re-bounded by set_failed)
    row = sim.fly(_spec(1, failed_thruster=5, failure_t_s=6.0, current_speed_m_s=0.2,
                        duration_s=8.0, preset="realtime"))
    assert row["controller"] == "l1_nmpc"
    assert row["thruster_named"] == 5 and 6.0 < row["thruster_named_t_s"] < 7.5
    assert replans == [{5}]
    after = [p for failed, p in pulses if failed == {5}]
    assert after and all(p == 1500 for p in after)
    assert any(p != 1500 for failed, p in pulses if not failed)


def test_feasibility_is_false_when_the_run_needs_more_than_the_thrusters_give() -> None:
    """0.8 m/s of current against the vehicle, every damping and added mass x1.9, motor 5 dead:
    beyond the seven thrusters (the LP and scipy's bounded least squares on the truth
    vehicle's inverse dynamics agree); the intact nominal vehicle in still water: feasible."""
    from scipy.optimize import lsq_linear

    from companion.thrust.allocation import thrust_bounds
    from sitl.campaign.sim import FEASIBILITY_HZ, _trajectory, _vehicle, feasibility, perturbed, thrusters

    easy = _spec()
    ok, u = feasibility(easy)
    assert ok and 0.0 < u < 0.6
    big = tuple(1.9 if p.startswith(("quadratic", "linear", "added")) else 1.0 for p in MODEL_PARAMETERS)
    hard = dataclasses.replace(easy, failed_thruster=5, current_speed_m_s=0.8,
                               current_direction_deg=180.0, model_error=0.9, model_factors=big)
    ok, u = feasibility(hard)
    assert not ok and u > 1.5
    assert hard.current_speed_m_s * math.cos(math.radians(hard.current_direction_deg)) == -0.8
    # physics against physics: the worst sample has no thrusts within the bounds
    cfg = thrusters(hard.battery_v).with_failed({5})
    lo, hi = thrust_bounds(cfg)
    ts = np.arange(int(hard.transient_s * FEASIBILITY_HZ), int(hard.duration_s * FEASIBILITY_HZ) + 1) / FEASIBILITY_HZ
    x_ref, nu_dot = _trajectory(hard.trajectory).state(ts)
    tau_id = inverse_dynamics(perturbed(_vehicle(), big))
    need = [np.array(tau_id(x, a, [-0.8, 0.0, 0.0]), dtype=float).ravel() for x, a in zip(x_ref, nu_dot)]
    keep = np.asarray(cfg.active)                          # the dead motor's column dropped
    A, lo, hi = cfg.matrix[:, keep], lo[keep], hi[keep]
    miss = [np.linalg.norm(lsq_linear(A, w, bounds=(lo, hi)).fun) for w in need]
    assert max(miss) > 1.0
    # ... and at 1/u of each wrench every sample fits (u is the smallest such fraction)
    fits = [np.linalg.norm(lsq_linear(A, w / u, bounds=(lo - 1e-9, hi + 1e-9)).fun) for w in need]
    assert max(fits) < 1e-3


def test_release_reasons_are_the_companions_causes_in_its_supervisors_order() -> None:
    live = dict(link_alive=True, armed=True, engage_requested=True, position_available=True)
    sup = Supervisor()
    flags = dict(telemetry_fresh=False, controller_ok=False, limits_ok=False)
    order = []
    for key in ("telemetry_fresh", "controller_ok", "limits_ok"):
        order.append(sup.release_cause_for(Inputs(**live, **flags))[0].value)
        flags[key] = True
    assert list(RELEASE_REASONS[:3]) == order
    assert RELEASE_REASONS[3] == Cause.PILOT_STICK_INPUT.value


def _rows() -> tuple[list[dict], dict]:
    """Synthetic rows of quick.yaml: per controller 8 runs, the infeasible ones all failed."""
    c = load_campaign("campaigns/quick.yaml")
    rows = []
    for i in range(16):
        s = run_spec(c, i)
        feasible = i % 4 not in (0, 1)
        failed = (not feasible) or i % 8 in (2, 3)
        rows.append({**s.inputs(), "failed": failed, "diverged": False, "released": failed,
                     "release_reason": RELEASE_REASONS[3] if failed else "",
                     "release_t_s": 5.0 if failed else math.nan, "solver_failures": 0,
                     "mean_error_m": 0.1 + i, "max_error_after_transient_m": 0.2 + i,
                     "feasible": feasible, "thrust_fraction": 0.5 if feasible else 1.5,
                     "thruster_named": 0, "thruster_named_t_s": math.nan})
    return rows, c.as_dict()


def test_summary_has_the_failure_rates_over_feasible_runs() -> None:
    from sitl.campaign.report import summary, table

    rows, camp = _rows()
    s = summary(rows, camp, workers=1, wall_s=1.0, command="rov-bench campaign x")
    assert (s["runs"], s["feasible_runs"]) == (16, 8)
    for name, c in s["controllers"].items():
        mine = [r for r in rows if r["controller"] == name]
        ok = [r for r in mine if r["feasible"]]
        assert c["feasible_runs"] == len(ok) and 0 < len(ok) < len(mine)
        assert c["feasible_failure_rate"] == sum(r["failed"] for r in ok) / len(ok)
        assert c["failure_rate"] > c["feasible_failure_rate"]
    for entry in s["failure_rate_by_axis"]["sensors"]:
        assert {"feasible_runs", "feasible_failure_rate"} <= set(entry)
    assert "feasible" in table(s)


def test_envelope_png_is_written_with_the_pass_rate_against_the_current(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    from sitl.campaign.report import envelope, figures, summary

    rows, camp = _rows()
    s = summary(rows, camp, workers=1, wall_s=1.0, command="x")
    env = envelope(rows, camp)
    assert {k[1] for k in env} == {r["sensors"] for r in rows}
    for (state, sensors), per in env.items():
        for ctrl, pts in per.items():
            assert sum(p[2] for p in pts) == len([r for r in rows if r["controller"] == ctrl
                                                  and r["sensors"] == sensors
                                                  and ("none" if not r["failed_thruster"] else
                                                       f"motor {r['failed_thruster']}") == state])
            assert all(p[3] is None or 0.0 <= p[3] <= 1.0 for p in pts)
    files = figures(tmp_path, rows, s, camp)
    assert tmp_path / "envelope.png" in files and (tmp_path / "envelope.png").stat().st_size > 0


@pytest.mark.integration
def test_the_filter_expects_the_thrusters_of_the_vehicle_it_flies() -> None:
    """Ideal sensors (thrusters that act at once) with 100 ms each way: a filter tuned for a
    T200's 0.1 s lag refused about 150 attitude samples in these 10 s, re-initialising the
    attitude and its torque estimate each time; matched to the vehicle it refuses almost none."""
    from sitl.campaign.sim import _profile, fly, matched_tuning

    assert matched_tuning(None, _profile("ideal")).actuator_lag == 0.0
    assert matched_tuning(None, _profile("realistic")).actuator_lag == \
        _profile("realistic").thruster_time_constant_s > 0.0
    row = fly(dataclasses.replace(run_spec(load_campaign("campaigns/full.yaml"), 3),
                                  delay_s=0.1))
    assert row["sensors"] == "ideal" and row["estimator"] == "kalman"
    assert row["estimator_rejected"] <= 10, row["estimator_rejected"]
    assert not row["failed"]
