"""A Kalman filter on the vehicle model: the 12-state from telemetry, each sample at its own time.

The gated sample store :class:`companion.estimation.gates.TelemetryGates` stays the trust boundary: only the
samples it accepts are fed here, stamped with its vehicle clock
(``t = estimator.clock.to_local(time_boot_ms / 1e3)``: when the vehicle measured them, on the
companion's clock). This module adds what single samples cannot give: the state *between*
samples and *after* the last one (5 Hz DVL fixes, 30-40 ms of telemetry latency, the command's
own way to the vehicle), and velocities that follow the model rather than the noise.

State (18): ``s = [eta (6), nu (6), d (6)]``. ``[eta, nu]`` is the model's 12-state
(:mod:`companion.model`); ``d`` is a body-frame wrench disturbance (N, N m), a random walk.
Process model, with the wrench ``tau`` actually applied (:meth:`KalmanEstimator.on_wrench`)::

    x_dot = f(x, tau + d, v_c = 0)        (companion.model.dynamics, RK4 in steps <= max_step)
    d_dot = w_d                            (random walk, densities force_walk / torque_walk)
    nu_dot += w_a                          (white acceleration, accel_noise / alpha_noise)

The filter and the L1. ``d`` is the same quantity as the L1's ``sigma`` (eq. 23: a body wrench
added to ``tau`` in the model at ``v_c = 0``; the current, the model's errors, the thrusters'
errors all land in it). Because ``tau`` is the *applied* wrench (which already contains the L1's
``tau_L1 = -sigma_hat``), ``d`` estimates the whole ``sigma``, not what the L1 leaves over: the
filter's velocities are unbiased under a constant disturbance (a filter without ``d`` would
pull its velocity towards the disturbance-free model and hide part of ``sigma`` from the L1).
Fed with them, the L1's one-sample estimate ``M (dV / Ts - f_nu(x, tau))`` sees
``d_hat`` plus the filter's corrections: the two agree on ``sigma`` instead of fighting over it.
``d`` is a slow estimate (its bandwidth is set by ``force_walk`` against the measurement noise);
the L1 stays the fast one, and nothing of ``d`` is fed back to the control.

Thrusters. The applied wrench passes a first-order lag ``actuator_lag`` (the T200's ~0.1 s;
0 = instantaneous) before it acts; the lag is integrated exactly between wrench events (its mean
over each RK4 step is held). When a wrench change acts is known only to ``timing_std`` (latency
jitter, the clock offset's error): each change ``d_tau`` adds ``(M^-1 d_tau timing_std)^2`` to
the velocity covariance, so that a large step (the NMPC's roll torques) widens the gate instead
of being refused as an attitude outlier.

Timing. Every sample is fused at its own stamp, in time order. The filter keeps a short
history (``history`` s) of its posteriors, one per fused sample, and the fused samples
themselves: a sample older than the latest fused one (another source's backlog, a clock offset
that moved) restores the posterior just before it, is fused there, and the later samples are
fused again after it; so is a wrench event that turns out to act before the latest fused sample.
Gating is decided once, when a sample first arrives; re-fused samples are not gated again.

DVL fixes held between updates (ArduSub repeats the last LOCAL_POSITION_NED x, y and velocity
at the stream rate until the next fix; so does a dropout in "hold"): a sample whose x, y, vx,
vy, vz are bit-identical to the previous sample's is a repeat, and only its z (the pressure
sensor, new in every message) is fused. A fix is fused at the stamp of the first message that
shows it: at most one stream period (20 ms at 50 Hz) after the DVL took it. While the fix is
held, x and y are unobserved and their variance grows (hundreds of m^2 after seconds in
STANDBY, where the wrench is unknown); the attitude and depth updates are therefore "consider"
updates for the translation (:data:`_CONSIDER`): they never move it, however the prediction
correlated it with them.

Innovation gating (the trust boundary's second line): each block of a sample (angles, rates,
position, velocity) must pass ``y' S^-1 y <= chi2(gate_probability, dof)``; a sample with a
failing block is rejected whole and counted by reason. While not :attr:`~KalmanEstimator.active`,
``reinit_after`` consecutive rejected samples of one source re-initialise that source's states
from the samples (a genuine jump: an EKF reset). While active, only the attitude does (after
:data:`ACTIVE_ATTITUDE_REINIT` in a row): a run of
ATTITUDE samples that the trust boundary accepted (steps within the physical limits) and the
model does not predict means the model lost the rotation (thrust timing on a slow link, a tether
tug), and the vehicle's AHRS is the better witness; flying on a prediction the samples contradict
would be worse than either. The position never re-initialises while active: its source's fused
age (:meth:`~KalmanEstimator.ages`) grows until the service judges it stale (a DVL glitch or an
EKF reset mid-flight is a reason to stop, not to jump).

Delay compensation. The telemetry latency is already accounted for by the sample times: a sample
measured at ``t`` (the vehicle clock mapped by TIMESYNC and the arrivals) is fused at ``t`` and
the estimate is propagated from there to ``now`` with the applied wrenches, so
``state(now)`` is the vehicle *now*. A command computed at ``now`` acts from ``now + d`` with
``d = command_delay(rtt)`` (half the round trip plus the compute time; the service measures the
round trip from the vehicle's stamps and output reports, :mod:`companion.estimation.linkdelay`);
the NMPC should start from there: ``state(now + delay_estimate(rtt, period))``.

Pure: no I/O, no clock of its own; every time is passed in (companion clock, seconds).
"""

from __future__ import annotations

import functools
import logging
import math
from bisect import bisect_right
from dataclasses import dataclass, field, fields
from operator import attrgetter
from typing import Any

import casadi as ca
import numpy as np
from scipy.stats import chi2

from companion.estimation.gates import held_fix
from companion.estimation.linkdelay import round_trip
from companion.model import NU, NX, Rzyx, Vehicle, dynamics
from companion.codegen import FastCall, compiled_set

