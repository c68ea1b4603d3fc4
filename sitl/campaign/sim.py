"""One campaign run: the companion's closed loop with the campaign's effects.

:func:`sitl.world.closed_loop.simulate` has no hook between the plant and the controller, so
:func:`fly` runs its loop itself with the same parts (``Plant``, ``TrackingController``,
``RunResult``, ``metrics``) and flies what the companion flies:

- the controller at the companion's rate (``rate_hz``, default config/companion.yaml
  ``loop.rate_hz``): the preset through ``companion.service.companion.at_rate`` (the L1 at the tick, the
  NMPC every ``nmpc.dt``);
- the truth plant's model error: each parameter of :data:`~sitl.campaign.spec.MODEL_PARAMETERS`
  multiplied by its own factor, while the controller keeps the nominal model (so its compiled
  code is the same for every run and is built once);
- the telemetry as the companion reads it: ATTITUDE and LOCAL_POSITION_NED streams at
  companion.yaml's ``telemetry.attitude_hz`` / ``position_hz``, each message measured from the
  truth at its instant and stamped with it (what the service gets by mapping the vehicle's
  ``time_boot_ms``), with the sensor profile's noise (``sensors.profiles`` of config/sitl.yaml),
  DVL-like horizontal fixes at its ``rate_hz`` repeated bit-identically between fixes (random-walk
  drift, dropouts held), read ``telemetry_latency + delay_s + U(0, jitter)`` later in order;
- ``estimator`` (spec module doc): ``none`` gives the controller the latest samples as they are
  (``companion.estimation.gates.TelemetryGates.state``); ``kalman*`` fuses each tick's samples (a
  ``TickBatch``) at their stamps into a compiled :class:`~companion.gates.KalmanEstimator`
  fed with each tick's wrench acting ``command_delay(rtt)`` later, and the NMPC starts from
  ``kf.state(t + lookahead)`` with the reference at ``t + lookahead``, ``lookahead =
  delay_estimate(rtt, period)`` (``kalman``; 0 for ``kalman_no_lookahead``), where ``rtt`` is
  what TIMESYNC measures in the service: the profile's telemetry + command latencies and twice
  ``delay_s`` (the link's two ways; the service times each message at its arrival, not at
  the next tick). As in the service
  before engage, the vehicle streams for :data:`PREROLL_S` at its start pose with the wrench
  unknown;
- the actuators as the companion has them (companion/service/flight.py): the vehicle file's
  eight thrusters at the run's ``battery_v``; a wrench-level preset's wrench goes through the
  companion's :class:`~companion.thrust.allocation.Allocator` (``wrench_to_pwm``: thrusts
  within the T200 bounds, integer pulses), a thrust-level preset's thrusts straight to pulses
  (``thrusts_to_pwm``); the plant receives what the pulses make on the *real* thrusters
  (``pwm_to_wrench``: the T200 curve, a dead motor gives nothing), ``command_latency +
  delay_s`` late, through the thrusters' first-order lag, on a
  :data:`~sitl.campaign.spec.TIME_STEP_S` grid; the filter is fed the wrench the companion
  believes delivered (flight.py's ``_applied``);
- a failed thruster (dead from ``failure_t_s``; at 0, dead from the start, the watch has no
  change to see and seldom names it: 1 of 42 l1_nmpc runs of a full.yaml slice) as the
  companion finds it: the companion's own thruster watch
  (``Flight._watch_thrusters``: :class:`~companion.thrust.health.ThrusterHealth` on the L1's
  ``sigma_hat``, then ``replan_allocator`` and ``controller.set_failed``) runs every tick on a
  :class:`~companion.service.flight.Flight` that holds only the allocation (:func:`_watch`);
  the engage check (:mod:`companion.thrust.check`: ``Flight.start_check`` at the start,
  ``Flight.probed`` adding its null-space thrusts to each tick's) runs as in the service;
  the row has the motor it named (``thruster_named``, 0: none) and when
  (``thruster_named_t_s``, NaN: never). The plain NMPC has no L1: its watch reads the filter's
  disturbance estimate instead, as the service's does (on the raw samples it has none);
- the L1's interface of the companion (companion/control/controller.py): with a filter, every
  step gets ``disturbance=`` the filter's estimate, and the L1's bandwidth is bounded by the
  measured delay (``set_delay(compensation_delay(rtt, period))``), as the service does.

Every row also says whether the run asked for the possible (:func:`feasibility`): the wrench
the *truth* vehicle needs along the reference, in the current, over the judged window (t >=
``transient_s``), is checked against the reachable set of its working thrusters at the voltage
(``feasible``; ``thrust_fraction``, the smallest fraction of the T200 bounds that delivers
every sample: <= 1 feasible).

With ``estimator: none``, ideal sensors and no delay the loop is step for step that of
``simulate`` at the same rate with the same allocation as its ``actuator`` (the truth at each
tick, the command at once; tests/sitl/bench/test_campaign.py checks equal metrics): the paper's
reference. With a filter the companion's
whole path is flown even on ideal sensors (the filter and the look-ahead are part of what is
compared). The solver's wall-clock budget is lifted (``max_cpu_time``) so that iteration counts,
not the machine's load, decide every solve, and nothing reads a clock: the same run gives the
same numbers on any worker.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from collections import deque
from types import SimpleNamespace

import numpy as np

from companion.control.controller import ControllerConfig, TrackingController, load_controller_config
from companion.control.l1 import compensation_delay
from companion.service.companion import at_rate
from companion.service.flight import Counters, Flight
from companion.estimation.kalman import (KalmanEstimator, KalmanTuning, TickBatch, command_delay,
                                         delay_estimate)
from companion.model import NU, NX, Rzyx, Vehicle, inverse_dynamics, load_vehicle
from companion.mission.reference import Trajectory, load_trajectory
from companion.safety.causes import Cause
from companion.thrust.allocation import Allocator, pwm_to_wrench, thrusts_to_pwm
from companion.thrust.thrusters import ThrusterConfig, load_thrusters
from sitl.world.closed_loop import RunResult, metrics
from sitl.world.disturbances import Condition
from sitl.world.plant import Plant, substeps
from sitl.campaign.spec import (MODEL_PARAMETERS, RELEASE_REASONS, TIME_STEP_S, RunSpec,
                                companion_defaults)

__all__ = ["fly", "perturbed", "controller_config", "warm", "feasibility", "thrusters",
           "PHYSICS_DT", "METRIC_COLUMNS", "RELEASE_REASONS", "FEASIBILITY_HZ"]

PHYSICS_DT = 0.0025
#: s the vehicle streams telemetry before the run (engage): the filter's first samples
PREROLL_S = 1.0
#: the solver budget used in campaigns (s): large, so that wall time never stops an iteration
SOLVER_BUDGET_S = 60.0
METRIC_COLUMNS = ["mean_error_m", "p95_error_m", "max_error_m", "final_error_m",
                  "mean_error_after_transient_m", "max_error_after_transient_m",
                  "diverged", "released", "release_reason", "release_t_s", "failed",
                  "solver_failures", "saturation_s", "tau_abs_max", "solve_ms_median",
                  "tilt_max_rad", "estimator_rejected", "estimator_diverged",
                  "thruster_named", "thruster_named_t_s", "feasible", "thrust_fraction", "rtt_s"]
#: samples per second of the judged window checked for feasibility (:func:`feasibility`)
FEASIBILITY_HZ = 20.0
#: ``thrust_fraction`` at or below this is feasible (the LP's tolerance)
FEASIBLE_FRACTION = 1.0 + 1e-6


@functools.lru_cache(maxsize=None)
def controller_config(preset: str, rate_hz: float) -> ControllerConfig:
    """The preset at the companion's control rate (``companion.service.companion.at_rate``: the L1 at the
    tick, the NMPC every ``nmpc.dt``) with the solver budget lifted (module doc)."""
    cfg = at_rate(load_controller_config(preset=preset), 1.0 / rate_hz)
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_cpu_time=SOLVER_BUDGET_S))


@functools.lru_cache(maxsize=None)
def _companion():
    """config/companion.yaml (telemetry stream rates, the filter's tuning)."""
    from companion.service.settings import load_companion_config
    return load_companion_config()


@functools.lru_cache(maxsize=None)
def _vehicle() -> Vehicle:
    return load_vehicle()


@functools.lru_cache(maxsize=None)
def _trajectory(name: str) -> Trajectory:
    return load_trajectory(name)


@functools.lru_cache(maxsize=None)
def matched_tuning(tuning: KalmanTuning | None, profile) -> KalmanTuning:
    """The companion's filter ``tuning`` set for the thrusters of the vehicle it flies: its
    ``actuator_lag`` is the profile's thruster time constant. The shipped 0.1 s is a T200's; the
    ``ideal`` profile's thrusters act at once, and a filter that expects a lag there refuses
    most attitude samples of a brisk start (about 150 in a 10 s run, each re-initialising the
    attitude and its torque estimate). An operator tunes ``estimator.kalman.actuator_lag`` for
    the vehicle the same way."""
    base = tuning if tuning is not None else KalmanTuning()
    return dataclasses.replace(base, actuator_lag=float(profile.thruster_time_constant_s))


def _profile(name: str):
    from sitl.emulator.core import load_sitl_config, sensor_profile
    return sensor_profile(load_sitl_config(), name)


@functools.lru_cache(maxsize=None)
def thrusters(battery_v: float) -> ThrusterConfig:
    """The thrusters of the vehicle file config/companion.yaml names, at ``battery_v`` (V)."""
    return dataclasses.replace(load_thrusters(_companion().vehicle), voltage=float(battery_v))


@functools.lru_cache(maxsize=None)
def _allocator(battery_v: float) -> Allocator:
    """The companion's allocation at preflight (companion.service.companion ``preflight``): the
    vehicle's thrusters with its MOT_n_DIRECTION (the vehicle file's: the emulator's)."""
    cfg = thrusters(battery_v)
    return Allocator(cfg.with_directions(cfg.motor_directions))


class _GcsLines:
    """The link of the campaign's :func:`_watch`: what the flight would tell the pilot's GCS
    (STATUSTEXT severity and text, e.g. a twin left out of the plan), kept, not sent."""

    def __init__(self) -> None:
        self.lines: list[tuple[int, str]] = []

    def send_statustext(self, severity: int, text: str) -> bool:
        self.lines.append((int(severity), str(text)))
        return True


def _watch(battery_v: float, rate_hz: float, ctrl: TrackingController,
           kalman: KalmanEstimator | None = None) -> Flight:
    """A :class:`Flight` with only what its thruster watch reads (``_watch_thrusters``): the
    allocation and the health adopted as at preflight (``adopt``), the controller, and a
    session whose setup has the motor directions, whose filter is the run's (a motor named
    dead corrects its disturbance estimate) and whose link keeps the GCS lines
    (:class:`_GcsLines`). No output: the watch judges, the run acts."""
    cfg = thrusters(battery_v)
    session = SimpleNamespace(setup=SimpleNamespace(motor_directions=cfg.motor_directions),
                              kalman=kalman, link=_GcsLines())
    flight = Flight(dataclasses.replace(_companion(), rate_hz=rate_hz), _vehicle(), cfg, session,
                    Counters())
    flight.adopt(None, _allocator(battery_v))
    flight.controller = ctrl
    return flight


def feasibility(spec: RunSpec) -> tuple[bool, float]:
    """(feasible, thrust_fraction) of ``spec``: the wrench ``tau_k`` the truth vehicle (its model
    error) needs to follow the reference exactly in the run's current, its inverse dynamics
    (``companion.model.inverse_dynamics``) at :data:`FEASIBILITY_HZ` samples of the judged
    window ``transient_s <= t <= duration_s``, against the working thrusters at ``battery_v``
    (the dead motor gives nothing). ``thrust_fraction`` is the smallest ``u`` for which thrusts
    ``f_k`` with ``B f_k = tau_k`` and ``u lower <= f_k <= u upper`` exist for every sample (one
    linear programme, HiGHS): feasible when ``u <= 1`` (inf when some sample is outside the
    alive columns' span). No judged sample: (True, 0)."""
    return _feasibility(spec.trajectory, spec.model_factors, _current(spec), spec.failed_thruster,
                        spec.failure_t_s, spec.battery_v, spec.transient_s, spec.duration_s)


@functools.lru_cache(maxsize=256)
def _feasibility(trajectory: str, factors: tuple[float, ...], vc: tuple[float, float, float],
                 failed: int, failure_t: float, battery_v: float, t0: float, t1: float
                 ) -> tuple[bool, float]:
    import scipy.sparse as sp
    from scipy.optimize import linprog

    ts = np.arange(math.ceil(t0 * FEASIBILITY_HZ - 1e-9), math.floor(t1 * FEASIBILITY_HZ + 1e-9) + 1
                   ) / FEASIBILITY_HZ
    if ts.size == 0:
        return True, 0.0
    x_ref, nu_dot = _trajectory(trajectory).state(ts)
    tau_id = inverse_dynamics(perturbed(_vehicle(), factors)).map(ts.size)
    tau = np.array(tau_id(x_ref.T, nu_dot.T, np.array(vc)), dtype=float).T   # (n, 6)
    cfg = thrusters(battery_v)
    healthy = Allocator(cfg, compiled=False)
    dead = Allocator(cfg.with_failed(set(cfg.failed) | {failed}), compiled=False) if failed else healthy
    B = healthy.B
    after = (ts >= failure_t - 1e-9)[:, None]
    lo = np.where(after, dead.lower, healthy.lower)        # (n, m): each sample's bounds
    hi = np.where(after, dead.upper, healthy.upper)
    n, m = ts.size, B.shape[1]
    # variables [f_1 .. f_n (m each), u]: min u, B f_k = tau_k, f_k - u hi <= 0, u lo - f_k <= 0
    eye = sp.identity(n * m, format="csr")
    col_hi = sp.csr_matrix(-hi.reshape(-1, 1))
    col_lo = sp.csr_matrix(lo.reshape(-1, 1))
    A_ub = sp.vstack([sp.hstack([eye, col_hi]), sp.hstack([-eye, col_lo])], format="csr")
    A_eq = sp.hstack([sp.block_diag([B] * n), sp.csr_matrix((6 * n, 1))], format="csr")
    c = np.zeros(n * m + 1)
    c[-1] = 1.0
    res = linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * n * m), A_eq=A_eq, b_eq=tau.ravel(),
                  bounds=[(None, None)] * (n * m) + [(0.0, None)], method="highs")
    u = float(res.x[-1]) if res.status == 0 else math.inf
    return u <= FEASIBLE_FRACTION, u


