"""Closed-loop simulation: the truth plant under a condition, flown by the TrackingController.

The plant integrates the true vehicle at its physics step (which must divide the control tick);
the controller runs on its own model, ``vehicle.scaled(condition.controller_model_scale)``
(80 % for the paper's model-uncertainty condition). On a failed NMPC solve the controller's
safe action (the previous plan's input, or zeros) is applied and the failure counted.

Metrics follow eq. (42): ``e(t) = ||p(t) - p_R(t)||`` sampled at every control tick from t = 0
to the end of the run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.control.controller import ControllerConfig, ControlResult, TrackingController
from companion.model import NU, NX, Vehicle
from companion.mission.reference import Trajectory
from sitl.world.disturbances import Condition
from sitl.world.plant import Plant, substeps

__all__ = ["RunResult", "simulate", "metrics"]


@dataclass
class RunResult:
    """Histories at the control ticks (``t`` has steps + 1 entries; inputs have steps)."""

    t: np.ndarray
    x: np.ndarray
    reference: np.ndarray      # (steps + 1, 3) reference positions
    tau: np.ndarray
    tau_b: np.ndarray
    tau_l1: np.ndarray
    sigma_hat: np.ndarray
    solve_ms: np.ndarray       # one entry per NMPC solve
    step_ms: np.ndarray        # wall time of each controller step (steps entries)
    solved: np.ndarray         # whether each tick ran the NMPC (steps entries)
    failures: np.ndarray       # times of failed solves
    failure_status: list[str] = field(default_factory=list)   # solver status of each failure
    metrics: dict = field(default_factory=dict)

    @property
    def error(self) -> np.ndarray:
        """Position error norm at each tick, eq. (42)."""
        return np.linalg.norm(self.x[:, :3] - self.reference, axis=1)


def metrics(res: RunResult) -> dict:
    """Mean / rms / max / final position error, peak |tau|, solve-time statistics, failures."""
    e = res.error
    finite = bool(np.all(np.isfinite(e)))
    ms = res.solve_ms
    return {
        "mean_error_m": float(np.mean(e)) if finite else float("inf"),
        "rms_error_m": float(np.sqrt(np.mean(e ** 2))) if finite else float("inf"),
        "max_error_m": float(np.max(e)) if finite else float("inf"),
        "final_error_m": float(e[-1]) if finite else float("inf"),
        "tau_abs_max": float(np.max(np.abs(res.tau))) if res.tau.size else 0.0,
        "solve_ms_median": float(np.median(ms)) if ms.size else 0.0,
        "solve_ms_p99": float(np.percentile(ms, 99)) if ms.size else 0.0,
        "solver_failures": int(res.failures.size),
    }


def simulate(vehicle: Vehicle, config: ControllerConfig, trajectory: Trajectory,
             condition: Condition, *, use_l1: bool, duration: float, seed: int = 0,
             physics_dt: float = 0.0025, x0: np.ndarray | None = None,
             body_wrench: np.ndarray | None = None,
             progress: Callable[[float], None] | None = None,
             actuator: Callable[[float, ControlResult], np.ndarray] | None = None) -> RunResult:
    """Fly ``trajectory`` for ``duration`` s; returns histories + metrics.

    The vehicle starts at ``x0`` (default: the trajectory's ``eta0`` at rest). ``body_wrench``
    (6, optional) is a constant body-frame wrench added to the plant's input: a matched
    disturbance of known value, for tests of the L1 estimate. ``actuator`` (optional) is called
    once per tick with the tick's time and :class:`ControlResult` and returns the wrench (6,)
    the plant receives instead of ``result.tau`` (e.g. through an allocation with a failed
    thruster, :mod:`tests/companion/thrust/test_health.py`); the histories keep the controller's ``tau``.
    """
    dt = config.control_dt
    substeps(dt, physics_dt)  # validates that the physics step divides the tick
    steps = int(round(duration / dt))
    ctrl_vehicle = vehicle.scaled(condition.controller_model_scale)
    # simulated time: no wall-clock budget decides the outcome (the same run on any machine)
    ctrl = TrackingController(ctrl_vehicle, config, trajectory, use_l1, budget_clock=None)
    if x0 is None:
        x0 = np.concatenate([trajectory.eta0, np.zeros(6)])
    extra = np.zeros(NU) if body_wrench is None else np.asarray(body_wrench, dtype=float)
    plant = Plant(vehicle, condition, physics_dt=physics_dt, seed=seed, x0=x0)
    ctrl.reset(x0)

    t = np.arange(steps + 1) * dt
    X = np.empty((steps + 1, NX))
    taus = {k: np.zeros((steps, NU)) for k in ("tau", "tau_b", "tau_l1", "sigma_hat")}
    solve_ms: list[float] = []
    step_ms = np.zeros(steps)
    solved = np.zeros(steps, dtype=bool)
    failures: list[float] = []
    failure_status: list[str] = []
    X[0] = plant.x
    report_every = max(1, steps // 10)
    for k in range(steps):
        t0 = time.perf_counter()
        r = ctrl.step(float(t[k]), plant.x)
        step_ms[k] = (time.perf_counter() - t0) * 1e3
        solved[k] = r.solved
        if r.solved:
            solve_ms.append(r.solve_ms)
            if not r.ok:
                failures.append(float(t[k]))
                failure_status.append(r.status)
        taus["tau"][k], taus["tau_b"][k] = r.tau, r.tau_b
        taus["tau_l1"][k], taus["sigma_hat"][k] = r.tau_l1, r.sigma_hat
        applied = r.tau if actuator is None else np.asarray(actuator(float(t[k]), r), dtype=float)
        X[k + 1] = plant.advance(applied + extra, dt)
        if not np.all(np.isfinite(X[k + 1])):
            X[k + 1:] = np.nan
            failures.append(float(t[k]))
            failure_status.append("plant state non-finite")
            break
        if progress is not None and (k + 1) % report_every == 0:
            progress((k + 1) / steps)
    res = RunResult(t, X, trajectory.position(t), taus["tau"], taus["tau_b"], taus["tau_l1"],
                    taus["sigma_hat"], np.array(solve_ms), step_ms, solved, np.array(failures),
                    failure_status)
    res.metrics = metrics(res)
    return res