__all__ = ["ACTIVE_ATTITUDE_REINIT", "FUNCTION_NAMES", "FUSE_STEPS", "NS", "KalmanEstimator", "KalmanTuning",
           "TickBatch", "command_delay", "delay_estimate", "parse_tuning"]

log = logging.getLogger(__name__)

NS = NX + NU   #: filter state size: [eta, nu, d]
_ATT = [3, 4, 5, 9, 10, 11]       # ATTITUDE rows of the state: phi theta psi p q r


# ---------------------------------------------------------------------------------------------
# Delays (pure)
# ---------------------------------------------------------------------------------------------
def command_delay(rtt_s: float | None, compute_s: float = 0.0) -> float:
    """Seconds from the start of a tick until its command acts on the vehicle: the one-way
    command latency, taken as half the round trip (a symmetric link), plus the time
    spent computing before the command leaves. ``rtt_s`` as :func:`~companion.estimation.linkdelay.round_trip`
    sanitises it (missing, non-finite or negative: 0); the result is never negative."""
    c = float(compute_s) if math.isfinite(float(compute_s)) else 0.0
    return round_trip(rtt_s) / 2.0 + max(c, 0.0)


def delay_estimate(rtt_s: float | None, period: float, *, compute_s: float = 0.0,
                   zoh: float = 0.5) -> float:
    """The telemetry -> actuation look-ahead (s) the NMPC should start from:
    ``state(now + delay_estimate(...))``.

    = :func:`command_delay` (``rtt/2 + compute_s``: the command lands) ``+ zoh * period``: the
    command is then held one control period (zero-order hold), whose effect on the motion is
    that of a delay of half a period (``zoh`` = 0.5); ``zoh`` = 0 starts exactly at the landing
    (right for a controller whose first stage models the hold itself). The telemetry latency is
    not in it: the sample times already place the measurements when they were taken (module
    docstring). Never negative."""
    p = float(period) if math.isfinite(float(period)) and period > 0 else 0.0
    return command_delay(rtt_s, compute_s) + min(max(float(zoh), 0.0), 1.0) * p


