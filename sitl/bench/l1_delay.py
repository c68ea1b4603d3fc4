"""``rov-bench l1-delay``: is the L1 + NMPC loop stable through the link delay? (issue 22, item 3)

A linear check, per axis, of the loop the companion flies with the Kalman filter on
(``docs/l1-delay.md`` gives the argument; this bench gives its numbers). Each axis of the
vehicle (:func:`companion.model.load_vehicle`, linearised at hover by the Jacobian of
:func:`companion.model.dynamics`: mass + added mass ``M``, linear damping ``D``, restoring
stiffness ``k``; the axes decouple there, the bench reports the largest coupling it drops) is
the scalar plant::

    p_dot = v,   M_t v_dot = -D_t v - k p + f + sigma,   lag f_dot = u(t - T) - f

with the truth's ``M_t = (1 + e) M``, ``D_t = (1 + e) D`` (model error ``e``), the thrusters'
first-order lag ``lag`` (:class:`companion.estimation.kalman.KalmanTuning` ``actuator_lag``)
and the command ``u`` held over each control tick ``Ts`` and acting ``T`` later (one way).
Everything is integrated exactly (matrix exponential) at the fine step ``h`` = 5 ms; the
controller runs every ``Ts / h`` steps. Per tick ``k`` (at ``t_k``), as the companion does:

1. the sample: position and velocity measured at ``t_k - T - telemetry`` (the link's way
   plus ArduSub's 30 ms of telemetry latency);
2. the filter (:mod:`companion.estimation.kalman`, steady state): its posterior at the
   previous sample's time is propagated on the nominal model ``(p, v, f, d)`` (``d``: the
   disturbance, a random walk) over one tick with the stored commands, each believed to act
   ``T_b`` after it was sent (``T_b = T`` or ``T +- 25 ms``, the lag replayed), and corrected
   by the sample with the steady-state Kalman gain of that model (one sample per tick; noise
   densities and standard deviations of ``KalmanTuning``);
3. the prediction to ``t_k + lookahead``, ``lookahead = delay_estimate(2 T_b, Ts)`` (= ``T_b +
   Ts / 2``), with the stored commands and the last one held (``KalmanEstimator.state``);
4. the NMPC, replaced by the LQR of its cost (unconstrained, its Riccati terminal cost makes
   the horizon infinite): ``tau_b = -K [p, v]`` on the prediction, ``K`` from
   ``scipy.linalg.solve_discrete_are`` on the RK4 step of the nominal ``(p, v)`` model at
   ``nmpc.dt`` with ``Q = diag(Q1, 0)``, ``R = Q2 / tau_max^2`` (preset ``realtime``);
5. the L1 (eqs. 22-31, :mod:`companion.control.l1`), one of the variants below, and
   ``u_k = tau_b + tau_L1`` (no saturation: a small-signal check).

Variants (:data:`VARIANTS`):

- ``nmpc``: no L1 (``tau_L1 = 0``);
- ``l1_bounded``: ``sigma_hat = d_hat`` (the filter's disturbance at the sample), then eq. (29)
  ``tau_L1(k) = a tau_L1(k-1) - (1 - a) sigma_hat(k)``, ``a = exp(-omega Ts)``, with
  ``omega = delay_bandwidth(omega_co, compensation_delay(2 T_b, Ts), delay_phase)``;
- ``l1_fixed``: the same at ``omega = omega_co`` (no bound);
- ``l1_onesample``: the old law: the unbiased one-sample estimate (the eliminated form of
  eqs. 24-28 with the first-order hold, :mod:`companion.control.l1`)
  ``sigma_hat(k) = M (V(k) - V(k-1)) / Ts - (u(k-1) - D V(k-1) - k P(k-1))`` on the filter's
  look-ahead state ``(P, V)``, at ``omega_co``;
- ``open`` (not swept; for the tests): no controller at all, ``u = 0``.

The state at a tick is the plant at ``t_k``, the plant at the previous ticks (the samples are
taken from it, propagated with the true commands), the commands sent, the filter's posterior,
``tau_L1`` and the last prediction: every map above is linear in it, so one tick is a matrix
(the monodromy matrix of the periodic fine-step system) and the loop is stable iff its
spectral radius is < 1. Its dominant eigenvalue ``lambda`` also gives the mode that grows
(``angle(lambda) / (2 pi Ts)`` Hz).

The sweep: one-way delay 0 to ``--max-delay`` ms in ``--step`` ms; cases (:data:`CASES`): model
error ``e`` in {-0.4, 0, +0.4} with the right timing, and at ``e = 0`` the commands believed
25 ms early or late. Output: the worst radius over the cases per delay (a table), the first
delay with radius >= 1 per variant, axis and case, where the delay-bounded L1 loses stability
before the NMPC alone the largest ``delay_phase`` that would keep the NMPC's margin
(:func:`phase_advice`), and ``--json FILE`` (``{"rows": [...], "first_unstable": [...],
"phase_advice": [...], ...}``). Numbers only: nothing is asserted here.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from companion.ui import cliargs
from sitl.bench import json_safe

__all__ = ["HELP", "Axis", "Case", "Timing", "Loop", "VARIANTS", "SWEPT", "CASES", "AXES",
           "axes_from_vehicle", "lqr_gain", "kalman_gain", "bandwidth", "build_loop",
           "spectral_radius", "sweep", "first_unstable", "phase_advice", "table", "unstable_table", "write_json",
           "add_arguments", "run", "H", "TELEMETRY_MS", "TIMING_ERROR_MS", "MODEL_ERRORS"]

HELP = ("linear check of the L1 + NMPC loop through the link delay, per axis: spectral radius of "
        "the one-tick closed loop (plant, thruster lag, delays, Kalman filter with its "
        "disturbance state, LQR for the NMPC, L1 variants) vs one-way delay 0-250 ms; table, JSON")

H = 0.005                 #: s, the fine step of the plant and the delays
TELEMETRY_MS = 30         #: ms of telemetry latency added to the link's way for the samples
TIMING_ERROR_MS = 25      #: ms: the commands believed this much early / late
MODEL_ERRORS = (-0.4, 0.0, 0.4)
PERIOD = 0.05             #: s, the companion's control tick (config/companion.yaml loop.rate_hz 20)
MAX_DELAY_MS, STEP_MS = 250, 5
#: the companion's working range, one way (link.max_rtt 0.4 s round trip)
WORKING_MS = 200

VARIANTS = ("open", "nmpc", "l1_bounded", "l1_fixed", "l1_onesample")
SWEPT = VARIANTS[1:]      #: the variants the bench sweeps
AXES = ("surge", "sway", "heave", "roll", "pitch", "yaw")
DEFAULT_AXES = ("surge", "sway", "heave", "yaw")


@dataclass(frozen=True)
class Axis:
    """One axis linearised at hover: ``M v_dot = -D v - k p + tau`` (``M``, ``D`` > 0, ``k`` >= 0),
    and the filter's noise for it (``KalmanTuning``): white acceleration density ``accel``
    (per sqrt(Hz)), the disturbance's random walk ``walk`` (per sqrt(s)), the position's and the
    velocity's standard deviations."""

    name: str
    M: float
    D: float
    k: float
    accel: float
    walk: float
    pos_std: float
    vel_std: float