def _current(spec: RunSpec) -> tuple[float, float, float]:
    """The run's water velocity, earth frame (m/s)."""
    a = math.radians(spec.current_direction_deg)
    return (spec.current_speed_m_s * math.cos(a), spec.current_speed_m_s * math.sin(a), 0.0)


@functools.lru_cache(maxsize=None)
def _controller(preset: str, rate_hz: float, trajectory: str, use_l1: bool) -> TrackingController:
    """One controller per worker and setup, reset at the start of each run (``reset`` forgets
    the plan, the warm start and the L1's state: tests/sitl/bench/test_campaign.py checks that a run gives
    the same row after another run as in a fresh process)."""
    return TrackingController(_vehicle(), controller_config(preset, rate_hz), _trajectory(trajectory),
                              use_l1, budget_clock=None)     # simulated: no wall-clock budget


def warm(presets: list[str], rate_hz: float | None = None) -> dict:
    """Build (or load from the cache) each preset's controller code and the Kalman filter's
    compiled model in this process: call once per worker before the runs (``rate_hz``: the
    campaign's, default companion.yaml's; the code does not depend on it). Returns
    {preset or "kalman": seconds}."""
    rate = companion_defaults()["rate_hz"] if rate_hz is None else rate_hz
    out = {}
    for p in presets:
        t0 = time.perf_counter()
        TrackingController(_vehicle(), controller_config(p, rate), _trajectory("sine"), True)
        out[p] = time.perf_counter() - t0
    t0 = time.perf_counter()
    KalmanEstimator(_vehicle(), _companion()).compile()
    out["kalman"] = time.perf_counter() - t0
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