# ---------------------------------------------------------------------------------------------
# Tuning
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KalmanTuning:
    """Noise densities and standard deviations of the filter (``estimator.kalman`` keys)."""

    accel_noise: float = 0.3        # m/s^2/sqrt(Hz): white linear acceleration the model misses
    alpha_noise: float = 0.3        # rad/s^2/sqrt(Hz): white angular acceleration
    force_walk: float = 10.0        # N/sqrt(s): random walk of the disturbance forces (the current)
    torque_walk: float = 2.0        # N m/sqrt(s): random walk of the disturbance torques
    unknown_force_walk: float = 50.0   # N/sqrt(s) while the applied wrench is unknown (not flying)
    unknown_torque_walk: float = 5.0   # N m/sqrt(s)
    angle_std: float = 0.005        # rad: ATTITUDE roll, pitch, yaw
    rate_std: float = 0.01          # rad/s: ATTITUDE p, q, r
    position_std: float = 0.02      # m: LOCAL_POSITION_NED x, y (fix noise, drift step, timing)
    depth_std: float = 0.01         # m: LOCAL_POSITION_NED z (pressure sensor)
    velocity_std: float = 0.02      # m/s: LOCAL_POSITION_NED vx, vy, vz
    actuator_lag: float = 0.1       # s: first-order lag of the applied wrench (T200); 0 = none
    timing_std: float = 0.01        # s: uncertainty of when a wrench change acts (latency jitter,
                                    # clock offset): a change d_tau adds (d_tau / M sigma_t)^2 to nu
    gate_probability: float = 0.9999   # chi-square gate per block (angles, rates, position, velocity)
    reinit_after: int = 5           # consecutive rejected samples re-initialise a source (not active)
    history: float = 1.0            # s of posteriors kept for late samples
    max_step: float = 0.02          # s: longest RK4 step of the propagation

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"KalmanTuning.{f.name} = {v!r}: must be a finite number >= 0")
        if not 0.5 < self.gate_probability < 1.0:
            raise ValueError("KalmanTuning.gate_probability must be in (0.5, 1)")
        if not 0.0 < self.max_step <= 0.1 or not self.history > 0:
            raise ValueError("KalmanTuning.max_step must be in (0, 0.1] and history > 0")
        for name in ("angle_std", "rate_std", "position_std", "depth_std", "velocity_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"KalmanTuning.{name} must be > 0")


_TUNING_RANGES: dict[str, tuple[float, float]] = {
    "accel_noise": (0.0, 100.0), "alpha_noise": (0.0, 100.0), "force_walk": (0.0, 1000.0),
    "torque_walk": (0.0, 100.0), "unknown_force_walk": (0.0, 1e4), "unknown_torque_walk": (0.0, 1e3),
    "angle_std": (1e-6, 1.0), "rate_std": (1e-6, 10.0), "position_std": (1e-6, 100.0),
    "depth_std": (1e-6, 10.0), "velocity_std": (1e-6, 10.0), "actuator_lag": (0.0, 2.0),
    "timing_std": (0.0, 1.0),
    "gate_probability": (0.9, 0.999999999), "history": (0.05, 10.0), "max_step": (0.001, 0.1),
}


def parse_tuning(sec: Any) -> KalmanTuning:
    """A :class:`KalmanTuning` from a config section (:class:`companion.config.Section`, e.g.
    ``estimator.kalman`` of companion.yaml): every key optional, each validated (one-line
    ConfigError naming the key)."""
    sec.only(list(_TUNING_RANGES) + ["reinit_after"])
    d = KalmanTuning()
    kw: dict[str, Any] = {k: sec.number(k, lo, hi, getattr(d, k)) for k, (lo, hi) in _TUNING_RANGES.items()}
    kw["reinit_after"] = sec.integer("reinit_after", 1, 1000, d.reinit_after)
    return KalmanTuning(**kw)


# ---------------------------------------------------------------------------------------------
# The model's functions (CasADi, built once per vehicle)
# ---------------------------------------------------------------------------------------------
#: the filter's CasADi functions, by name: (inputs) -> (outputs)
#:   kf_predict (s, P, tau, h, q) -> (s', P'): one RK4 step of the process model and
#:              P' = F P F' + diag(q), F the step's Jacobian
#:   kf_steps   (s, taus, hs) -> s': STEPS_PER_CALL such steps without the covariance (the
#:              state prediction), each with its own wrench (a column of taus) and length
#:   kf_update_attitude (s, P, z, r) -> (s', P', nis): ATTITUDE, six rows; nis per gate block
#:              (angles, rates); the angle residuals wrapped to [-pi, pi]
#:   kf_update_position (s, P, z, r) -> (s', P', nis): LOCAL_POSITION_NED, six rows: position
#:              (x y z) and the NED velocity R(phi, theta, psi) v; blocks (position, velocity)
#:   kf_update_depth    (s, P, z, r) -> (s', P', nis): z only (a held DVL fix); block (depth)
#: Each update is the Kalman update with the Joseph form, y = z - h(s), S = H P H' + diag(r),
#: K = P H' S^-1 (the rows of :data:`_CONSIDER` zeroed), s' = s + K y,
#: P' = (I - K H) P (I - K H)' + K diag(r) K' (symmetrised),
#: nis_b = y_b' S_bb^-1 y_b per block b.
#:   kf_predicts (s, P, taus, hs, qs) -> (s', P'): FUSE_STEPS kf_predict steps in one call,
#:              each with its own wrench, length and noise (a column of taus, hs, qs)
#:   kf_fuse_attitudeN / kf_fuse_positionN / kf_fuse_depthN (s, P, taus, hs, qs, z, r) ->
#:              (s', P', nis), N = 0..FUSE_STEPS: N kf_predict steps, then that update: one
#:              call per sample (a propagation of more than FUSE_STEPS steps starts with
#:              kf_predicts); N is exact, since a step of length 0 would still cost its Jacobian
#: consecutive refused positions that are logged as a WARNING (fewer: INFO)
POSITION_RUN_WARNING = 3
#: steps of kf_steps per call (a step of length 0 is none): the look-ahead in one or two calls
STEPS_PER_CALL = 5
#: covariance steps per kf_predicts / kf_fuse_* call: the propagation from one sample to the
#: next (<= max_step each, cut at wrench events) mostly fits in one, so a sample costs one
#: compiled call instead of one per step and one for the update (issue 26; the filter's time
#: is then mostly the covariance steps' arithmetic, about 10 us each here)
FUSE_STEPS = 4
#: the functions a filter calls (compiled together by :meth:`KalmanEstimator.compile`); the
#: single steps and updates are their parts
CALLED = ("kf_steps", "kf_predicts") + tuple(
    f"kf_fuse_{kind}{n}" for kind in ("attitude", "position", "depth") for n in range(FUSE_STEPS + 1))
FUNCTION_NAMES = ("kf_predict", "kf_update_attitude", "kf_update_position", "kf_update_depth") \
    + CALLED
#: states an update may not move (a Schmidt "consider" update, the Joseph form keeping P
#: consistent): the AHRS says nothing about where the vehicle is or how it translates (position,
#: body velocity, force disturbance), nor the pressure sensor about x and y. Only a correlation
#: the prediction built could move them, and with the position unobserved (held DVL fixes,
#: seconds in STANDBY) that correlation moved x by 11 m in one attitude sample
_CONSIDER = {"kf_update_attitude": (0, 1, 2, 6, 7, 8, 12, 13, 14), "kf_update_depth": (0, 1)}
#: gate blocks of each update: (name, rows of its measurement)
_BLOCKS = {"kf_update_attitude": (("angles", (0, 1, 2)), ("rates", (3, 4, 5))),
           "kf_update_position": (("position", (0, 1, 2)), ("velocity", (3, 4, 5))),
           "kf_update_depth": (("depth", (0,)),)}


@functools.lru_cache(maxsize=8)
def _functions(vehicle: Vehicle) -> dict[str, ca.Function]:
    """The filter's functions for ``vehicle`` (see :data:`FUNCTION_NAMES`), interpreted."""
    f = dynamics(vehicle)
    s = ca.SX.sym("s", NS)
    tau = ca.SX.sym("tau", NU)
    h = ca.SX.sym("h")
    x, d = s[0:NX], s[NX:NS]
    vc = ca.SX.zeros(3)
    u = tau + d
    k1 = f(x, u, vc)
    k2 = f(x + h / 2 * k1, u, vc)
    k3 = f(x + h / 2 * k2, u, vc)
    k4 = f(x + h * k3, u, vc)
    s_next = ca.vertcat(x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), d)
    step_jac = ca.Function("kf_step_jac", [s, tau, h], [s_next, ca.jacobian(s_next, s)])
    out: dict[str, ca.Function] = {}
    # STEPS_PER_CALL steps in one call, each with its own wrench and length (0: no step)
    step = ca.Function("kf_step", [s, tau, h], [s_next])
    taus, hs = ca.SX.sym("taus", NU, STEPS_PER_CALL), ca.SX.sym("hs", STEPS_PER_CALL)
    sk = s
    for k in range(STEPS_PER_CALL):
        sk = step(sk, taus[:, k], hs[k])
    out["kf_steps"] = ca.Function("kf_steps", [s, taus, hs], [sk])
    R = Rzyx(s[3], s[4], s[5])
    meas = {"kf_update_attitude": ca.vertcat(s[3:6], s[9:12]),
            "kf_update_position": ca.vertcat(s[0:3], R @ s[6:9]),
            "kf_update_depth": s[2]}
    m_s, m_P, m_tau, m_h, m_q = (ca.MX.sym("s", NS), ca.MX.sym("P", NS, NS), ca.MX.sym("tau", NU),
                                 ca.MX.sym("h"), ca.MX.sym("q", NS))
    sn, F = step_jac(m_s, m_tau, m_h)
    out["kf_predict"] = ca.Function("kf_predict", [m_s, m_P, m_tau, m_h, m_q],
                                    [sn, ca.mtimes([F, m_P, F.T]) + ca.diag(m_q)])
    for name, hx in meas.items():
        n = hx.shape[0]
        hfun = ca.Function(name + "_h", [s], [hx, ca.jacobian(hx, s)])
        z, r = ca.MX.sym("z", n), ca.MX.sym("r", n)
        hz, H = hfun(m_s)
        y = z - hz
        if name == "kf_update_attitude":      # angle residuals on the circle
            y = ca.vertcat(ca.atan2(ca.sin(y[0:3]), ca.cos(y[0:3])), y[3:6])
        PHt = ca.mtimes(m_P, H.T)
        S = ca.mtimes(H, PHt) + ca.diag(r)
        K = ca.solve(S, PHt.T).T
        fixed = _CONSIDER.get(name, ())
        if fixed:     # a Schmidt "consider" update: these states keep their value (module doc)
            keep = np.ones(NS)
            keep[list(fixed)] = 0.0
            K = ca.mtimes(ca.diag(ca.DM(keep)), K)
        IKH = ca.MX.eye(NS) - ca.mtimes(K, H)
        P1 = ca.mtimes([IKH, m_P, IKH.T]) + ca.mtimes([K, ca.diag(r), K.T])
        nis = [ca.mtimes(y[list(rows)].T, ca.solve(S[list(rows), list(rows)], y[list(rows)]))
               for _, rows in _BLOCKS[name]]
        out[name] = ca.Function(name, [m_s, m_P, z, r],
                                [m_s + ca.mtimes(K, y), 0.5 * (P1 + P1.T), ca.vertcat(*nis)])
    for n in range(FUSE_STEPS + 1):      # n steps (exactly: a step of length 0 still costs)
        b_taus, b_hs = ca.MX.sym("taus", NU, n), ca.MX.sym("hs", n)
        b_qs = ca.MX.sym("qs", NS, n)
        sk, Pk = m_s, m_P
        for k in range(n):
            sk, Pk = out["kf_predict"](sk, Pk, b_taus[:, k], b_hs[k], b_qs[:, k])
        batch = [m_s, m_P, b_taus, b_hs, b_qs]
        if n == FUSE_STEPS:
            out["kf_predicts"] = ca.Function("kf_predicts", batch, [sk, Pk])
        for name, hx in meas.items():
            z, r = ca.MX.sym("z", hx.shape[0]), ca.MX.sym("r", hx.shape[0])
            fused = name.replace("kf_update_", "kf_fuse_") + str(n)
            out[fused] = ca.Function(fused, batch + [z, r], out[name](sk, Pk, z, r))
    return out