@dataclass(frozen=True)
class Timing:
    """Delays of one loop in fine steps ``h``: the command's way (``cmd``), the samples' age
    (``meas``), the delay the filter believes for the commands (``believed``) and the
    look-ahead (``ahead``); and the control tick in fine steps (``n``)."""

    cmd: int
    meas: int
    believed: int
    ahead: int
    n: int


@dataclass(frozen=True)
class Case:
    """A model error ``e`` (truth = (1 + e) x the model's mass and damping) and a timing error
    (ms) of the delay the filter believes for the commands."""

    model_error: float = 0.0
    timing_error_ms: int = 0

    @property
    def label(self) -> str:
        if self.timing_error_ms:
            return f"dt{self.timing_error_ms:+d}ms"
        return f"e{self.model_error:+.1f}" if self.model_error else "nominal"


CASES = tuple([Case(e, 0) for e in MODEL_ERRORS]
              + [Case(0.0, -TIMING_ERROR_MS), Case(0.0, TIMING_ERROR_MS)])


@dataclass
class Loop:
    """One tick of the closed loop: ``z(k+1) = A z(k)``; ``slices`` names the parts of ``z``
    (``x``: plant p, v, f at t_k; ``xh``: the plant at t_{k-1}, ..., t_{k-Q}; ``u``: the commands
    u_{k-1}, ..., u_{k-K}; ``kf``: the filter's posterior p, v, f, d; ``tl``: tau_L1; ``xp``:
    the last prediction p, v). ``omega``: the L1 bandwidth used (0 without L1)."""

    A: np.ndarray
    slices: dict[str, slice]
    timing: Timing
    omega: float