@dataclasses.dataclass
class _Message:
    t: float                  # when the vehicle measured it (its stamp, on the companion's clock)
    arrival: float            # when the companion reads it
    vals: np.ndarray          # ATTITUDE [phi theta psi p q r] / LOCAL_POSITION_NED [x y z vN vE vD]


class _Streams:
    """ATTITUDE and LOCAL_POSITION_NED as the companion receives them (module doc): measured at
    the stream instants from the truth, with the profile's noise, DVL-like horizontal fixes held
    between fixes (bit-identical, as ArduSub repeats them), and read ``latency + U(0, jitter)``
    later, each stream in order (FIFO)."""

    def __init__(self, profile, latency_s: float, fix_period: float, rng: np.random.Generator) -> None:
        self.p, self.lat, self.rng = profile, latency_s, rng
        self.fix_period = fix_period if profile.position_model else 0.0
        self.next_fix = -math.inf
        self.fix: np.ndarray | None = None       # [x, y, vN, vE, vD] of the held fix
        self.drift = np.zeros(2)
        self.dropout_until = -math.inf
        self.queues: dict[str, deque] = {"attitude": deque(), "position": deque()}
        self.last_arrival = {"attitude": -math.inf, "position": -math.inf}
        #: the stamp of the newest message read of each stream (its age: stale_after)
        self.newest = {"attitude": -math.inf, "position": -math.inf}

    def _send(self, kind: str, t: float, vals: np.ndarray) -> None:
        jit = self.rng.uniform(0.0, self.p.jitter_s) if self.p.jitter_s > 0 else 0.0
        arrival = max(t + self.lat + jit, self.last_arrival[kind])
        self.last_arrival[kind] = arrival
        self.queues[kind].append(_Message(t, arrival, vals))

    def attitude(self, t: float, x: np.ndarray) -> None:
        p, rng = self.p, self.rng
        vals = np.concatenate([x[3:6], x[9:12]])
        if p.attitude_noise_rad > 0:
            vals[:3] += rng.normal(0.0, p.attitude_noise_rad, 3)
        if p.rate_noise_rad_s > 0:
            vals[3:] += rng.normal(0.0, p.rate_noise_rad_s, 3)
        self._send("attitude", t, vals)

    def position(self, t: float, x: np.ndarray, period: float) -> None:
        p, rng = self.p, self.rng
        v_ned = Rzyx(float(x[3]), float(x[4]), float(x[5])) @ x[6:9]
        if self.fix_period:
            if p.dropout_per_s > 0 and t >= self.dropout_until and \
                    rng.uniform() < p.dropout_per_s * period:
                self.dropout_until = t + rng.exponential(p.dropout_mean_s)
            if self.fix is None or (t >= self.next_fix - 1e-9 and t >= self.dropout_until):
                self.drift += rng.normal(0.0, p.position_drift_m_sqrt_s * math.sqrt(self.fix_period), 2)
                xy = x[:2] + self.drift + rng.normal(0.0, p.position_noise_m, 2)
                self.fix = np.concatenate([xy, v_ned + rng.normal(0.0, p.velocity_noise_m_s, 3)])
                self.next_fix = t + self.fix_period
            xy, vel = self.fix[:2], self.fix[2:]
        else:
            xy, vel = x[:2], (v_ned + rng.normal(0.0, p.velocity_noise_m_s, 3)
                              if p.velocity_noise_m_s > 0 else v_ned)
        z = x[2] + (rng.normal(0.0, p.depth_noise_m) if p.depth_noise_m > 0 else 0.0)
        self._send("position", t, np.concatenate([xy, [z], vel]))

    def arrived(self, now: float, kind: str) -> list[_Message]:
        """The messages of stream ``kind`` read by ``now`` (in order), removed from the stream."""
        q, out = self.queues[kind], []
        while q and q[0].arrival <= now + 1e-12:
            out.append(q.popleft())
        if out:
            self.newest[kind] = max(self.newest[kind], out[-1].t)
        return out