@functools.lru_cache(maxsize=8)
def _compiled_functions(vehicle: Vehicle) -> tuple[dict[str, ca.Function], dict]:
    """The :data:`CALLED` functions of :func:`_functions` as compiled C, in one library
    (companion.codegen.compiled_set: cached on disk, interpreted without a compiler). Returns
    (functions, {"compiled", "compile_s"})."""
    every = _functions(vehicle)
    fns, i = compiled_set("kalman", [every[name] for name in CALLED])
    return fns, {"compiled": i["compiled"], "compile_s": i["compile_s"]}


def _wrap(a: np.ndarray | float) -> Any:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# ---------------------------------------------------------------------------------------------
# History records
# ---------------------------------------------------------------------------------------------
@dataclass
class _Input:
    t: float                 # companion time from which it acts on the vehicle
    tau: np.ndarray          # commanded (applied) wrench
    lag0: np.ndarray         # the lagged wrench at t
    known: bool
    jump: np.ndarray | None = None   # velocity variance added when it starts (timing uncertainty)


@dataclass
class _Sample:
    t: float
    kind: str                # "attitude" | "position"
    z: np.ndarray
    rows: np.ndarray         # which of the 6 measurement components are fused


#: the time of an input or a posterior (the key their time-ordered lists are searched by)
_at = attrgetter("t")


def _decay(inp: _Input, t: float, T: float) -> float:
    """How much of the step from ``inp.lag0`` to ``inp.tau`` is still to come at ``t``: the
    thrusters' first-order lag ``T`` > 0 from ``inp.t``."""
    return math.exp(-max(t - inp.t, 0.0) / T)


@dataclass
class _Post:
    t: float
    s: np.ndarray
    P: np.ndarray
    sample: _Sample | None   # the sample this posterior fused (None: the initial one)


@dataclass
class _SourceStats:
    fused: int = 0
    rejected: int = 0
    run: int = 0                         # consecutive rejected samples
    last_t: float = -math.inf            # stamp of the last fused sample
    initialised: bool = False
    held: int = 0                        # repeated DVL fixes (position only)
    last_raw: np.ndarray | None = None


#: while active, consecutive rejected ATTITUDE samples after which the attitude is taken from
#: them: fused once per 50 ms tick (TickBatch), two are 0.1 s, well inside telemetry.stale_after
#: (0.3 s) with 150 ms of link latency already spent; one alone is still refused as an outlier
ACTIVE_ATTITUDE_REINIT = 2