# ---------------------------------------------------------------------------------------------
# The vehicle's axes
# ---------------------------------------------------------------------------------------------
def axes_from_vehicle(vehicle=None, tuning=None) -> tuple[dict[str, Axis], float]:
    """The six axes at hover from the Jacobian of the model (eq. 13 at ``x = 0``, ``tau = 0``,
    ``v_c = 0``) and the filter's tuning; also the largest coupling between axes the
    decoupling drops (the off-diagonal entries of ``M dnu_dot/dx`` and ``M dnu_dot/dtau``
    relative to the diagonal ones; 0 at hover for the shipped vehicle)."""
    import casadi as ca

    from companion.estimation.kalman import KalmanTuning
    from companion.model import NX, NU, dynamics, load_vehicle

    v = load_vehicle() if vehicle is None else vehicle
    tn = KalmanTuning() if tuning is None else tuning
    f = dynamics(v)
    x, tau, vc = ca.SX.sym("x", NX), ca.SX.sym("tau", NU), ca.SX.sym("vc", 3)
    out = f(x, tau, vc)
    jx = ca.Function("jx", [x, tau, vc], [ca.jacobian(out, x), ca.jacobian(out, tau)])
    Jx, Ju = (np.array(m) for m in jx(np.zeros(NX), np.zeros(NU), np.zeros(3)))
    axes, coupling = {}, 0.0
    for i, name in enumerate(AXES):
        row = 6 + i
        M = 1.0 / Ju[row, i]
        D = -Jx[row, 6 + i] * M
        k = -Jx[row, i] * M
        scale = max(abs(D), abs(k), 1.0)
        off_x = np.delete(Jx[row] * M, [i, 6 + i])
        off_u = np.delete(Ju[row] * M, [i])
        coupling = max(coupling, float(np.max(np.abs(off_x))) / scale, float(np.max(np.abs(off_u))))
        linear = i < 3
        pos_std = (tn.depth_std if i == 2 else tn.position_std) if linear else tn.angle_std
        axes[name] = Axis(name, float(M), float(D), float(k),
                          tn.accel_noise if linear else tn.alpha_noise,
                          tn.force_walk if linear else tn.torque_walk,
                          pos_std, tn.velocity_std if linear else tn.rate_std)
    return axes, coupling


# ---------------------------------------------------------------------------------------------
# Gains
# ---------------------------------------------------------------------------------------------
def _zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``x_dot = A x + B u`` with ``u`` held over ``dt``."""
    return _zoh_cached(tuple(map(tuple, A)), tuple(B), dt)


@functools.lru_cache(maxsize=256)
def _zoh_cached(A: tuple, B: tuple, dt: float) -> tuple[np.ndarray, np.ndarray]:
    A, B = np.array(A), np.array(B)
    n = A.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n] = A, B
    e = expm(big * dt)
    return e[:n, :n], e[:n, n]


def _powers(Ad: np.ndarray, Bd: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ad^j`` (j = 0..L) and ``Ad^j Bd`` (j = 0..L-1), stacked; cached on the arrays' bytes."""
    key = (Ad.tobytes(), Bd.tobytes())
    got = _POWERS.get(key)
    if got is None or len(got[1]) < L:
        n = max(L, 64)
        powers = [np.eye(Ad.shape[0])]
        for _ in range(n):
            powers.append(powers[-1] @ Ad)
        got = (np.array(powers), np.array([p @ Bd for p in powers[:n]]))
        _POWERS[key] = got
    return got


_POWERS: dict[tuple[bytes, bytes], tuple[np.ndarray, np.ndarray]] = {}


@functools.lru_cache(maxsize=64)
def lqr_gain(axis: Axis, dt: float, q1: float, r: float) -> np.ndarray:
    """The LQR gain ``K`` (2,) of ``tau = -K [p, v]`` for the NMPC's cost ``Q1 p^2 + R tau^2``
    (``Q = diag(Q1, 0)``, ``R = Q2 / tau_max^2``; eqs. 14-18 with the Riccati terminal cost) on
    the RK4 step (eq. 12) of the nominal model at the shooting interval ``dt``."""
    A = np.array([[0.0, 1.0], [-axis.k / axis.M, -axis.D / axis.M]])
    B = np.array([[0.0], [1.0 / axis.M]])
    Ad, Bd = np.eye(2), np.zeros((2, 1))
    term, bterm = np.eye(2), B * dt
    for i in range(1, 5):                  # RK4 of a linear system: the 4th-order Taylor step
        term = term @ (A * dt) / i
        Ad = Ad + term
        Bd = Bd + bterm
        bterm = (A * dt) @ bterm / (i + 1)
    Q = np.diag([q1, 0.0])
    P = solve_discrete_are(Ad, Bd, Q, np.array([[r]]))
    return np.linalg.solve(r + Bd.T @ P @ Bd, Bd.T @ P @ Ad).ravel()


