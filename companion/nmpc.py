"""The NMPC of eqs. (14)-(18): multiple shooting over the RK4 model, solved to convergence.

Optimal control problem at each solve, with nodes ``k = 0..N`` spaced ``dt`` apart::

    min   sum_{k<N} |eta_k - eta_R,k|^2_Q1 + |tau_k - tau_R,k|^2_R + |dtau_k|^2_Rd
          + |x_N - x_R,N|^2_Q3
    s.t.  x_0 = x(t),  x_{k+1} = F_RK4(x_k, tau_k, 0)        (eq. 12, the controller's model)
          |tau_i| <= tau_max                                 (eqs. 35-36)
          x_lo <= x_k <= x_hi                                (optional state bounds)
          |dtau_k| <= dtau_max, dtau_k = tau_k - tau_{k-1}    (optional, delta-tau form)

- ``Q1`` (6x6, diagonal) weighs the pose error, ``eta = [x y z phi theta psi]``.
- ``R`` is ``Q2``, in one of two units (``input_weight_units``): ``newton`` uses Q2 on tau in N
  and N m as printed; ``normalised`` uses Q2 on tau / tau_max, i.e. ``R = Q2 / tau_max^2``
  (paper-notes: Q2 = 20 I on raw newtons leaves the vehicle barely willing to move).
- ``tau_R`` is zero (``input_cost: absolute``, the paper's ``|tau|^2_Q2``) or the inverse-dynamics
  feed-forward along the reference (``input_cost: feedforward``): the cost then penalises only
  the wrench beyond what the model needs to follow the reference, which removes the lag that the
  paper's cost builds in.
- The delta-tau form (``delta_tau``; the abstract's "control increments") adds ``Rd`` on the
  increments ``tau_k - tau_{k-1}``, ``tau_{-1}`` the last applied tau_b, and optionally bounds
  them. Optimising over increments or over inputs with a cost on their differences is the same
  problem under a fixed linear change of variables; the inputs are kept as the variables so that
  the box of eqs. (35)-(36) stays a simple bound.
- ``Q3`` (12x12) is the solution ``P`` of the discrete algebraic Riccati equation of the model's
  RK4 linearisation at hover (x = 0, tau = 0) with stage weights ``blkdiag(Q1, 0)`` and ``R``
  (:func:`scipy.linalg.solve_discrete_are`): the infinite-horizon LQR cost-to-go, which is also
  the solution of the Lyapunov equation ``(A-BK)' P (A-BK) - P = -(Q + K' R K)`` for the LQR
  gain ``K`` (the paper's "Lyapunov" terminal weight). It is scaled by ``terminal_scale``.

The solver sits behind :class:`NMPC`, which owns the warm start (the last plan shifted by the
time since it was computed) and the bookkeeping; a backend only solves one OCP. ``solver:
ipopt`` (:class:`IpoptBackend`) is the full-convergence reference; a real-time-iteration backend
(issue 7) registers in :data:`BACKENDS` under its own name with the same two methods.

A solve that fails, does not converge or returns non-finite numbers comes back with
``ok=False``: its tau is not to be applied (see :meth:`NMPC.fallback`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import scipy.linalg

from companion.config import Section
from companion.model import NU, NX, Vehicle, rk4

__all__ = ["NMPCConfig", "NMPCResult", "NMPC", "OCP", "IpoptBackend", "BACKENDS",
           "parse_nmpc_config", "riccati_terminal"]

NETA = 6  #: pose size
STATE_NAMES = ["x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r"]


@dataclass(frozen=True)
class NMPCConfig:
    """Validated NMPC settings (one preset of ``config/controller.yaml``)."""

    solver: str = "ipopt"
    N: int = 20
    dt: float = 0.05
    substeps: int = 1                           # RK4 steps per shooting interval
    Q1: tuple[float, ...] = (20.0,) * 6
    Q2: tuple[float, ...] = (20.0,) * 6
    input_weight_units: str = "normalised"      # normalised | newton
    input_cost: str = "absolute"                # absolute | feedforward
    terminal: str = "riccati"                   # riccati | none
    terminal_scale: float = 1.0
    tau_max: tuple[float, ...] = (50.0,) * 6
    delta_tau: bool = False
    Rd: tuple[float, ...] = (0.0,) * 6          # increment weight, same units as Q2
    dtau_max: tuple[float, ...] | None = None   # N, N m per interval
    state_lo: tuple[float, ...] | None = None
    state_hi: tuple[float, ...] | None = None
    max_iter: int = 100
    tol: float = 1e-6
    max_cpu_time: float = 1.0

    @property
    def R(self) -> np.ndarray:
        """The input weight on tau in N and N m (diagonal)."""
        return np.diag(self._in_newton(self.Q2))

    @property
    def Rd_newton(self) -> np.ndarray:
        return np.diag(self._in_newton(self.Rd))

    def _in_newton(self, w: tuple[float, ...]) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        if self.input_weight_units == "normalised":
            return w / np.asarray(self.tau_max) ** 2
        return w


_BIG = 1e6


def parse_nmpc_config(sec: Section, solvers: list[str] | None = None) -> NMPCConfig:
    """Read the ``nmpc`` section of a preset; every field is checked (one-line ConfigError)."""
    solvers = solvers or list(BACKENDS)
    sec.only(["solver", "N", "dt", "substeps", "Q1", "Q2", "input_weight_units", "input_cost", "terminal",
              "terminal_scale", "tau_max", "delta_tau", "Rd", "dtau_max", "state_bounds",
              "max_iter", "tol", "max_cpu_time"])
    state_lo = state_hi = None
    if sec.has("state_bounds") and sec.data["state_bounds"] is not None:
        sb = sec.section("state_bounds")
        sb.only(STATE_NAMES)
        lo, hi = np.full(NX, -np.inf), np.full(NX, np.inf)
        for name in sb.keys():
            a, b = sb.vector(name, 2, -_BIG, _BIG)
            if a >= b:
                raise sb.fail(name, f"= {[a, b]}: must be [lo, hi] with lo < hi")
            i = STATE_NAMES.index(name)
            lo[i], hi[i] = a, b
        state_lo, state_hi = tuple(lo), tuple(hi)
    dtau_max = None
    if sec.has("dtau_max") and sec.data["dtau_max"] is not None:
        dtau_max = tuple(sec.vector("dtau_max", NU, 1e-6, 1e4))
    return NMPCConfig(
        solver=sec.choice("solver", solvers, "ipopt"),
        N=sec.integer("N", 1, 200),
        dt=sec.number("dt", 0.0, 2.0, lo_open=True),
        substeps=sec.integer("substeps", 1, 100, 1),
        Q1=tuple(sec.vector("Q1", NETA, 0.0, 1e6)),
        Q2=tuple(sec.vector("Q2", NU, 0.0, 1e6)),
        input_weight_units=sec.choice("input_weight_units", ["normalised", "newton"]),
        input_cost=sec.choice("input_cost", ["absolute", "feedforward"]),
        terminal=sec.choice("terminal", ["riccati", "none"], "riccati"),
        terminal_scale=sec.number("terminal_scale", 0.0, 1e6, 1.0),
        tau_max=tuple(sec.vector("tau_max", NU, 1e-3, 1e4)),
        delta_tau=sec.boolean("delta_tau", False),
        Rd=tuple(sec.vector("Rd", NU, 0.0, 1e6, [0.0] * NU)),
        dtau_max=dtau_max,
        state_lo=state_lo,
        state_hi=state_hi,
        max_iter=sec.integer("max_iter", 1, 10000, 100),
        tol=sec.number("tol", 0.0, 1.0, 1e-6, lo_open=True),
        max_cpu_time=sec.number("max_cpu_time", 0.0, 60.0, 1.0, lo_open=True),
    )


def shooting_step(vehicle: Vehicle, cfg: NMPCConfig) -> ca.Function:
    """x_{k+1} = F(x_k, tau_k, v_c): ``substeps`` RK4 steps of dt / substeps (eq. 12)."""
    step = rk4(vehicle, cfg.dt / cfg.substeps)
    if cfg.substeps == 1:
        return step
    x, tau, v_c = ca.MX.sym("x", NX), ca.MX.sym("tau", NU), ca.MX.sym("v_c", 3)
    xn = x
    for _ in range(cfg.substeps):
        xn = step(xn, tau, v_c)
    return ca.Function("F", [x, tau, v_c], [xn], ["x", "tau", "v_c"], ["x_next"])


def riccati_terminal(vehicle: Vehicle, cfg: NMPCConfig) -> np.ndarray:
    """Q3 = P of the DARE for the RK4 linearisation at hover (x = 0, tau = 0), see module doc."""
    F = shooting_step(vehicle, cfg)
    x, u = ca.MX.sym("x", NX), ca.MX.sym("u", NU)
    xn = F(x, u, ca.DM.zeros(3))
    jac = ca.Function("hover_lin", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)])
    A, B = (np.array(m) for m in jac(np.zeros(NX), np.zeros(NU)))
    Q = np.zeros((NX, NX))
    Q[:NETA, :NETA] = np.diag(cfg.Q1)
    Q[NETA:, NETA:] = 1e-9 * np.eye(NU)   # keeps the DARE numerically well posed
    R = cfg.R + 1e-12 * np.eye(NU)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return 0.5 * (P + P.T)


@dataclass
class NMPCResult:
    """One NMPC solve: ``tau`` is the first input of the plan (apply only when ``ok``)."""

    tau: np.ndarray
    ok: bool
    status: str
    solve_ms: float
    iterations: int = 0
    cost: float = math.nan
    X: np.ndarray | None = None    # (N+1, 12) planned states
    U: np.ndarray | None = None    # (N, 6) planned inputs


class OCP:
    """The symbolic OCP of the module doc for one vehicle model and config (solver-agnostic).

    Decision vector ``w = [vec(X) (12 (N+1)); vec(U) (6 N)]`` (column-major, node by node);
    parameter ``p = [x0 (12); vec(X_R) (12 (N+1)); vec(tau_R) (6 N); tau_prev (6)]``.
    """

    def __init__(self, vehicle: Vehicle, cfg: NMPCConfig) -> None:
        self.vehicle = vehicle
        self.cfg = cfg
        N = cfg.N
        self.N = N
        self.F = shooting_step(vehicle, cfg)
        self.nw = NX * (N + 1) + NU * N
        self.np = NX + NX * (N + 1) + NU * N + NU
        self.Q3 = (cfg.terminal_scale * riccati_terminal(vehicle, cfg)
                   if cfg.terminal == "riccati" else np.zeros((NX, NX)))

        w = ca.MX.sym("w", self.nw)
        p = ca.MX.sym("p", self.np)
        X = ca.reshape(w[: NX * (N + 1)], NX, N + 1)
        U = ca.reshape(w[NX * (N + 1):], NU, N)
        x0 = p[:NX]
        o = NX
        XR = ca.reshape(p[o: o + NX * (N + 1)], NX, N + 1)
        o += NX * (N + 1)
        UR = ca.reshape(p[o: o + NU * N], NU, N)
        o += NU * N
        u_prev = p[o: o + NU]

        Q1 = ca.DM(np.diag(cfg.Q1))
        R = ca.DM(cfg.R)
        E = X[:NETA, :N] - XR[:NETA, :N]
        DU = U - UR
        J = ca.sum2(ca.sum1(E * (Q1 @ E))) + ca.sum2(ca.sum1(DU * (R @ DU)))
        eN = X[:, N] - XR[:, N]
        J += ca.bilin(ca.DM(self.Q3), eN, eN)
        dU = U - ca.horzcat(u_prev, U[:, : N - 1])
        if cfg.delta_tau:
            Rd = ca.DM(cfg.Rd_newton)
            J += ca.sum2(ca.sum1(dU * (Rd @ dU)))

        Xnext = self.F.map(N)(X[:, :N], U, ca.DM.zeros(3, N))
        g = [X[:, 0] - x0, ca.vec(X[:, 1:] - Xnext)]
        lbg = [np.zeros(NX * (N + 1))]
        ubg = [np.zeros(NX * (N + 1))]
        if cfg.delta_tau and cfg.dtau_max is not None:
            g.append(ca.vec(dU))
            lim = np.tile(cfg.dtau_max, N)
            lbg.append(-lim)
            ubg.append(lim)
        self.w, self.p, self.J = w, p, J
        self.g = ca.vertcat(*g)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        xlo = np.full(NX, -np.inf) if cfg.state_lo is None else np.array(cfg.state_lo)
        xhi = np.full(NX, np.inf) if cfg.state_hi is None else np.array(cfg.state_hi)
        tmax = np.array(cfg.tau_max)
        self.lbw = np.concatenate([np.tile(xlo, N + 1), np.tile(-tmax, N)])
        self.ubw = np.concatenate([np.tile(xhi, N + 1), np.tile(tmax, N)])
        # x_0 is fixed by an equality; leave it unbounded so that a measured state outside the
        # state bounds does not make the problem infeasible.
        self.lbw[:NX] = -np.inf
        self.ubw[:NX] = np.inf

    def params(self, x0: np.ndarray, x_ref: np.ndarray, tau_ref: np.ndarray,
               tau_prev: np.ndarray) -> np.ndarray:
        return np.concatenate([x0, x_ref.ravel(), tau_ref.ravel(), tau_prev])

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 12), U (N, 6)) from a decision vector."""
        N = self.N
        X = w[: NX * (N + 1)].reshape(N + 1, NX)
        U = w[NX * (N + 1):].reshape(N, NU)
        return X, U

    def join(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.concatenate([X.ravel(), U.ravel()])


@dataclass
class BackendResult:
    w: np.ndarray
    lam_w: np.ndarray | None
    lam_g: np.ndarray | None
    ok: bool
    status: str
    iterations: int
    cost: float


class IpoptBackend:
    """Full-convergence solve with IPOPT (quiet), warm-started with primal and dual guesses."""

    name = "ipopt"

    def __init__(self, ocp: OCP) -> None:
        cfg = ocp.cfg
        self.ocp = ocp
        opts = {
            "expand": True,
            "print_time": False,
            "error_on_fail": False,
            # IPOPT's trial steps may leave the model's domain (e.g. theta near 90 deg in an
            # RK4 stage); it backtracks by itself, so the evaluation warnings are noise.
            "show_eval_warnings": False,
            "ipopt": {
                "print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol,
                "max_cpu_time": cfg.max_cpu_time, "acceptable_tol": max(cfg.tol, 1e-4),
                "mu_strategy": "adaptive",
            },
        }
        nlp = {"x": ocp.w, "p": ocp.p, "f": ocp.J, "g": ocp.g}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)

    def solve(self, p: np.ndarray, w0: np.ndarray, lam_w: np.ndarray | None,
              lam_g: np.ndarray | None) -> BackendResult:
        ocp = self.ocp
        args = dict(x0=w0, p=p, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        if lam_w is not None and lam_g is not None:
            args.update(lam_x0=lam_w, lam_g0=lam_g)
        sol = self.solver(**args)
        st = self.solver.stats()
        return BackendResult(
            w=np.array(sol["x"]).ravel(), lam_w=np.array(sol["lam_x"]).ravel(),
            lam_g=np.array(sol["lam_g"]).ravel(), ok=bool(st.get("success", False)),
            status=str(st.get("return_status", "unknown")),
            iterations=int(st.get("iter_count", 0)), cost=float(sol["f"]))


#: solver name in config -> backend class (issue 7 adds "rti")
BACKENDS: dict[str, Callable[[OCP], object]] = {"ipopt": IpoptBackend}


class NMPC:
    """The receding-horizon controller: builds the OCP and backend once, warm-starts each solve.

    ``solve(x0, x_ref, tau_ref)`` with ``x_ref`` (N+1, 12) the reference states at the nodes and
    ``tau_ref`` (N, 6) the reference inputs (zeros for the paper's cost).
    """

    def __init__(self, vehicle: Vehicle, cfg: NMPCConfig) -> None:
        if cfg.solver not in BACKENDS:
            raise ValueError(f"unknown NMPC solver {cfg.solver!r} (known: {', '.join(BACKENDS)})")
        self.cfg = cfg
        self.ocp = OCP(vehicle, cfg)
        self.backend = BACKENDS[cfg.solver](self.ocp)
        self.reset()

    def reset(self) -> None:
        self._w: np.ndarray | None = None
        self._lam_w: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._plan_t: float | None = None   # time of node 0 of the stored plan
        self.tau_prev = np.zeros(NU)

    # -- warm start ------------------------------------------------------------------------
    def _shifted(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The stored plan moved to start at ``t`` (linear interpolation between nodes, the
        last node and input held beyond the end)."""
        if self._w is None or self._plan_t is None:
            return None
        X, U = self.ocp.split(self._w)
        s = (t - self._plan_t) / self.cfg.dt
        if s < -1e-9:
            return None
        N = self.ocp.N
        idx = np.arange(N + 1) + s
        kx = np.clip(idx, 0, N)
        lo = np.floor(kx).astype(int)
        hi = np.minimum(lo + 1, N)
        a = (kx - lo)[:, None]
        Xs = (1 - a) * X[lo] + a * X[hi]
        ku = np.clip(np.floor(idx[:N] + 1e-9).astype(int), 0, N - 1)
        Us = U[ku]
        return Xs, Us

    def fallback(self, t: float) -> np.ndarray | None:
        """The input the last good plan holds at time ``t`` (None if there is none)."""
        sh = self._shifted(t)
        return None if sh is None else sh[1][0].copy()

    # -- solve -----------------------------------------------------------------------------
    def solve(self, t: float, x0: np.ndarray, x_ref: np.ndarray, tau_ref: np.ndarray,
              tau_prev: np.ndarray | None = None) -> NMPCResult:
        N = self.ocp.N
        x0 = np.asarray(x0, dtype=float).ravel()
        x_ref = np.asarray(x_ref, dtype=float).reshape(N + 1, NX)
        tau_ref = np.asarray(tau_ref, dtype=float).reshape(N, NU)
        u_prev = self.tau_prev if tau_prev is None else np.asarray(tau_prev, dtype=float)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(x_ref))
                and np.all(np.isfinite(tau_ref))):
            return NMPCResult(np.zeros(NU), False, "non-finite input", 0.0)
        sh = self._shifted(t)
        if sh is None:
            # cold start: the reference inputs and the state held at x0 (x_0 exact)
            Xg = np.repeat(x0[None, :], N + 1, axis=0)
            Ug = np.clip(tau_ref, -np.array(self.cfg.tau_max), np.array(self.cfg.tau_max))
            lam_w = lam_g = None
        else:
            Xg, Ug = sh
            Xg = Xg.copy()
            Xg[0] = x0
            lam_w, lam_g = self._lam_w, self._lam_g
        p = self.ocp.params(x0, x_ref, tau_ref, u_prev)
        t0 = time.perf_counter()
        try:
            r = self.backend.solve(p, self.ocp.join(Xg, Ug), lam_w, lam_g)
        except RuntimeError as exc:  # CasADi evaluation errors
            ms = (time.perf_counter() - t0) * 1e3
            return NMPCResult(np.zeros(NU), False, f"error: {exc}".splitlines()[0], ms)
        ms = (time.perf_counter() - t0) * 1e3
        X, U = self.ocp.split(r.w)
        tmax = np.array(self.cfg.tau_max)
        tau = U[0].copy()
        ok = (r.ok and bool(np.all(np.isfinite(r.w)))
              and bool(np.all(np.abs(tau) <= tmax * (1 + 1e-6) + 1e-9)))
        if ok:
            tau = np.clip(tau, -tmax, tmax)  # remove the solver's tolerance overshoot
            self._w, self._lam_w, self._lam_g, self._plan_t = r.w, r.lam_w, r.lam_g, t
            self.tau_prev = tau.copy()
        return NMPCResult(tau, ok, r.status, ms, r.iterations, r.cost, X, U)