class TickBatch:
    """The samples of one control tick that the filter fuses: what a tick-rate filter needs.

    ATTITUDE arrives at 50 Hz and LOCAL_POSITION_NED too, but between two 20 Hz ticks only the
    latest attitude adds much (ArduSub's AHRS output is already filtered) and a held DVL fix
    repeats x, y and the velocity (only z, the pressure sensor, is new). Fusing every sample
    costs a predict and an update each (~5 per tick); a batch keeps, in time order:

    - the latest ATTITUDE;
    - every LOCAL_POSITION_NED that shows a new fix (x, y or the velocity changed from the
      previous message received), at the stamp of the first message showing it;
    - the latest LOCAL_POSITION_NED after them, when it is a repeat (its z).

    Pure: fed with the samples as they arrive (already accepted by the trust boundary), emptied
    by :meth:`flush` once per tick.
    """

    def __init__(self) -> None:
        self._att: tuple[float, np.ndarray] | None = None
        self._fixes: list[tuple[float, np.ndarray]] = []
        self._repeat: tuple[float, np.ndarray] | None = None
        self._last_raw: np.ndarray | None = None

    def attitude(self, t: float, vals: Any) -> None:
        self._att = (float(t), np.asarray(vals, dtype=float).copy())

    def position(self, t: float, vals: Any) -> None:
        z = np.asarray(vals, dtype=float).copy()
        new = self._last_raw is None or not held_fix(self._last_raw, z)
        self._last_raw = z
        if new:
            self._fixes.append((float(t), z))
            self._repeat = None
        else:
            self._repeat = (float(t), z)

    def flush(self) -> list[tuple[float, str, np.ndarray]]:
        """(t, "attitude" | "position", values) to fuse, in time order; the batch is emptied."""
        out = [(t, "position", z) for t, z in self._fixes]
        if self._repeat is not None:
            out.append((self._repeat[0], "position", self._repeat[1]))
        if self._att is not None:
            out.append((self._att[0], "attitude", self._att[1]))
        self._att, self._fixes, self._repeat = None, [], None
        out.sort(key=lambda e: e[0])
        return out

    def fuse_into(self, kf: KalmanEstimator) -> None:
        """Fuse :meth:`flush` into ``kf`` in time order."""
        for t, kind, z in self.flush():
            (kf.on_attitude if kind == "attitude" else kf.on_position)(t, z)