@functools.lru_cache(maxsize=64)
def kalman_gain(axis: Axis, ts: float) -> np.ndarray:
    """The steady-state Kalman gain (4, 2) on ``(p, v, f, d)`` for one sample of ``(p, v)`` per
    ``ts``: from the DARE of the ``(p, v, d)`` model (``f`` is known: the commands through the
    lag, no noise), white acceleration ``accel`` and the random walk ``walk`` discretised exactly
    (Van Loan); the ``f`` row is zero."""
    A = np.array([[0.0, 1.0, 0.0], [-axis.k / axis.M, -axis.D / axis.M, 1.0 / axis.M],
                  [0.0, 0.0, 0.0]])
    Qc = np.diag([0.0, axis.accel ** 2, axis.walk ** 2])
    n = 3
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n], big[:n, n:], big[n:, n:] = -A, Qc, A.T
    e = expm(big * ts)
    F = e[n:, n:].T
    Qd = F @ e[:n, n:]
    Qd = 0.5 * (Qd + Qd.T)
    Hm = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = np.diag([axis.pos_std ** 2, axis.vel_std ** 2])
    P = solve_discrete_are(F.T, Hm.T, Qd, R)
    K3 = P @ Hm.T @ np.linalg.inv(Hm @ P @ Hm.T + R)
    K = np.zeros((4, 2))
    K[[0, 1, 3]] = K3
    return K


def bandwidth(omega_co: float, believed_one_way: float, period: float, delay_phase: float) -> float:
    """The companion's L1 bandwidth at a link it measures as ``2 believed_one_way`` round trip:
    ``delay_bandwidth(omega_co, compensation_delay(rtt, period), delay_phase)``
    (:mod:`companion.control.l1`)."""
    from companion.control.l1 import delay_bandwidth
    try:
        from companion.control.l1 import compensation_delay
    except ImportError:                    # the delay as l1.py's module doc defines it
        def compensation_delay(rtt: float, p: float) -> float:
            return max(rtt, 0.0) + max(p, 0.0)
    d = compensation_delay(2.0 * believed_one_way, period)
    return float(delay_bandwidth([omega_co], d, delay_phase)[0])


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def _steps(ms: float, what: str) -> int:
    n = round(ms / (H * 1e3))
    if n < 0 or abs(n * H * 1e3 - ms) > 1e-9:
        raise ValueError(f"{what} = {ms:g} ms: must be a whole multiple of {H * 1e3:g} ms, >= 0")
    return n