def _samples_state(att: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The 12-state from the latest ATTITUDE and LOCAL_POSITION_NED, as
    companion.state.TelemetryGates.state builds it (estimator ``none``)."""
    R = Rzyx(float(att[0]), float(att[1]), float(att[2]))
    return np.concatenate([pos[:3], att[:3], R.T @ pos[3:6], att[3:]])


def _first(t: np.ndarray, hit: np.ndarray) -> float:
    """The first time where ``hit`` holds, inf if never."""
    i = np.flatnonzero(hit)
    return float(t[i[0]]) if i.size else math.inf


def _plain(spec: RunSpec, profile) -> bool:
    """The loop of ``simulate``: the truth at each tick, no delay (module doc)."""
    return spec.estimator == "none" and spec.delay_s == 0.0 and \
        profile == type(profile)(name=profile.name)


#: loggers kept at ERROR during a run: the row counts or names what they would say
_QUIET = ("companion.estimation.kalman", "companion.thrust.health", "companion.service",
          "companion.control.controller")


def fly(spec: RunSpec) -> dict:
    """:func:`_fly` with the filter's per-sample warnings and the thruster watch's lines kept out
    of the worker's log (a campaign has thousands of runs: the row counts them,
    ``estimator_rejected``, ``thruster_named``)."""
    logs = [logging.getLogger(name) for name in _QUIET]
    levels = [lg.level for lg in logs]
    for lg in logs:
        lg.setLevel(logging.ERROR)
    try:
        return _fly(spec)
    finally:
        for lg, level in zip(logs, levels):
            lg.setLevel(level)


def _fly(spec: RunSpec) -> dict:
    """Run ``spec``; returns one result row: the run's inputs, :data:`METRIC_COLUMNS` and
    ``wall_s``. Never raises for a bad run: a non-finite plant is ``diverged``. ``failed`` =
    ``diverged`` or ``released``; ``release_reason`` is the first of :data:`RELEASE_REASONS` to
    happen (spec module doc), at ``release_t_s`` (the whole run is flown and measured anyway).
    A pure function of ``spec``: no clock, no state carried between runs (except compiled code
    and the controller, whose thrusters and failed motors are set again at the start)."""
    t_wall = time.perf_counter()
    cfg = controller_config(spec.preset, spec.rate_hz)
    dt = cfg.control_dt
    steps = int(round(spec.duration_s / dt))
    nominal = _vehicle()
    traj = _trajectory(spec.trajectory)
    vc = _current(spec)
    cond = Condition("campaign", "current", vc) if spec.current_speed_m_s > 0 else Condition("none")
    eta0 = np.array(traj.eta0, dtype=float)
    if math.isfinite(spec.heading_deg):
        eta0[5] = math.radians(spec.heading_deg)
    x0 = np.concatenate([eta0, np.zeros(6)])
    rng = np.random.default_rng(spec.noise_seed)
    profile = _profile(spec.sensors)
    plain = _plain(spec, profile)
    h = dt if plain else TIME_STEP_S              # the plant's and the actuators' step
    substeps(h, PHYSICS_DT)
    fine = int(round(dt / h))
    comp = _companion()
    att_every = max(1, int(round(1.0 / (comp.attitude_hz * h))))      # stream periods in steps
    pos_every = max(1, int(round(1.0 / (comp.position_hz * h))))
    # the link: what TIMESYNC measures (both ways + the tick's wait) and what the companion derives
    rtt = profile.telemetry_latency_s + profile.command_latency_s + 2.0 * spec.delay_s
    lookahead = delay_estimate(rtt, dt) if spec.estimator == "kalman" else 0.0
    streams = None if plain else _Streams(profile, profile.telemetry_latency_s + spec.delay_s,
                                          1.0 / profile.position_rate_hz if profile.position_model
                                          else 0.0, rng)
    kf = batch = None
    if spec.estimator != "none":
        kf = KalmanEstimator(nominal, matched_tuning(comp.kalman, profile))
        kf.compile()                                  # once per worker (lru-cached): warm()
        batch = TickBatch()
    cmd_lat = int(round((profile.command_latency_s + spec.delay_s) / h))
    cmd_queue: deque = deque([np.zeros(NU)] * cmd_lat)
    tau_max = np.array(cfg.nmpc.tau_max)
    T = profile.thruster_time_constant_s
    lag = 1.0 if T <= 0 else 1.0 - math.exp(-h / T)
    # the real thrusters: the dead motor gives no thrust whatever it is sent
    # (healthy, after the failure): the dead motor gives no thrust from failure_t_s on
    healthy = thrusters(spec.battery_v)
    dead = healthy.with_failed(set(healthy.failed) | {spec.failed_thruster}) \
        if spec.failed_thruster else healthy

    ctrl = _controller(spec.preset, spec.rate_hz, spec.trajectory, spec.controller == "l1_nmpc")
    watch = _watch(spec.battery_v, spec.rate_hz, ctrl, kf)
    with_disturbance = kf is not None
    plant = Plant(perturbed(nominal, spec.model_factors), cond, physics_dt=PHYSICS_DT,
                  seed=spec.noise_seed, x0=x0)
    latest = {"attitude": None, "position": None}

    def observe(now: float, active: bool) -> np.ndarray:
        """The state the tick at ``now`` works on (the service's _state)."""
        assert streams is not None
        for kind in ("attitude", "position"):
            for m in streams.arrived(now, kind):
                latest[kind] = m.vals
                if batch is not None:
                    (batch.attitude if kind == "attitude" else batch.position)(m.t, m.vals)
        if kf is None:
            if latest["attitude"] is None or latest["position"] is None:
                return np.full(NX, np.nan)       # nothing read yet (only before the run)
            return _samples_state(latest["attitude"], latest["position"])
        batch.fuse_into(kf)
        kf.active = active
        return kf.state(now + lookahead)

    if not plain:
        # before engage the vehicle sits at x0 and streams (PREROLL_S); the wrench is not ours
        n_pre = int(round(PREROLL_S / h))
        for j in range(-n_pre, 0):
            if j % att_every == 0:
                streams.attitude(j * h, x0)
            if j % pos_every == 0:
                streams.position(j * h, x0, pos_every * h)
            if j % fine == 0:
                if kf is not None:
                    kf.on_wrench(j * h, None)
                observe(j * h, False)
    t = np.arange(steps + 1) * dt
    X = np.empty((steps + 1, NX))
    tau_hist = np.zeros((steps, NU))
    zeros = np.zeros((steps, NU))
    solve_ms: list[float] = []
    failures: list[float] = []
    status: list[str] = []
    X[0] = plant.x
    applied = np.zeros(NU)
    saturated = np.zeros(steps, dtype=bool)
    stale = np.zeros(steps, dtype=bool)
    stale_after = comp.stale_after
    in_a_row = 0
    t_solves = math.inf          # the companion's solver release (spec module doc)
    t_lost = math.inf            # the filter's propagation diverged: neutral from then on
    named = (0, math.nan)        # the motor the thruster watch named, and when
    for k in range(steps):
        if t_lost == math.inf:
            try:
                x = plant.x if plain else observe(float(t[k]), True)
            except FloatingPointError:   # the service's tick error: neutral and release
                t_lost = float(t[k])
                failures.append(t_lost)
                status.append("estimator diverged")
        if streams is not None:
            ages = [float(t[k]) - streams.newest[kind] for kind in ("attitude", "position")]
            stale[k] = max(ages) >= stale_after
        if t_lost < math.inf:
            tau_hist[k] = 0.0
            r = None
        else:
            if k == 0:
                ctrl.reset(x)
                # as the mission's start (flight.py): the vehicle's thrusters, none failed yet
                ctrl.set_thrusters(watch.allocator.cfg)
                watch.start_check(float(t[k]))
                if with_disturbance:
                    ctrl.set_delay(compensation_delay(rtt, dt))
            t_ctrl = float(t[k]) + lookahead
            r = ctrl.step(t_ctrl, x, disturbance=kf.disturbance if with_disturbance else None)
        if r is None:
            pass
        elif r.solved:
            solve_ms.append(r.solve_ms)
            if not r.ok:
                failures.append(float(t[k]))
                status.append(r.status)
                in_a_row += 1
                if t_solves == math.inf and t[k] >= spec.transient_s and (
                        in_a_row > spec.max_failed_solves
                        or ctrl.nmpc.fallback(t_ctrl) is None):
                    t_solves = float(t[k])
            else:
                in_a_row = 0
        tau = np.zeros(NU) if r is None else r.tau
        tau_hist[k] = tau
        real_tau = delivered = np.zeros(NU)     # neutral (1500 us x 8) gives exactly 0
        if r is not None and np.all(np.isfinite(r.tau)):
            # flight.py's tick: the engage check's thrusts, the thruster watch, the pulses
            r = watch.probed(float(t[k]), r)
            watch._watch_thrusters(float(t[k]), r, kf.disturbance if with_disturbance else None)
            if watch.health.failures and not named[0]:
                named = (watch.health.failures[0].motor, watch.health.failures[0].t)
            if r.f is not None:        # a thrust-level preset: PWM straight from its thrusts
                pwm, delivered = thrusts_to_pwm(r.f, ctrl.thrusters)
                lo, hi = ctrl.allocator.lower, ctrl.allocator.upper
                saturated[k] = bool(np.any((r.f <= lo + 1e-9) & (lo < 0)) or
                                    np.any((r.f >= hi - 1e-9) & (hi > 0)))
            else:
                pwm, delivered = watch.allocator.wrench_to_pwm(r.tau)
                saturated[k] = watch.allocator.last_bounded or bool(
                    np.any(np.abs(r.tau) >= tau_max * (1.0 - 1e-6)))
            real_tau = pwm_to_wrench(pwm, dead if t[k] >= spec.failure_t_s - 1e-9 else healthy)
        if kf is not None and r is not None:
            kf.on_wrench(float(t[k]), delivered, delay=command_delay(rtt))
        for j in range(fine):
            n = k * fine + j
            if streams is not None:
                if n % att_every == 0:
                    streams.attitude(n * h, plant.x)
                if n % pos_every == 0:
                    streams.position(n * h, plant.x, pos_every * h)
            cmd = real_tau
            if cmd_lat:
                cmd_queue.append(real_tau)
                cmd = cmd_queue.popleft()
            # the lag of each thruster's thrust, on B f (linear: the same)
            applied = cmd if lag == 1.0 else applied + lag * (cmd - applied)
            plant.advance(applied, h)
        X[k + 1] = plant.x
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
    t_stale = _first(t[:-1], judged[:-1] & stale)
    # a diverged filter is the service's tick error: a controller failure, as the solver's (the
    # row's estimator_diverged and status tell them apart); judged from the end of the transient
    t_solves = min(t_solves, max(t_lost, spec.transient_s))
    when = {Cause.STALE_TELEMETRY: t_stale, Cause.CONTROLLER_FAILURE: t_solves,
            Cause.LIMIT: t_tilt, Cause.PILOT_STICK_INPUT: t_error}
    t_release, first = min((when[c], i) for i, c in enumerate(RELEASE_REASONS))
    reason = RELEASE_REASONS[first]
    released = t_release < math.inf
    feasible, fraction = feasibility(spec)
    row = spec.inputs()
    row.update(
        mean_error_m=m["mean_error_m"],
        p95_error_m=float(np.percentile(e, 95)) if finite else math.inf,
        max_error_m=m["max_error_m"], final_error_m=m["final_error_m"],
        mean_error_after_transient_m=mean_after, max_error_after_transient_m=max_after,
        diverged=not finite, released=released, release_reason=reason if released else "",
        release_t_s=t_release if released else math.nan, failed=(not finite) or released,
        solver_failures=int(sum(s not in ("plant state non-finite", "estimator diverged")
                                for s in status)),
        estimator_diverged=t_lost < math.inf,
        saturation_s=float(np.count_nonzero(saturated) * dt),
        tau_abs_max=m["tau_abs_max"], solve_ms_median=m["solve_ms_median"],
        tilt_max_rad=float(np.max(tilt)) if finite else math.inf,
        estimator_rejected=kf.rejected if kf is not None else 0,
        thruster_named=named[0], thruster_named_t_s=named[1],
        feasible=feasible, thrust_fraction=fraction, rtt_s=rtt,
        wall_s=time.perf_counter() - t_wall)
    return row