@dataclass
class KalmanEstimator:
    """The 18-state filter of the module docstring for ``vehicle``.

    ``cfg``: a :class:`KalmanTuning`, or any object with a ``kalman`` attribute holding one (the
    companion's config once it carries the section), or None for the defaults.
    """

    vehicle: Vehicle
    cfg: Any = None
    active: bool = False
    reasons: dict[str, int] = field(default_factory=dict)
    replays: int = 0                     # late samples / wrench events that re-fused the history

    def __post_init__(self) -> None:
        c = self.cfg
        if c is None:
            c = KalmanTuning()
        elif not isinstance(c, KalmanTuning):
            c = getattr(c, "kalman", None) or KalmanTuning()
        self.tuning: KalmanTuning = c
        self._use(_functions(self.vehicle))
        self.build_info: dict = {"compiled": False, "compile_s": 0.0}
        self._M = np.diag(self.vehicle.M_RB + self.vehicle.M_A)
        tc = self.tuning
        self._gate = {k: float(chi2.ppf(tc.gate_probability, n))
                      for k, n in (("angles", 3), ("rates", 3), ("position", 3), ("velocity", 3),
                                   ("depth", 1), ("horizontal", 2))}
        self._R_att = np.array([tc.angle_std] * 3 + [tc.rate_std] * 3) ** 2
        #: prior variances: pose, velocities, disturbance forces (N^2) and torques
        self._P0 = np.array([100.0] * 3 + [1.0] * 3 + [4.0] * 3 + [4.0] * 3 + [100.0] * 3 + [1.0] * 3)
        self._R_pos = np.array([tc.position_std] * 2 + [tc.depth_std] + [tc.velocity_std] * 3) ** 2
        # the process noise per second (known / unknown wrench) and its pose part per h^3 / 3
        a, al = tc.accel_noise ** 2, tc.alpha_noise ** 2
        self._q_rates = {
            known: np.array([0.0] * 6 + [a] * 3 + [al] * 3
                            + [(tc.force_walk if known else tc.unknown_force_walk) ** 2] * 3
                            + [(tc.torque_walk if known else tc.unknown_torque_walk) ** 2] * 3)
            for known in (False, True)}
        self._q_cube = np.array([a] * 3 + [al] * 3 + [0.0] * 12)
        self.reset()

    # -- the model's code -----------------------------------------------------------------------
    def _use(self, fns: dict[str, ca.Function]) -> None:
        self._fn = {name: FastCall(fns[name]) for name in CALLED}

    def compile(self) -> dict:
        """Use the compiled functions (compiling them on a first run, else from the disk cache;
        interpreted without a compiler); the same numbers, about ten times faster. Call it where
        a compile may take its time (the controller's build), not in a tick. Returns
        {"compiled", "compile_s"}."""
        fns, info = _compiled_functions(self.vehicle)
        self._use(fns)
        self.build_info = dict(info)
        return self.build_info

    # -- lifecycle ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (a new link, a reboot of the vehicle, the trust boundary re-seeded)."""
        self.s = np.zeros(NS)
        self.P = np.diag(self._P0)
        self.t = -math.inf
        self._posts: list[_Post] = []
        self._inputs: list[_Input] = []
        self.att = _SourceStats()
        self.pos = _SourceStats()

    @property
    def ready(self) -> bool:
        """Both sources have initialised the state."""
        return self.att.initialised and self.pos.initialised

    @property
    def rejected(self) -> int:
        return self.att.rejected + self.pos.rejected

    def ages(self, now: float) -> tuple[float, float]:
        """(attitude, position) seconds from the stamp of the last *fused* sample to ``now``; inf
        before one. A source whose samples the gate keeps refusing ages here, not in the store."""
        return (max(now - self.att.last_t, 0.0), max(now - self.pos.last_t, 0.0))

    # -- inputs -------------------------------------------------------------------------------
    def _lagged(self, inp: _Input, t: float) -> np.ndarray:
        T = self.tuning.actuator_lag
        if T <= 0:
            return inp.tau
        return inp.tau + (inp.lag0 - inp.tau) * _decay(inp, t, T)

    def _mean_wrenches(self, chunk: list[tuple[float, float, _Input | None]], out: np.ndarray) -> None:
        """The lagged wrench averaged over each step ``[a, b]`` of ``chunk`` (no event inside;
        at ``a`` for an empty step) into the rows of ``out``; zero while unknown. The steps of
        one input in one product: ``tau + (lag0 - tau) e`` with ``e`` the lag's mean decay."""
        T = self.tuning.actuator_lag
        n, k = len(chunk), 0
        while k < n:
            inp, j = chunk[k][2], k + 1
            while j < n and chunk[j][2] is inp:
                j += 1
            if inp is None or not inp.known:
                out[k:j] = 0.0
            elif T <= 0:
                out[k:j] = inp.tau
            else:
                e = np.empty(j - k)
                for m in range(k, j):
                    a, b = chunk[m][0], chunk[m][1]
                    e[m - k] = _decay(inp, a, T) if b <= a else \
                        T / (b - a) * (math.exp(-(a - inp.t) / T) - math.exp(-(b - inp.t) / T))
                out[k:j] = inp.tau + np.multiply.outer(e, inp.lag0 - inp.tau)
            k = j

    def on_wrench(self, t_local: float, tau: Any, delay: float = 0.0) -> None:
        """The wrench (6,) the companion commanded at ``t_local`` (saturated, as applied: e.g.
        the ``delivered`` wrench of ``Allocator.wrench_to_pwm``), acting on the vehicle from
        ``t_local + delay`` (:func:`command_delay`) until the next call. ``tau`` None: the
        wrench is unknown from then on (not flying: the pilot or ArduSub has the thrusters); the
        disturbance state then absorbs it with the ``unknown_*_walk`` densities.
        A non-finite wrench counts as unknown."""
        t = float(t_local) + max(float(delay), 0.0)
        if not math.isfinite(t):
            return
        known = tau is not None
        w = np.zeros(6)
        if known:
            w = np.asarray(tau, dtype=float).reshape(-1)
            if w.shape != (6,) or not np.isfinite(w).all():
                known, w = False, np.zeros(6)
        if self._inputs:
            last = self._inputs[-1]
            t = max(t, last.t)             # events stay in time order
            if last.known == known and np.array_equal(last.tau, w):
                return                     # nothing changed
            if last.t == t:
                self._inputs.pop()
        prev = self._inputs[-1] if self._inputs else None
        # after an unknown stretch the thrusters' state is unknown: start from the command
        lag0 = self._lagged(prev, t) if prev is not None and prev.known and known else w.copy()
        jump = None
        if known and prev is not None and prev.known:
            jump = ((w - prev.tau) / self._M * self.tuning.timing_std) ** 2
        self._inputs.append(_Input(t, w, lag0, known, jump))
        if t < self.t - 1e-9:              # it acted before the latest fused sample: fuse again
            self._replay_from(t)
        self._prune()

    def _input_at(self, t: float) -> tuple[int, _Input | None]:
        i = bisect_right(self._inputs, t, key=_at) - 1
        return i, (self._inputs[i] if i >= 0 else None)

    # -- propagation ------------------------------------------------------------------------------
    def _segments(self, t0: float, t1: float) -> list[tuple[float, float, _Input | None]]:
        """[t0, t1] cut at wrench events and into steps <= max_step."""
        out: list[tuple[float, float, _Input | None]] = []
        i, inp = self._input_at(t0)
        a = t0
        while a < t1 - 1e-12:
            nxt = self._inputs[i + 1].t if i + 1 < len(self._inputs) else math.inf
            end = min(t1, nxt)
            n = max(1, math.ceil((end - a) / self.tuning.max_step - 1e-9))
            h = (end - a) / n
            for k in range(n):
                out.append((a + k * h, a + (k + 1) * h, inp))
            a = end
            if end >= nxt:
                i += 1
                inp = self._inputs[i]
        return out

    def _fill(self, fn: FastCall, chunk: list[tuple[float, float, _Input | None]]) -> None:
        """The wrench, length and noise of each step of ``chunk`` into ``fn``'s batch inputs
        (taus, hs, qs: one column per step, column-major). The process noise of a step of ``h``
        s: the velocities' and the disturbance's random walks (known or unknown wrench), the
        velocity noise integrated into the pose (first order): ``rate h + cube h^3 / 3``."""
        n = len(chunk)
        taus = fn.args[2].reshape(n, NU)
        qs = fn.args[4].reshape(n, NS)
        hs = fn.args[3]
        rates = self._q_rates
        # h^3 by libm's pow, step by step: numpy's SIMD power differs in the last bit (AVX-512:
        # 5 % of values), which moved three campaign rows
        cubes = np.empty((n, 1))
        for k, (a, b, inp) in enumerate(chunk):
            hs[k] = h = b - a
            cubes[k] = h ** 3
            qs[k] = rates[inp is not None and inp.known]
        self._mean_wrenches(chunk, taus)
        # the noise of every step at once
        qs *= hs[:n, None]
        qs += self._q_cube * cubes / 3
        for k, (a, _b, inp) in enumerate(chunk):
            if inp is not None and inp.jump is not None and a == inp.t:
                qs[k, 6:12] += inp.jump   # the change may act a little earlier or later

    def _propagate(self, s: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """The state alone from t0 to t1 under the applied wrenches, STEPS_PER_CALL steps a call
        (the covariance goes with a sample: :meth:`_step`)."""
        segs = self._segments(t0, t1)
        fn = self._fn["kf_steps"]
        taus, hs = fn.args[1].reshape(STEPS_PER_CALL, NU), fn.args[2]   # column-major
        for c in range(0, len(segs), STEPS_PER_CALL):
            chunk = segs[c:c + STEPS_PER_CALL]
            hs[:] = 0.0
            for k, (a, b, _inp) in enumerate(chunk):
                hs[k] = b - a
            self._mean_wrenches(chunk, taus)
            fn.args[0][:] = s
            fn()
            s = fn.res[0].copy()
        if not np.isfinite(s).all():
            raise FloatingPointError("estimator propagation diverged")
        return s

    def _predicts(self, s: np.ndarray, P: np.ndarray, segs: list) -> tuple[np.ndarray, np.ndarray]:
        """(s, P) over ``segs``, a whole number of FUSE_STEPS steps, FUSE_STEPS a call."""
        fn = self._fn["kf_predicts"]
        for c in range(0, len(segs), FUSE_STEPS):
            self._fill(fn, segs[c:c + FUSE_STEPS])
            fn.args[0][:] = s
            fn.args[1][:] = P.ravel(order="F")
            fn()
            s = fn.res[0].copy()
            P = fn.res[1].reshape(NS, NS, order="F").copy()
        if not np.isfinite(s).all():
            raise FloatingPointError("estimator propagation diverged")
        return s, P

    # -- measurements ------------------------------------------------------------------------------
    def _step(self, smp: _Sample, gate: bool) -> tuple[np.ndarray, np.ndarray, str]:
        """The filter from (self.s, self.P) at self.t propagated to ``smp.t`` and updated with
        ``smp`` (:data:`FUNCTION_NAMES`: the last FUSE_STEPS steps and the update in one call);
        with ``gate``, a block whose NIS is above its chi-square bound refuses the whole sample:
        (s, P, reason), s and P then meaningless."""
        segs = self._segments(self.t, smp.t)
        head = max(0, len(segs) - FUSE_STEPS)
        head += (-head) % FUSE_STEPS if head else 0        # whole kf_predicts calls first
        s, P = self.s, self.P
        if head:
            s, P = self._predicts(s, P, segs[:head])
        if smp.kind == "attitude":
            name, z, r = "kf_update_attitude", smp.z, self._R_att
        elif smp.rows.size == 6:
            name, z, r = "kf_update_position", smp.z, self._R_pos
        else:
            name, z, r = "kf_update_depth", smp.z[2:3], self._R_pos[2:3]
        fn = self._fn[f"{name.replace('update', 'fuse')}{len(segs) - head}"]
        self._fill(fn, segs[head:])
        fn.args[0][:] = s
        fn.args[1][:] = P.ravel(order="F")
        fn.args[5][:] = z
        fn.args[6][:] = r
        fn()
        if not np.isfinite(fn.res[0]).all():
            raise FloatingPointError("estimator propagation diverged")
        if gate:
            for (block, _rows), nis in zip(_BLOCKS[name], fn.res[2]):
                if not nis <= self._gate[block]:
                    return s, P, f"{smp.kind} {block} innovation"
        return fn.res[0].copy(), fn.res[1].reshape(NS, NS, order="F").copy(), ""

    def _init_source(self, smp: _Sample, reinit: bool = False) -> None:
        """Take a sample as it is for its source's states (first sample, or a re-initialisation)."""
        s, P = self.s, self.P
        if smp.kind == "attitude":
            idx = _ATT
            s[idx] = smp.z
            var = self._R_att
        else:
            idx = [0, 1, 2, 6, 7, 8]
            R = Rzyx(float(s[3]), float(s[4]), float(s[5]))
            s[0:3] = smp.z[:3]
            s[6:9] = R.T @ smp.z[3:6]
            var = self._R_pos
        if reinit:
            # after a jump the velocities and the disturbance are uncertain again (their
            # covariance back to the prior), but only the disturbance that drives this source's
            # states is forgotten: the torques for the attitude, the forces for the position. An
            # attitude re-initialised while engaged in a current keeps the force the current
            # exerts (zeroing it lost the position for good in the campaign's realistic runs
            # above ~0.35 m/s); keeping the velocities' covariance as well made the filter
            # overconfident on ideal sensors (campaign runs with solver failures at once)
            rest = [i for i in range(6, NS) if i not in idx]
            P[rest, :] = 0.0
            P[:, rest] = 0.0
            P[rest, rest] = self._P0[rest]
            s[list(range(15, 18)) if smp.kind == "attitude" else list(range(12, 15))] = 0.0
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        P[idx, idx] = var
        src = self.att if smp.kind == "attitude" else self.pos
        src.initialised, src.run = True, 0
        src.last_t = max(src.last_t, smp.t)
        self.t = max(self.t, smp.t)
        # the history before it no longer applies
        self._posts = [_Post(self.t, self.s.copy(), self.P.copy(), None)]

    def _fuse(self, smp: _Sample) -> bool:
        src = self.att if smp.kind == "attitude" else self.pos
        if not src.initialised:
            self._init_source(smp)
            log.info("estimator: %s initialised", smp.kind)
            return True
        if smp.t < self.t - 1e-12:
            ok = self._late(smp)
        else:
            s, P, why = self._step(smp, gate=True)
            ok = not why
            if ok:
                self.s, self.P, self.t = s, P, smp.t
                self._posts.append(_Post(smp.t, s.copy(), P.copy(), smp))
            else:
                self._count(src, why)
        if ok:
            src.fused += 1
            src.run = 0
            src.last_t = max(src.last_t, smp.t)
        elif (src.run >= self.tuning.reinit_after and not self.active) or \
                (self.active and smp.kind == "attitude" and src.run >= ACTIVE_ATTITUDE_REINIT):
            # the attitude: routine on a slow link (the AHRS is believed); the position: a jump
            log.log(logging.INFO if smp.kind == "attitude" else logging.WARNING,
                    "estimator: %d %s samples rejected in a row%s: re-initialised from them",
                    src.run, smp.kind, ": the model lost the attitude" if self.active else "")
            self._init_source(smp, reinit=True)
            ok = True
        self._prune()
        return ok

    def _count(self, src: _SourceStats, why: str) -> None:
        src.rejected += 1
        src.run += 1
        self.reasons[why] = self.reasons.get(why, 0) + 1
        # a statistical gate refuses some genuine samples by design (1 in 10^4, more while the
        # model is off, e.g. the first second of a mission): single ones are routine (INFO);
        # positions refused POSITION_RUN_WARNING times in a row are what can end in "stale
        # telemetry", and are a WARNING
        persistent = src is self.pos and src.run == POSITION_RUN_WARNING
        if src.rejected <= 5 or src.rejected % 100 == 0 or persistent:
            log.log(logging.WARNING if persistent else logging.INFO,
                    "estimator: sample rejected (%s), %d so far%s", why, src.rejected,
                    f", {src.run} positions in a row" if persistent else "")

    def _restore_before(self, t: float) -> list[_Sample] | None:
        """Restore the latest posterior at or before ``t``; return the samples fused after it
        (None: ``t`` is older than the history)."""
        k = bisect_right(self._posts, t, key=_at) - 1
        if k < 0:
            return None
        post = self._posts[k]
        later = [p.sample for p in self._posts[k + 1:] if p.sample is not None]
        del self._posts[k + 1:]
        self.s, self.P, self.t = post.s.copy(), post.P.copy(), post.t
        return later

    def _refuse(self, samples: list[_Sample]) -> None:
        for smp in samples:
            s, P, _ = self._step(smp, gate=False)
            self.s, self.P, self.t = s, P, smp.t
            self._posts.append(_Post(smp.t, s.copy(), P.copy(), smp))

    def _late(self, smp: _Sample) -> bool:
        src = self.att if smp.kind == "attitude" else self.pos
        keep = (self.s, self.P, self.t, list(self._posts))
        later = self._restore_before(smp.t)
        if later is None:
            self.s, self.P, self.t, self._posts = keep
            self._count(src, f"{smp.kind} older than the history")
            return False
        s, P, why = self._step(smp, gate=True)
        if why:
            self.s, self.P, self.t, self._posts = keep
            self._count(src, why)
            return False
        self.s, self.P, self.t = s, P, smp.t
        self._posts.append(_Post(smp.t, s.copy(), P.copy(), smp))
        self._refuse(later)
        self.replays += 1
        return True

    def _replay_from(self, t: float) -> None:
        later = self._restore_before(t)
        if later is None:           # older than the history: restart from the oldest posterior
            if not self._posts:
                return
            later = self._restore_before(self._posts[0].t) or []
        self._refuse(later)
        self.replays += 1

    def _prune(self) -> None:
        horizon = self.t - self.tuning.history
        k = bisect_right(self._posts, horizon, key=_at) - 1
        if k > 0:
            del self._posts[:k]
        if self._posts:
            oldest = self._posts[0].t
            i, _ = self._input_at(oldest)
            if i > 0:
                del self._inputs[:i]

    def on_attitude(self, t_local: float, vals: Any) -> bool:
        """An accepted ATTITUDE sample ``[roll, pitch, yaw, p, q, r]`` measured at ``t_local``
        (its vehicle stamp on the companion clock). Returns whether it was fused (or initialised
        the attitude); a rejection is counted in :attr:`reasons`."""
        z = np.asarray(vals, dtype=float).reshape(-1)
        if z.shape != (6,) or not np.isfinite(z).all() or not math.isfinite(float(t_local)):
            self._count(self.att, "attitude not finite")
            return False
        return self._fuse(_Sample(float(t_local), "attitude", z, np.arange(6)))

    def on_position(self, t_local: float, vals: Any) -> bool:
        """An accepted LOCAL_POSITION_NED sample ``[x, y, z, vx, vy, vz]`` (NED) measured at
        ``t_local``. A repeat of the previous sample's x, y and velocity (a held DVL fix) fuses
        only z. Returns whether it was fused."""
        z = np.asarray(vals, dtype=float).reshape(-1)
        if z.shape != (6,) or not np.isfinite(z).all() or not math.isfinite(float(t_local)):
            self._count(self.pos, "position not finite")
            return False
        prev = self.pos.last_raw
        self.pos.last_raw = z.copy()
        rows = np.arange(6)
        if prev is not None and self.pos.initialised and held_fix(prev, z):
            self.pos.held += 1
            rows = np.array([2])
        return self._fuse(_Sample(float(t_local), "position", z, rows))

    # -- outputs ----------------------------------------------------------------------------------
    def state(self, t_local: float) -> np.ndarray:
        """The 12-state ``[x y z phi theta psi u v w p q r]`` at ``t_local`` (companion clock):
        the estimate propagated with the applied wrenches (and the last one held, lagged, past
        the latest), psi wrapped to [-pi, pi). Before any sample: zeros; before both sources:
        the initialised parts. A time before the latest fused sample starts from the posterior
        before it (no smoothing)."""
        t = float(t_local)
        if not math.isfinite(self.t) or not math.isfinite(t):
            x = self.s[:NX].copy()
        elif t >= self.t - 1e-9:           # (within a nanosecond: the latest fused sample)
            x = self._propagate(self.s, self.t, max(t, self.t))[:NX]
        else:
            k = bisect_right(self._posts, t, key=_at) - 1
            post = self._posts[k] if k >= 0 else None
            x = (self.s if post is None else self._propagate(post.s, post.t, t))[:NX].copy()
        x = np.array(x, dtype=float)
        x[5] = float(_wrap(x[5]))
        return x

    @property
    def disturbance(self) -> np.ndarray:
        """The disturbance wrench estimate ``d`` (6,) at the latest fused sample (body, N, N m)."""
        return self.s[NX:].copy()

    def correct_actuation(self, phantom: Any) -> bool:
        """Part of the wrench this filter was told acted never did: ``phantom`` (6,), body, N
        and N m, e.g. a thruster found dead, whose commanded thrust was in every wrench fed
        (:meth:`on_wrench`). ``d`` absorbed it as ``-phantom``; once the wrench fed no longer
        holds it, that part of ``d`` is a disturbance that is not there. So it is moved out at
        once, ``d += phantom``, in the current estimate and in the history that a late sample
        re-fuses from, instead of being unlearned at the disturbance's random-walk rate (while
        the L1 compensated it twice over). Non-finite or mis-shaped input is ignored (False)."""
        d = np.asarray(phantom, dtype=float).ravel()
        if d.shape != (6,) or not np.isfinite(d).all():
            return False
        self.s[NX:] += d
        for post in self._posts:
            post.s[NX:] += d
        return True

    def covariance(self) -> np.ndarray:
        """The 18 x 18 covariance at the latest fused sample."""
        return self.P.copy()
