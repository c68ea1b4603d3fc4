"""One campaign run: the closed loop of :mod:`sitl.closed_loop` with the campaign's effects.

:func:`sitl.closed_loop.simulate` has no hook between the plant and the controller, so
:func:`fly` runs its loop itself with the same parts (``Plant``, ``TrackingController``,
``RunResult``, ``metrics``) and adds, between them:

- the truth plant's model error: each parameter of :data:`~sitl.campaign.spec.MODEL_PARAMETERS`
  multiplied by its own factor, while the controller keeps the nominal model (so its compiled
  code is the same for every run and is built once);
- the sensor profile (``sensors.profiles`` of config/sitl.yaml) at the state level: DVL-like
  horizontal position fixes at ``rate_hz`` held between fixes, with white noise, a random-walk
  drift and dropouts (held); velocity, attitude, rate and depth white noise; telemetry latency
  plus jitter (FIFO, never reordered), command latency and the thrusters' first-order lag;
- ``delay_s``: added to the profile's telemetry and command latencies;
- a failed thruster: the plant receives ``B diag(alive) B^+ tau`` (the allocator, not told,
  still asks the dead motor for its share).

With none of these (ideal sensors, no delay, no failure, no model error) the loop is step for
step that of ``simulate`` (tests/test_campaign.py checks equal metrics). The solver's wall-clock
budget is lifted (``max_cpu_time``) so that iteration counts, not the machine's load, decide every
solve: the same run gives the same numbers on any worker.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections import deque

import numpy as np

from companion.control import ControllerConfig, TrackingController, load_controller_config
from companion.model import NU, NX, Vehicle, load_vehicle
from companion.reference import Trajectory, load_trajectory
from sitl.closed_loop import RunResult, metrics
from sitl.disturbances import Condition
from sitl.plant import Plant, substeps
from sitl.campaign.spec import MODEL_PARAMETERS, RunSpec

__all__ = ["fly", "perturbed", "controller_config", "warm", "PHYSICS_DT", "METRIC_COLUMNS",
           "RELEASE_REASONS"]

PHYSICS_DT = 0.0025
#: the solver budget used in campaigns (s): large, so that wall time never stops an iteration
SOLVER_BUDGET_S = 60.0
METRIC_COLUMNS = ["mean_error_m", "p95_error_m", "max_error_m", "final_error_m",
                  "mean_error_after_transient_m", "max_error_after_transient_m",
                  "diverged", "released", "release_reason", "release_t_s", "failed",
                  "solver_failures", "saturation_s", "tau_abs_max", "solve_ms_median",
                  "tilt_max_rad"]
#: release reasons in priority order (ties at one instant): see sitl.campaign.spec
RELEASE_REASONS = ("solves", "tilt", "error")


@functools.lru_cache(maxsize=None)
def controller_config(preset: str) -> ControllerConfig:
    """The preset with the solver budget lifted (module doc)."""
    cfg = load_controller_config(preset=preset)
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_cpu_time=SOLVER_BUDGET_S))


@functools.lru_cache(maxsize=None)
def _vehicle() -> Vehicle:
    return load_vehicle()


@functools.lru_cache(maxsize=None)
def _trajectory(name: str) -> Trajectory:
    return load_trajectory(name)


@functools.lru_cache(maxsize=None)
def _profile(name: str):
    from sitl.emulator import load_sitl_config, sensor_profile
    return sensor_profile(load_sitl_config(), name)


@functools.lru_cache(maxsize=None)
def _thruster_map(failed: int) -> np.ndarray:
    """6 x 6: the wrench the plant gets for a commanded wrench when motor ``failed`` is dead."""
    from companion.allocation import allocation_matrix
    from companion.thrusters import load_thrusters
    B = allocation_matrix(load_thrusters())
    alive = np.ones(B.shape[1])
    alive[failed - 1] = 0.0
    return B @ np.diag(alive) @ np.linalg.pinv(B)


def warm(presets: list[str]) -> dict:
    """Build (or load from the cache) each preset's controller code in this process: call once
    per worker before the runs. Returns {preset: seconds}."""
    out = {}
    for p in presets:
        t0 = time.perf_counter()
        TrackingController(_vehicle(), controller_config(p), _trajectory("sine"), True)
        out[p] = time.perf_counter() - t0
    return out


def perturbed(v: Vehicle, factors: tuple[float, ...]) -> Vehicle:
    """``v`` with each parameter of MODEL_PARAMETERS multiplied by its factor (the truth plant)."""
    f = dict(zip(MODEL_PARAMETERS, factors))
    if all(x == 1.0 for x in factors):
        return v
    return dataclasses.replace(
        v, name=f"{v.name}~", m=v.m * f["m"], Ix=v.Ix * f["Ix"], Iy=v.Iy * f["Iy"], Iz=v.Iz * f["Iz"],
        added_mass=tuple(a * f[f"added_mass{i}"] for i, a in enumerate(v.added_mass)),
        linear_damping=tuple(a * f[f"linear_damping{i}"] for i, a in enumerate(v.linear_damping)),
        quadratic_damping=tuple(a * f[f"quadratic_damping{i}"]
                                for i, a in enumerate(v.quadratic_damping)))


class _Sensors:
    """What the controller sees at each tick (module doc); ideal + no delay: the truth."""

    def __init__(self, profile, delay_s: float, dt: float, rng: np.random.Generator) -> None:
        self.p, self.dt, self.rng = profile, dt, rng
        self.lat = int(round((profile.telemetry_latency_s + delay_s) / dt))
        self.jit = profile.jitter_s / dt
        self.history: deque = deque(maxlen=self.lat + int(math.ceil(self.jit)) + 2)
        self.last_k = -1
        self.fix_every = int(round(1.0 / (profile.position_rate_hz * dt))) if profile.position_model else 0
        self.fix: np.ndarray | None = None
        self.drift = np.zeros(2)
        self.dropout_until = -1.0
        self.ideal = (profile == type(profile)(name=profile.name)) and self.lat == 0

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        if self.ideal:
            return x
        p, rng = self.p, self.rng
        self.history.append(x.copy())
        age = self.lat + (int(rng.uniform(0.0, self.jit)) if self.jit > 0 else 0)
        src = max(k - age, self.last_k, 0)          # FIFO: never older than the last one shown
        self.last_k = src
        y = self.history[-1 - min(k - src, len(self.history) - 1)].copy()
        t = k * self.dt
        if self.fix_every:
            if p.dropout_per_s > 0 and t >= self.dropout_until and \
                    rng.uniform() < p.dropout_per_s * self.dt:
                self.dropout_until = t + rng.exponential(p.dropout_mean_s)
            if self.fix is None or (k % self.fix_every == 0 and t >= self.dropout_until):
                self.drift += rng.normal(0.0, p.position_drift_m_sqrt_s * math.sqrt(
                    self.fix_every * self.dt), 2)
                fix = y.copy()
                fix[:2] += self.drift + rng.normal(0.0, p.position_noise_m, 2)
                fix[6:9] += rng.normal(0.0, p.velocity_noise_m_s, 3)
                self.fix = fix
            y[:2], y[6:9] = self.fix[:2], self.fix[6:9]
        elif p.velocity_noise_m_s > 0:
            y[6:9] += rng.normal(0.0, p.velocity_noise_m_s, 3)
        if p.depth_noise_m > 0:
            y[2] += rng.normal(0.0, p.depth_noise_m)
        if p.attitude_noise_rad > 0:
            y[3:6] += rng.normal(0.0, p.attitude_noise_rad, 3)
        if p.rate_noise_rad_s > 0:
            y[9:12] += rng.normal(0.0, p.rate_noise_rad_s, 3)
        return y


def _first(t: np.ndarray, hit: np.ndarray) -> float:
    """The first time where ``hit`` holds, inf if never."""
    i = np.flatnonzero(hit)
    return float(t[i[0]]) if i.size else math.inf


def fly(spec: RunSpec) -> dict:
    """Run ``spec``; returns one result row: the run's inputs, :data:`METRIC_COLUMNS` and
    ``wall_s``. Never raises for a bad run: a non-finite plant is ``diverged``. ``failed`` =
    ``diverged`` or ``released``; ``release_reason`` is the first of :data:`RELEASE_REASONS` to
    happen (spec module doc), at ``release_t_s`` (the whole run is flown and measured anyway)."""
    t_wall = time.perf_counter()
    cfg = controller_config(spec.preset)
    dt = cfg.control_dt
    substeps(dt, PHYSICS_DT)
    steps = int(round(spec.duration_s / dt))
    nominal = _vehicle()
    traj = _trajectory(spec.trajectory)
    a = math.radians(spec.current_direction_deg)
    vc = (spec.current_speed_m_s * math.cos(a), spec.current_speed_m_s * math.sin(a), 0.0)
    cond = Condition("campaign", "current", vc) if spec.current_speed_m_s > 0 else Condition("none")
    eta0 = np.array(traj.eta0, dtype=float)
    if math.isfinite(spec.heading_deg):
        eta0[5] = math.radians(spec.heading_deg)
    x0 = np.concatenate([eta0, np.zeros(6)])
    rng = np.random.default_rng(spec.noise_seed)
    profile = _profile(spec.sensors)
    sensors = _Sensors(profile, spec.delay_s, dt, rng)
    cmd_lat = int(round((profile.command_latency_s + spec.delay_s) / dt))
    cmd_queue: deque = deque([np.zeros(NU)] * cmd_lat)
    T = profile.thruster_time_constant_s
    lag = 1.0 if T <= 0 else 1.0 - math.exp(-dt / T)
    tmap = _thruster_map(spec.failed_thruster) if spec.failed_thruster else None

    ctrl = TrackingController(nominal, cfg, traj, spec.controller == "l1_nmpc")
    plant = Plant(perturbed(nominal, spec.model_factors), cond, physics_dt=PHYSICS_DT,
                  seed=spec.noise_seed, x0=x0)
    ctrl.reset(x0)
    t = np.arange(steps + 1) * dt
    X = np.empty((steps + 1, NX))
    tau_hist = np.zeros((steps, NU))
    zeros = np.zeros((steps, NU))
    solve_ms: list[float] = []
    failures: list[float] = []
    status: list[str] = []
    X[0] = plant.x
    applied = np.zeros(NU)
    in_a_row = 0
    t_solves = math.inf          # the companion's solver release (spec module doc)
    for k in range(steps):
        r = ctrl.step(float(t[k]), sensors(k, plant.x))
        if r.solved:
            solve_ms.append(r.solve_ms)
            if not r.ok:
                failures.append(float(t[k]))
                status.append(r.status)
                in_a_row += 1
                if t_solves == math.inf and t[k] >= spec.transient_s and (
                        in_a_row > spec.max_failed_solves
                        or ctrl.nmpc.fallback(float(t[k])) is None):
                    t_solves = float(t[k])
            else:
                in_a_row = 0
        tau_hist[k] = r.tau
        cmd = r.tau
        if cmd_lat:
            cmd_queue.append(r.tau)
            cmd = cmd_queue.popleft()
        applied = cmd if lag == 1.0 else applied + lag * (cmd - applied)
        X[k + 1] = plant.advance(applied if tmap is None else tmap @ applied, dt)
        if not np.all(np.isfinite(X[k + 1])):
            X[k + 1:] = np.nan
            failures.append(float(t[k]))
            status.append("plant state non-finite")
            break
    res = RunResult(t, X, traj.position(t), tau_hist, zeros, zeros, zeros, np.array(solve_ms),
                    np.zeros(steps), np.zeros(steps, dtype=bool), np.array(failures), status)
    m = metrics(res)
    e = res.error
    finite = bool(np.all(np.isfinite(e)))
    after = e[t >= spec.transient_s] if finite else e
    mean_after = float(np.mean(after)) if finite and after.size else (math.nan if finite else math.inf)
    max_after = float(np.max(after)) if finite and after.size else (math.nan if finite else math.inf)
    tilt = np.maximum(np.abs(X[:, 3]), np.abs(X[:, 4]))
    judged = t >= spec.transient_s                  # the start from the offset pose is not judged
    with np.errstate(invalid="ignore"):           # NaN after a divergence compares False
        t_tilt = _first(t, judged & (tilt > spec.max_tilt_rad))
        t_error = _first(t, judged & (e > spec.release_error_m))
    t_release, first = min(zip((t_solves, t_tilt, t_error), range(len(RELEASE_REASONS))))
    reason = RELEASE_REASONS[first]
    released = t_release < math.inf
    tau_max = np.array(cfg.nmpc.tau_max)
    saturated = np.any(np.abs(tau_hist) >= tau_max * (1.0 - 1e-6), axis=1)
    row = spec.inputs()
    row.update(
        mean_error_m=m["mean_error_m"],
        p95_error_m=float(np.percentile(e, 95)) if finite else math.inf,
        max_error_m=m["max_error_m"], final_error_m=m["final_error_m"],
        mean_error_after_transient_m=mean_after, max_error_after_transient_m=max_after,
        diverged=not finite, released=released, release_reason=reason if released else "",
        release_t_s=t_release if released else math.nan, failed=(not finite) or released,
        solver_failures=int(sum(s != "plant state non-finite" for s in status)),
        saturation_s=float(np.count_nonzero(saturated) * dt),
        tau_abs_max=m["tau_abs_max"], solve_ms_median=m["solve_ms_median"],
        tilt_max_rad=float(np.max(tilt)) if finite else math.inf,
        wall_s=time.perf_counter() - t_wall)
    return row