def _ceil_div(a: int, b: int) -> int:
    return -((-a) // b)


def build_loop(axis: Axis, variant: str, delay_ms: float, *, case: Case = Case(),
               period: float = PERIOD, lag: float = 0.1, telemetry_ms: float = TELEMETRY_MS,
               nmpc_dt: float = PERIOD, q1: float = 20.0, r: float = 20.0 / 50.0 ** 2,
               omega_co: float = 2.0, delay_phase: float = 0.5) -> Loop:
    """The one-tick matrix of the closed loop of one axis (module doc) at the one-way delay
    ``delay_ms``; ``case``: the truth's model error and the filter's timing error."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)})")
    if not lag > 0:
        raise ValueError(f"actuator lag must be > 0 s, got {lag}")
    n = round(period / H)
    if n < 1 or abs(n * H - period) > 1e-12:
        raise ValueError(f"period {period} s: must be a whole multiple of h = {H} s")
    Lc = _steps(delay_ms, "delay")
    Lm = Lc + _steps(telemetry_ms, "telemetry latency")
    Lb = max(Lc + round(case.timing_error_ms / (H * 1e3)), 0)
    believed = Lb * H
    La = round((believed + period / 2.0) / H)   # companion.estimation.kalman.delay_estimate
    timing = Timing(Lc, Lm, Lb, La, n)

    e = case.model_error
    Mt, Dt = axis.M * (1 + e), axis.D * (1 + e)
    At = np.array([[0.0, 1.0, 0.0], [-axis.k / Mt, -Dt / Mt, 1.0 / Mt], [0.0, 0.0, -1.0 / lag]])
    Adt, Bdt = _zoh(At, np.array([0.0, 0.0, 1.0 / lag]), H)
    M, D = axis.M, axis.D
    An = np.array([[0.0, 1.0, 0.0, 0.0], [-axis.k / M, -D / M, 1.0 / M, 1.0 / M],
                   [0.0, 0.0, -1.0 / lag, 0.0], [0.0, 0.0, 0.0, 0.0]])
    Adn, Bdn = _zoh(An, np.array([0.0, 0.0, 1.0 / lag, 0.0]), H)
    Kkf = kalman_gain(axis, period)
    controlled = variant != "open"
    Klqr = lqr_gain(axis, nmpc_dt, q1, r) if controlled else np.zeros(2)
    with_l1 = variant.startswith("l1_")
    omega = 0.0
    if with_l1:
        omega = bandwidth(omega_co, believed, period, delay_phase) if variant == "l1_bounded" else omega_co
    a = math.exp(-omega * period)

    # the layout of z(k)
    Q = _ceil_div(Lm, n)
    K = max(Q + _ceil_div(Lc, n), _ceil_div(n + Lm + Lb, n), _ceil_div(Lc, n), 1)
    sizes = (("x", 3), ("xh", 3 * Q), ("u", K), ("kf", 4), ("tl", 1), ("xp", 2))
    slices, at = {}, 0
    for name, size in sizes:
        slices[name] = slice(at, at + size)
        at += size
    nz = at
    I = np.eye(nz)

    def part(name: str) -> np.ndarray:
        return I[slices[name]]

    u_col = slices["u"].start - 1          # the column of u_{k-m} is u_col + m (m >= 1)

    def propagate(Ad: np.ndarray, Bd: np.ndarray, base: np.ndarray, ms: list[int],
                  now: np.ndarray | None = None) -> np.ndarray:
        """``base`` (rows over z(k)) stepped ``len(ms)`` fine steps, step i driven by the command
        sent ``ms[i]`` ticks ago (0: this tick's, the row ``now``): ``Ad^L base + sum_i
        Ad^(L-1-i) Bd u_{k-ms[i]}``."""
        L = len(ms)
        if L == 0:
            return base.copy()
        powers, coefs = _powers(Ad, Bd, L)
        out = powers[L] @ base
        m = np.asarray(ms)
        c = coefs[L - 1::-1]                # row i: Ad^(L-1-i) Bd
        if np.any(m == 0):
            assert now is not None
            out += np.outer(c[m == 0].sum(axis=0), now)
        keep = m > 0
        assert np.all(m[keep] <= K), (ms, K)
        cols = u_col + m[keep]
        for r in range(out.shape[0]):
            out[r] += np.bincount(cols, weights=c[keep, r], minlength=nz)
        return out

    # 1. the sample at t_k - (T + telemetry): the plant Q ticks ago, with the true commands
    if Lm == 0:
        y = part("x")
    else:
        y = propagate(Adt, Bdt, part("xh")[3 * (Q - 1):3 * Q],
                      [Q - (i - Lc) // n for i in range(Q * n - Lm)])
    y = y[:2]
    # 2. the filter: one tick on the sample timeline with the commands as believed, then the sample
    prior = propagate(Adn, Bdn, part("kf"), [-((i - n - Lm - Lb) // n) for i in range(n)])
    post = prior + Kkf @ (y - prior[:2])
    # 3. the prediction to t_k + lookahead (the last command held)
    pred = propagate(Adn, Bdn, post, [max(1, -((i - Lm - Lb) // n)) for i in range(Lm + La)])
    # 4. the L1 (eq. 29 on sigma_hat)
    tl_prev = part("tl")
    if variant == "l1_onesample":
        xp_prev = part("xp")
        sigma = (M * (pred[1:2] - xp_prev[1:2]) / period
                 - (I[u_col + 1][None, :] - D * xp_prev[1:2] - axis.k * xp_prev[0:1]))
    else:
        sigma = post[3:4]
    tl = a * tl_prev - (1.0 - a) * sigma if with_l1 else np.zeros((1, nz))
    # 5. the command
    u = -(Klqr[None, :] @ pred[:2]) + tl if controlled else np.zeros((1, nz))
    # 6. the plant over the tick
    x = propagate(Adt, Bdt, part("x"), [-((j - Lc) // n) for j in range(n)], u[0])
    # 7. z(k+1)
    A = np.zeros((nz, nz))
    A[slices["x"]] = x
    if Q:
        xh = slices["xh"]
        A[xh.start:xh.start + 3] = part("x")
        A[xh.start + 3:xh.stop] = part("xh")[:3 * (Q - 1)]
    us = slices["u"]
    A[us.start] = u[0]
    A[us.start + 1:us.stop] = part("u")[:K - 1]
    A[slices["kf"]] = post
    A[slices["tl"]] = tl
    A[slices["xp"]] = pred[:2]
    return Loop(A, slices, timing, omega)


def spectral_radius(loop: Loop, period: float = PERIOD) -> tuple[float, float]:
    """The spectral radius of the one-tick matrix and the frequency (Hz) of its dominant
    eigenvalue ``angle(lambda) / (2 pi Ts)`` (0 for a real one)."""
    ev = np.linalg.eigvals(loop.A)
    i = int(np.argmax(np.abs(ev)))
    return float(abs(ev[i])), float(abs(np.angle(ev[i])) / (2.0 * math.pi * period))


# ---------------------------------------------------------------------------------------------
# The sweep
# ---------------------------------------------------------------------------------------------
def sweep(axes: Sequence[Axis], delays_ms: Sequence[int], *, variants: Sequence[str] = SWEPT,
          cases: Sequence[Case] = CASES, **kw: Any) -> list[dict[str, Any]]:
    """One row per axis x variant x case x delay: the spectral radius and the dominant mode."""
    rows = []
    for axis in axes:
        for variant in variants:
            for case in cases:
                for d in delays_ms:
                    loop = build_loop(axis, variant, d, case=case, **kw)
                    rho, hz = spectral_radius(loop, kw.get("period", PERIOD))
                    rows.append({"axis": axis.name, "variant": variant, "case": case.label,
                                 "model_error": case.model_error,
                                 "timing_error_ms": case.timing_error_ms, "delay_ms": d,
                                 "spectral_radius": rho, "mode_hz": hz, "omega": loop.omega})
    return rows


def first_unstable(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per axis x variant x case: the first delay with spectral radius >= 1 (None: stable over
    the sweep), the radius and mode there, and the largest radius within the working range."""
    out: dict[tuple, dict[str, Any]] = {}
    for r in rows:
        key = (r["axis"], r["variant"], r["case"])
        o = out.setdefault(key, {"axis": r["axis"], "variant": r["variant"], "case": r["case"],
                                 "first_unstable_ms": None, "radius_there": None, "mode_hz": None,
                                 "max_radius_working_range": 0.0})
        if r["delay_ms"] <= WORKING_MS:
            o["max_radius_working_range"] = max(o["max_radius_working_range"], r["spectral_radius"])
        if o["first_unstable_ms"] is None and r["spectral_radius"] >= 1.0:
            o["first_unstable_ms"] = r["delay_ms"]
            o["radius_there"] = r["spectral_radius"]
            o["mode_hz"] = r["mode_hz"]
    return list(out.values())


def phase_advice(axis: Axis, summary: list[dict[str, Any]], delays_ms: Sequence[int], *,
                 delay_phase: float, cases: Sequence[Case] = CASES, iterations: int = 10,
                 **kw: Any) -> list[dict[str, Any]]:
    """Per case of ``axis`` where the delay-bounded L1 loses stability at a swept delay at which
    the NMPC alone is still stable: the largest ``delay_phase`` (bisection in (0, delay_phase],
    ``iterations`` halvings, rounded down to 0.001 rad) at which it is stable at every swept
    delay where the NMPC alone is; None if no positive value is (the L1 is then not the cause).
    Cases where the L1 costs nothing are left out."""
    by = {(s["variant"], s["case"]): s for s in summary if s["axis"] == axis.name}
    out = []
    for case in cases:
        n_first = by[("nmpc", case.label)]["first_unstable_ms"]
        b_first = by[("l1_bounded", case.label)]["first_unstable_ms"]
        if b_first is None or (n_first is not None and n_first <= b_first):
            continue
        check = [d for d in delays_ms if d >= b_first and (n_first is None or d < n_first)]

        def stable(phase: float) -> bool:
            return all(spectral_radius(build_loop(axis, "l1_bounded", d, case=case,
                                                  delay_phase=phase, **kw),
                                       kw.get("period", PERIOD))[0] < 1.0 for d in check)

        lo, hi = 0.0, delay_phase
        if stable(1e-3):
            lo = 1e-3
            for _ in range(iterations):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if stable(mid) else (lo, mid)
        out.append({"axis": axis.name, "case": case.label, "nmpc_first_unstable_ms": n_first,
                    "bounded_first_unstable_ms": b_first,
                    "delay_phase_keeping_nmpc_margin": math.floor(lo * 1e3) / 1e3 if lo > 0 else None})
    return out


def table(rows: list[dict[str, Any]], axes: Sequence[str], variants: Sequence[str]) -> str:
    """Delay vs the worst spectral radius over the cases, one column per variant and axis."""
    worst: dict[tuple, float] = {}
    for r in rows:
        key = (r["delay_ms"], r["variant"], r["axis"])
        worst[key] = max(worst.get(key, 0.0), r["spectral_radius"])
    short = {"nmpc": "nmpc", "l1_bounded": "bound", "l1_fixed": "fixed", "l1_onesample": "1samp"}
    cols = [(v, a) for v in variants for a in axes]
    head = "delay ms " + " ".join(f"{short.get(v, v)[:5] + '/' + a[:4]:>10s}" for v, a in cols)
    lines = [head]
    for d in sorted({r["delay_ms"] for r in rows}):
        cells = []
        for v, a in cols:
            rho = worst.get((d, v, a), math.nan)
            cells.append(f"{rho:>9.4f}{'*' if rho >= 1.0 else ' '}")
        lines.append(f"{d:>8d} " + " ".join(cells))
    return "\n".join(lines)


def unstable_table(summary: list[dict[str, Any]], cases: Sequence[Case]) -> str:
    """Per variant and axis, the first unstable delay (ms) per case ('-': stable over the sweep)."""
    by = {(s["variant"], s["axis"], s["case"]): s for s in summary}
    pairs = list(dict.fromkeys((s["variant"], s["axis"]) for s in summary))
    labels = [c.label for c in cases]
    lines = [f"{'variant':<13s} {'axis':<6s} " + " ".join(f"{lab:>12s}" for lab in labels)]
    for v, a in pairs:
        cells = []
        for lab in labels:
            s = by.get((v, a, lab))
            if s is None or s["first_unstable_ms"] is None:
                cells.append(f"{'-':>12s}")
            else:
                cells.append(f"{s['first_unstable_ms']:>5d} ({s['mode_hz']:.1f}Hz)")
        lines.append(f"{v:<13s} {a:<6s} " + " ".join(cells))
    return "\n".join(lines)


def write_json(path: Path, rows: list[dict[str, Any]], **extra: Any) -> None:
    """``{"rows": [...], **extra}``; non-finite numbers are written as null."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe({"rows": rows, **extra}), indent=2) + "\n")


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/l1_delay.json", metavar="FILE",
                   help="write the results here (default out/bench/l1_delay.json)")
    p.add_argument("--max-delay", type=cliargs.int_in(0, 1000, "a delay in ms"), default=MAX_DELAY_MS,
                   metavar="MS", help=f"sweep the one-way delay up to this, ms (default {MAX_DELAY_MS})")
    p.add_argument("--step", type=_step_ms, default=STEP_MS, metavar="MS",
                   help=f"the sweep's step, ms, a multiple of {H * 1e3:g} (default {STEP_MS})")
    p.add_argument("--axes", nargs="+", choices=AXES, default=list(DEFAULT_AXES), metavar="AXIS",
                   help=cliargs.choices_help("axes", AXES, list(DEFAULT_AXES)))
    p.add_argument("--delay-phase", type=cliargs.float_in(0.01, math.pi / 2, " rad"), default=None,
                   metavar="RAD", help="the L1's delay_phase (default: the preset's l1.delay_phase)")
    p.add_argument("--preset", default="realtime", choices=cliargs.preset_names(), metavar="NAME",
                   help=cliargs.choices_help("controller preset (Q1, Q2, tau_max, nmpc.dt, l1)",
                                             cliargs.preset_names(), "realtime"))


def _step_ms(text: str) -> int:
    v = cliargs.int_in(5, 1000, "a step in ms")(text)
    if v % round(H * 1e3):
        raise argparse.ArgumentTypeError(f"{text}: must be a multiple of {H * 1e3:g} ms")
    return v


def run(args: argparse.Namespace) -> int:
    from companion.control.controller import load_controller_config
    from companion.estimation.kalman import KalmanTuning

    cfg = load_controller_config(preset=args.preset)
    tuning = KalmanTuning()
    axes_all, coupling = axes_from_vehicle(tuning=tuning)
    idx = {a: i for i, a in enumerate(AXES)}
    axes = [axes_all[a] for a in dict.fromkeys(args.axes)]
    phase = cfg.l1.delay_phase if args.delay_phase is None else args.delay_phase
    nm = cfg.nmpc
    R = np.diag(nm.R)
    delays = list(range(0, args.max_delay + 1, args.step))
    print(f"rov-bench l1-delay: preset {args.preset}, axes {', '.join(a.name for a in axes)}, "
          f"one-way delay 0-{delays[-1]} ms in {args.step} ms, h = {H * 1e3:g} ms, "
          f"tick {PERIOD * 1e3:g} ms, telemetry +{TELEMETRY_MS} ms, lag {tuning.actuator_lag:g} s, "
          f"delay_phase {phase:g} rad", flush=True)
    t0 = time.monotonic()
    kw = {a.name: dict(period=PERIOD, lag=tuning.actuator_lag, nmpc_dt=nm.dt,
                       q1=float(nm.Q1[idx[a.name]]), r=float(R[idx[a.name]]),
                       omega_co=float(cfg.l1.omega_co[idx[a.name]])) for a in axes}
    rows = []
    for a in axes:
        rows += sweep([a], delays, delay_phase=phase, **kw[a.name])
    summary = first_unstable(rows)
    advice = []
    for a in axes:
        advice += phase_advice(a, summary, delays, delay_phase=phase, **kw[a.name])
    wall = time.monotonic() - t0
    names = [a.name for a in axes]
    print("\nspectral radius of the one-tick loop, worst over the cases "
          f"({', '.join(c.label for c in CASES)}); * = unstable")
    print(table(rows, names, SWEPT))
    print("\nfirst one-way delay (ms) with spectral radius >= 1, and the mode that grows there")
    print(unstable_table(summary, CASES))
    bounded = [s for s in summary if s["variant"] == "l1_bounded"]
    worst = max(bounded, key=lambda s: s["max_radius_working_range"])
    print(f"\nl1_bounded within 0-{WORKING_MS} ms: largest radius {worst['max_radius_working_range']:.4f} "
          f"({worst['axis']}, {worst['case']})")
    unstable_nmpc = sorted({(s["axis"], s["case"]) for s in summary if s["variant"] == "nmpc"
                            and s["first_unstable_ms"] is not None and s["first_unstable_ms"] <= WORKING_MS})
    if unstable_nmpc:
        print(f"the NMPC alone (no L1) is already unstable within 0-{WORKING_MS} ms in: "
              + ", ".join(f"{a} {c}" for a, c in unstable_nmpc) + " (no delay_phase helps there)")
    if advice:
        print(f"delay_phase at which l1_bounded is stable wherever the NMPC alone is (now {phase:g} rad):")
        for v in advice:
            got = v["delay_phase_keeping_nmpc_margin"]
            print(f"  {v['axis']} {v['case']}: loses at {v['bounded_first_unstable_ms']} ms, the NMPC "
                  f"alone at {v['nmpc_first_unstable_ms'] if v['nmpc_first_unstable_ms'] is not None else '-'}"
                  f" ms: delay_phase <= {got if got is not None else 'none found'}")
    else:
        print(f"l1_bounded (delay_phase {phase:g} rad) is stable at every swept delay where the NMPC alone is")
    needed = [v["delay_phase_keeping_nmpc_margin"] for v in advice if v["delay_phase_keeping_nmpc_margin"]]
    print(f"axes decoupled at hover (largest dropped coupling {coupling:.1e}); {len(rows)} loops in {wall:.1f} s")
    write_json(args.json, rows, first_unstable=summary, phase_advice=advice,
               delay_phase_keeping_nmpc_margin=min(needed) if needed else None,
               preset=args.preset, delay_phase=phase,
               axes={a.name: dataclasses.asdict(a) for a in axes}, cases=[dataclasses.asdict(c) for c in CASES],
               h_s=H, period_s=PERIOD, telemetry_ms=TELEMETRY_MS, actuator_lag_s=tuning.actuator_lag,
               working_range_ms=WORKING_MS, dropped_coupling=coupling, wall_s=round(wall, 2))
    print(f"wrote {args.json}")
    return 0
