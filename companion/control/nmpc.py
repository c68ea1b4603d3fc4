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
  (docs/paper-notes.md: Q2 = 20 I on raw newtons leaves the vehicle barely willing to move).
- ``tau_R`` is zero (``input_cost: absolute``, the paper's ``|tau|^2_Q2``) or the inverse-dynamics
  feed-forward along the reference (``input_cost: feedforward``): the cost then penalises only
  the wrench beyond what the model needs to follow the reference, which removes the lag that the
  paper's cost builds in.
- ``inputs: thrusts`` (the thrust-level form): the inputs are the n thrusts ``f`` (N, along
  each thruster's direction) and the model sees ``tau = B f`` (B the thrust configuration matrix
  of :mod:`companion.thrust.allocation`). The box becomes the thrusters' own per-thruster bounds
  ``lower_i <= f_i <= upper_i`` (the T200's asymmetric limits at the battery voltage; zero for a
  failed thruster), which are data of each solve, not of the compiled code
  (:meth:`NMPC.set_input_bounds`). The input cost is ``|B (f - f_R)|^2_R + rho |Pn (f - f_R)|^2``:
  the wrench cost of the wrench-level presets on the wrench the thrusts make, exactly, plus
  ``rho = thrust_weight`` (1/N^2) on the part of ``f - f_R`` that makes no wrench (``Pn = I -
  pinv(B) B``, the projector onto the null space of B), which makes the QP's input Hessian
  positive definite and picks the thrust distribution among those of equal wrench. With
  ``input_cost: feedforward`` ``f_R`` is the minimum-norm thrusts of the feed-forward wrench
  (the caller forms it). Optional spin-up bound ``thrust_rate_max`` (N/s): node k of the plan
  keeps within ``f_prev +- (k+1) thrust_rate_max dt`` of the last applied thrusts (the exact
  rate bound on the applied input, node 0, and its reachable-set relaxation on the later
  nodes, which keeps the QP's stages uncoupled); where that and the thrust bounds disagree
  (after the bounds shrank) the thrust bounds win.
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
ipopt`` (:class:`IpoptBackend`) is the full-convergence reference (it replaces the shifted
guess's held last node by the model's step, see there); ``solver: rti``
(:class:`RtiBackend`) is the fast path: real-time iteration, one Gauss-Newton QP per interval
solved by HPIPM, with the linearisation and QP data generated as C, compiled with the system
compiler and cached on disk (:func:`companion.codegen.compiled`). Backends are looked up in :data:`BACKENDS`.

A solve that fails, does not converge or returns non-finite numbers comes back with
``ok=False``: its tau is not to be applied (see :meth:`NMPC.fallback`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np
import scipy.linalg

from companion.codegen import FastCall, compiled
from companion.config import Section
from companion.model import NU, NX, Vehicle, rk4
from companion.control.rti_direct import DirectRti

__all__ = ["NMPCConfig", "NMPCResult", "NMPC", "OCP", "IpoptBackend", "RtiBackend", "BACKENDS",
           "parse_nmpc_config", "riccati_terminal", "shooting_step", "STATE_NAMES"]

log = logging.getLogger(__name__)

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
    sqp_iterations: int = 1                     # rti: QPs per warm tick (1 = real-time iteration)
    inputs: str = "wrench"                      # wrench | thrusts (module doc)
    thrust_weight: float = 1e-4                 # rho on |f - f_R|^2, 1/N^2 (inputs: thrusts)
    thrust_rate_max: float | None = None        # N/s per thruster (inputs: thrusts)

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
    sec.only(["solver", "N", "dt", "substeps", "Q1", "Q2", "input_weight_units", "input_cost",
              "terminal",
              "terminal_scale", "tau_max", "delta_tau", "Rd", "dtau_max", "state_bounds",
              "max_iter", "tol", "max_cpu_time", "sqp_iterations", "inputs", "thrust_weight",
              "thrust_rate_max"])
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
    if sec.data.get("solver") == "rti" and sec.data.get("delta_tau"):
        raise sec.fail("delta_tau", "= true: not supported by solver rti (use solver ipopt)")
    inputs = sec.choice("inputs", ["wrench", "thrusts"], "wrench")
    if inputs == "thrusts" and sec.data.get("delta_tau"):
        raise sec.fail("delta_tau", "= true: not supported with inputs: thrusts "
                                    "(use thrust_rate_max)")
    rate = None
    if sec.has("thrust_rate_max") and sec.data["thrust_rate_max"] is not None:
        if inputs != "thrusts":
            raise sec.fail("thrust_rate_max", "is only for inputs: thrusts")
        rate = sec.number("thrust_rate_max", 0.0, 1e5, lo_open=True)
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
        sqp_iterations=sec.integer("sqp_iterations", 1, 100, 1),
        inputs=inputs,
        thrust_weight=sec.number("thrust_weight", 0.0, 1e3, 1e-4, lo_open=True),
        thrust_rate_max=rate,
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
    U: np.ndarray | None = None    # (N, nu) planned inputs (wrenches, or thrusts)
    f: np.ndarray | None = None    # inputs: thrusts: the first thrusts (tau = B f); else None


class OCP:
    """The symbolic OCP of the module doc for one vehicle model and config (solver-agnostic).

    Decision vector ``w = [vec(X) (12 (N+1)); vec(U) (nu N)]`` (column-major, node by node);
    parameter ``p = [x0 (12); vec(X_R) (12 (N+1)); vec(u_R) (nu N); u_prev (nu)]``. The inputs
    are the wrench (``nu = 6``) or, with ``inputs: thrusts``, the thrusts (``nu = n``, the
    columns of ``B``, which is then required; ``u_bounds`` = (lower, upper) thrusts, N, the
    initial bounds, replaced at run time by :meth:`set_input_bounds`).
    """

    def __init__(self, vehicle: Vehicle, cfg: NMPCConfig, B: np.ndarray | None = None,
                 u_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.vehicle = vehicle
        self.cfg = cfg
        N = cfg.N
        self.N = N
        F = shooting_step(vehicle, cfg)
        if cfg.inputs == "thrusts":
            if B is None or u_bounds is None:
                raise ValueError("inputs: thrusts needs the thrust configuration matrix B and "
                                 "the thrust bounds")
            B = np.asarray(B, dtype=float)
            if B.ndim != 2 or B.shape[0] != NU:
                raise ValueError(f"B must be 6 x n, got {B.shape}")
            self.B: np.ndarray | None = B
            self.nu = nu = B.shape[1]
            xs, fs, vs = ca.MX.sym("x", NX), ca.MX.sym("f", nu), ca.MX.sym("v_c", 3)
            self.F = ca.Function("F_thrusts", [xs, fs, vs], [F(xs, ca.mtimes(ca.DM(B), fs), vs)],
                                 ["x", "f", "v_c"], ["x_next"])
            null = np.eye(nu) - np.linalg.pinv(B) @ B      # projector onto the null space of B
            self.R_u = B.T @ cfg.R @ B + cfg.thrust_weight * 0.5 * (null + null.T)
            u_lo, u_hi = (np.asarray(a, dtype=float).ravel() for a in u_bounds)
        else:
            self.B = None
            self.nu = nu = NU
            self.F = F
            self.R_u = cfg.R
            u_lo, u_hi = -np.array(cfg.tau_max), np.array(cfg.tau_max)
        self.nw = NX * (N + 1) + nu * N
        self.np = NX + NX * (N + 1) + nu * N + nu
        self.Q3 = (cfg.terminal_scale * riccati_terminal(vehicle, cfg)
                   if cfg.terminal == "riccati" else np.zeros((NX, NX)))

        w = ca.MX.sym("w", self.nw)
        p = ca.MX.sym("p", self.np)
        X = ca.reshape(w[: NX * (N + 1)], NX, N + 1)
        U = ca.reshape(w[NX * (N + 1):], nu, N)
        x0 = p[:NX]
        o = NX
        XR = ca.reshape(p[o: o + NX * (N + 1)], NX, N + 1)
        o += NX * (N + 1)
        UR = ca.reshape(p[o: o + nu * N], nu, N)
        o += nu * N
        u_prev = p[o: o + nu]

        Q1 = ca.DM(np.diag(cfg.Q1))
        R = ca.DM(self.R_u)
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
        self.lbw = np.concatenate([np.tile(xlo, N + 1), np.tile(u_lo, N)])
        self.ubw = np.concatenate([np.tile(xhi, N + 1), np.tile(u_hi, N)])
        # x_0 is fixed by an equality; leave it unbounded so that a measured state outside the
        # state bounds does not make the problem infeasible.
        self.lbw[:NX] = -np.inf
        self.ubw[:NX] = np.inf

    def params(self, x0: np.ndarray, x_ref: np.ndarray, tau_ref: np.ndarray,
               tau_prev: np.ndarray) -> np.ndarray:
        return np.concatenate([x0, x_ref.ravel(), tau_ref.ravel(), tau_prev])

    def set_input_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Bounds of the inputs at every node, (N, nu) each, into ``lbw`` / ``ubw`` (which a
        backend reads at each solve)."""
        o = NX * (self.N + 1)
        self.lbw[o:] = lo.ravel()
        self.ubw[o:] = hi.ravel()

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 12), U (N, nu)) from a decision vector."""
        N = self.N
        X = w[: NX * (N + 1)].reshape(N + 1, NX)
        U = w[NX * (N + 1):].reshape(N, self.nu)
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
    """Full-convergence solve with IPOPT (quiet), warm-started from the shifted plan.

    On a warm start (duals given) the guess's last node is replaced by the model's step from
    the node before it under the guess's last input (:meth:`tail_propagated`): the shift holds
    the plan's last node, which leaves a defect of about one interval of motion in the last
    shooting constraint (0.2 m at 1 m/s on the paper preset). From that guess IPOPT's first
    step jumped the yaw rate by ~6 rad/s, where the RK4 model is far from linear, and the
    solve ran out of iterations (2 of the paper grid's solves at max_iter 100); from the
    propagated tail the same solves converge in 5-9 iterations to the same optimum. The duals
    are passed on, but IPOPT uses them only with ``warm_start_init_point`` (left off).
    """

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

    def tail_propagated(self, w0: np.ndarray) -> np.ndarray:
        """``w0`` with its last node X_N = F(X_{N-1}, U_{N-1}) (the model's step, no current),
        so the last shooting constraint holds at the guess; every other entry unchanged. A
        non-finite step (a guess outside the model's domain) leaves ``w0`` as it was."""
        ocp = self.ocp
        N = ocp.N
        X, U = ocp.split(np.asarray(w0, dtype=float))
        x_tail = np.array(ocp.F(X[N - 1], U[N - 1], np.zeros(3))).ravel()
        if not np.isfinite(x_tail).all():
            return w0
        X = X.copy()
        X[N] = x_tail
        return ocp.join(X, U)

    def solve(self, p: np.ndarray, w0: np.ndarray, lam_w: np.ndarray | None,
              lam_g: np.ndarray | None) -> BackendResult:
        ocp = self.ocp
        warm = lam_w is not None and lam_g is not None
        if warm:
            w0 = self.tail_propagated(w0)
        args = dict(x0=w0, p=p, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        if warm:
            args.update(lam_x0=lam_w, lam_g0=lam_g)
        sol = self.solver(**args)
        st = self.solver.stats()
        return BackendResult(
            w=np.array(sol["x"]).ravel(), lam_w=np.array(sol["lam_x"]).ravel(),
            lam_g=np.array(sol["lam_g"]).ravel(), ok=bool(st.get("success", False)),
            status=str(st.get("return_status", "unknown")),
            iterations=int(st.get("iter_count", 0)), cost=float(sol["f"]))


_HPIPM_MU0 = 0.1      #: initial barrier parameter of the RTI QPs (see RtiBackend)
#: box every state in the direct QP as CasADi's interface does (True, the default: the plan is
#: bitwise CasADi's), or only the bounded ones (False: HPIPM 15-17 % faster, 0.24 -> 0.20 ms
#: realtime, 0.41 -> 0.37 ms thrusters, same iterations, but the barrier terms of the bounds
#: 1e8 away move the plan: lockstep on the sine, 2.4e-8 N over 20 s and 2.1e-6 N over 60 s,
#: beyond the 1e-6 N the fast path is held to)
_DIRECT_BOX_ALL = True
_NO_DUALS = np.zeros(0)  #: the RTI backends keep no duals; a non-None marker makes later calls warm
_COLD_STEP_TOL = 1e-4  #: cold-start SQP stops when no variable moves more than this (m, rad, N)
#: the cold start's SQP moves its linearisation point this fraction of the way to each QP's
#: solution (a damped Gauss-Newton step). With full steps, from a start far off the path (4.4 m,
#: the plan saturated) the iterates swing between the thrust bounds, 90 N a thrust from one QP
#: to the next, and with the position weight at 25-30 a QP fails (HPIPM status 1-2) within 10
#: iterations; half steps solve every QP of that start at 20-30. The solve a tick applies is
#: still the last QP's solution; the warm RTI ticks take one full step as before.
_COLD_DAMPING = 0.5


class RtiBackend:
    """Real-time iteration: Gauss-Newton SQP steps, each one structured QP solved by HPIPM.

    The cost is already quadratic, so the Gauss-Newton Hessian is the cost's own (constant)
    Hessian; only the dynamics are linearised, at the warm start (the previous plan shifted):
    ``x_{k+1} = F(xb_k, ub_k) + A_k (x_k - xb_k) + B_k (u_k - ub_k)``. The QP is posed in the
    absolute variables ``z = [u_0 x_1 u_1 ... u_{N-1} x_N]`` (HPIPM's stage order; the
    measured ``x_0`` is eliminated into the first stage's dynamics, as acados does, instead of
    being a variable pinned by equal bounds, which costs the interior point about one
    iteration more), with the box on tau and the state bounds as simple bounds. A warm tick runs ``sqp_iterations``
    QPs (1: real-time iteration); a cold start iterates up to ``max_iter`` QPs until no
    variable moves by more than 1e-4; both stop at the ``max_cpu_time`` budget, measured by
    ``budget_clock`` (``time.perf_counter``; None: no time budget, only iterations, so that a
    simulation gives the same plan however loaded the machine is). A QP that
    HPIPM does not solve is reported not ok (the caller applies the shifted previous plan).

    The linearisation and QP data are one CasADi function, compiled with the system C compiler
    and cached on disk (:func:`companion.codegen.compiled`); without a compiler it runs interpreted.
    """

    name = "rti"

    def __init__(self, ocp: OCP, *, compile: bool = True, direct: bool | None = None) -> None:
        cfg = ocp.cfg
        if cfg.delta_tau:
            raise ValueError("solver rti does not support delta_tau (it couples stages); "
                             "use solver ipopt")
        self.ocp = ocp
        self.budget_clock: Callable[[], float] | None = time.perf_counter
        N = ocp.N
        NU = ocp.nu   # noqa: N806 - the input size of this OCP (6, or the thrusters)
        nxu = NX + NU
        self.nz = nz = (N + 1) * NX + N * NU
        # z <-> w index maps
        ix = np.array([k * nxu + np.arange(NX) for k in range(N + 1)])    # (N+1, NX)
        iu = np.array([k * nxu + NX + np.arange(NU) for k in range(N)])   # (N, NU)
        self._iu_q = iu - NX   # where u_k sits in the QP's variables (z without x_0)
        self._z_of_w = np.concatenate([ix.ravel(), iu.ravel()])           # w[i] = z[_z_of_w[i]]
        self._ix0 = ix[0]

        F = ocp.F.expand() if isinstance(ocp.F, ca.Function) else ocp.F
        xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        xn = F(xs, us, ca.DM.zeros(3))
        lin = ca.Function("rti_lin", [xs, us], [xn, ca.jacobian(xn, xs), ca.jacobian(xn, us)])
        # the data function reads the OCP's own w and p vectors (no reshaping in Python) and
        # returns everything the QP needs, the bounds with x_0 pinned included
        wv, pv = ca.MX.sym("w", ocp.nw), ca.MX.sym("p", ocp.np)
        Xb = ca.reshape(wv[: NX * (N + 1)], NX, N + 1)
        Ub = ca.reshape(wv[NX * (N + 1):], NU, N)
        o = NX + NX * (N + 1)
        XR = ca.reshape(pv[NX:o], NX, N + 1)
        UR = ca.reshape(pv[o:o + NU * N], NU, N)
        Fk, Ak, Bk = lin.map(N)(Xb[:, :N], Ub)
        x0 = pv[:NX]
        nq = nz - NX   # QP variables: z without x_0
        rows, rhs = [], []
        for k in range(N):
            A_, B_ = Ak[:, k * NX:(k + 1) * NX], Bk[:, k * NU:(k + 1) * NU]
            # A_k x_k + B_k u_k - x_{k+1} = -(F_k - A_k xb_k - B_k ub_k), x_0 known
            r = -(Fk[:, k] - A_ @ Xb[:, k] - B_ @ Ub[:, k])
            if k == 0:
                parts = [B_, -ca.MX.eye(NX)]
                r = r - A_ @ x0
            else:
                parts = [ca.MX(NX, k * nxu - NX), A_, B_, -ca.MX.eye(NX)]
            right = nq - (k + 1) * nxu
            if right:
                parts.append(ca.MX(NX, right))
            rows.append(ca.horzcat(*parts))
            rhs.append(r)
        Qs = np.zeros((NX, NX))
        Qs[:NETA, :NETA] = np.diag(cfg.Q1)
        R, P = ocp.R_u, ocp.Q3
        g = [-2 * ca.DM(R) @ UR[:, 0]]
        for k in range(1, N):
            g += [-2 * ca.DM(Qs) @ XR[:, k], -2 * ca.DM(R) @ UR[:, k]]
        g.append(-2 * ca.DM(P) @ XR[:, N])
        w_of_z = np.argsort(self._z_of_w)
        big = 1e8  # HPIPM takes no infinities
        lbz = np.maximum(ocp.lbw[w_of_z], -big)[NX:]
        ubz = np.minimum(ocp.ubw[w_of_z], big)[NX:]
        data = ca.Function("rti_qp_data", [wv, pv],
                           [ca.vertcat(*rows), ca.vertcat(*rhs), ca.vertcat(*g)])
        self.build_info = {"compiled": False, "cached": False, "compile_s": 0.0, "path": ""}
        self._compile = compile
        self._data_fn = data
        self._conic_blocks = (R, Qs, P)
        self._conic_ready = False
        self._lbz, self._ubz = lbz.copy(), ubz.copy()   # the QP reads these at every solve
        # the direct path (companion.control.rti_direct): shift, data and HPIPM in one C call
        self.direct: DirectRti | None = None
        self.direct_error = ""
        if direct is None:
            direct = compile
        if direct and DirectRti.available():
            try:
                self.direct = DirectRti(
                    self._direct_data(lin, wv, pv, Xb, Ub, XR, UR, x0, Qs, R, P), N, NU,
                    R, Qs, P, iter_max=50, mu0=_HPIPM_MU0, warm_start=0,
                    lbz=self._lbz, ubz=self._ubz, state_box=self._state_box())
            except (RuntimeError, MemoryError, OSError) as exc:
                self.direct_error = str(exc)
                log.warning("RTI: direct HPIPM call unavailable (%s): using CasADi's conic", exc)
        if self.direct is not None:
            self.build_info = dict(self.direct.build_info)
        else:   # CasADi's conic now; with the direct call, only if it is asked for (lazily)
            self._setup_conic()
        #: ms of the last solve spent in compiled code (QP data + QP solve), for the benches
        self.compiled_ms = 0.0

    def _setup_conic(self) -> None:
        """CasADi's HPIPM conic and the sparse QP data (compiled when ``compile``): the path
        without the direct call, and the reference it is checked against."""
        if self._conic_ready:
            return
        N, NU = self.ocp.N, self.ocp.nu   # noqa: N806
        data = self._data_fn
        if self._compile:
            self._data, info = compiled(data)
            if self.direct is None:
                self.build_info = info
        else:
            self._data = data
        R, Qs, P = self._conic_blocks
        blocks = [ca.DM(2 * R)]
        for k in range(1, N):
            blocks += [ca.DM(2 * Qs), ca.DM(2 * R)]
        blocks.append(ca.DM(2 * P))
        self._H = ca.sparsify(ca.diagcat(*blocks))
        Asp = data.sparsity_out(0)
        self._qp = ca.conic("rti_qp", "hpipm", {"h": self._H.sparsity(), "a": Asp}, {
            "N": N, "nx": [0] + [NX] * N, "nu": [NU] * N + [0], "ng": [0] * (N + 1),
            "error_on_fail": False, "print_time": False,
            # mu0: HPIPM's initial barrier parameter (default 100 in speed_abs). Each RTI QP
            # starts next to the last one's solution, so a small start needs fewer interior-
            # point iterations (sine in the current, mean per QP: 3.65 -> 2.0 realtime, 4.0 ->
            # 3.0 thrusters, same plan to 5 digits of the tracking error).
            "hpipm": {"mode": "speed_abs", "iter_max": 50, "warm_start": 0, "mu0": _HPIPM_MU0},
        })
        # evaluated on preallocated arrays; the data function writes straight into the QP
        self._dcall = FastCall(self._data)
        self._qcall = FastCall(self._qp)
        A, b, g = self._dcall.res
        feed = {"h": np.array(self._H.nonzeros(), dtype=float), "g": g, "a": A, "lba": b,
                "uba": b, "lbx": self._lbz, "ubx": self._ubz}
        for i, name in enumerate(self._qp.name_in()):
            if name in feed:
                self._qcall.bind_arg(i, feed[name])
        # the full z = [x_0, QP solution]: the QP writes into the tail of this array
        self._zfull = np.zeros(self.nz)
        self._qcall.bind_res(0, self._zfull[NX:])
        self._conic_ready = True

    def _state_box(self) -> np.ndarray | None:
        """The states HPIPM boxes at nodes 1..N: all twelve (None), as CasADi's interface does
        (the unbounded ones at +-1e8), or with ``_DIRECT_BOX_ALL`` off only the bounded ones."""
        if _DIRECT_BOX_ALL:
            return None
        cfg = self.ocp.cfg
        lo = np.full(NX, -np.inf) if cfg.state_lo is None else np.array(cfg.state_lo)
        hi = np.full(NX, np.inf) if cfg.state_hi is None else np.array(cfg.state_hi)
        return np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))

    def _direct_data(self, lin, wv, pv, Xb, Ub, XR, UR, x0, Qs, R, P) -> ca.Function:
        """The QP data in HPIPM's stage form (see :class:`DirectRti`), from the same
        linearisation and the same expressions as the sparse data, negated and halved where
        CasADi's HPIPM interface negates and halves them (exact in floating point)."""
        N = self.ocp.N
        Fk, Ak, Bk = lin.map(N)(Xb[:, :N], Ub)
        NUk = self.ocp.nu
        bs = []
        for k in range(N):
            A_, B_ = Ak[:, k * NX:(k + 1) * NX], Bk[:, k * NUk:(k + 1) * NUk]
            r = -(Fk[:, k] - A_ @ Xb[:, k] - B_ @ Ub[:, k])
            if k == 0:
                r = r - A_ @ x0
            bs.append(-r)
        g = [-2 * ca.DM(R) @ UR[:, 0]]
        for k in range(1, N):
            g += [-2 * ca.DM(Qs) @ XR[:, k], -2 * ca.DM(R) @ UR[:, k]]
        g.append(-2 * ca.DM(P) @ XR[:, N])
        A_out = ca.densify(Ak[:, NX:]) if N > 1 else ca.MX.zeros(NX, NX)
        return ca.Function("rti_hpipm_data", [wv, pv],
                           [A_out, ca.densify(Bk), ca.densify(ca.vertcat(*bs)),
                            ca.densify(0.5 * ca.vertcat(*g))])

    def set_input_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Bounds of the inputs at every node, (N, nu) each: QP data, nothing recompiled."""
        self._lbz[self._iu_q] = lo
        self._ubz[self._iu_q] = hi

    def solve(self, p: np.ndarray, w0: np.ndarray | None, lam_w: np.ndarray | None,
              lam_g: np.ndarray | None, shift: tuple[np.ndarray, float] | None = None,
              rate: bool = False) -> BackendResult:
        """One RTI tick (or a cold start's SQP) from the guess ``w0``, or, with ``shift`` =
        (plan, k), from the stored plan shifted by k intervals, fractional ones interpolated
        (done in C: the direct path only; node 0 is always p's x_0). ``rate``: the direct path
        forms the inputs' rate bounds itself (:class:`companion.control.rti_direct.DirectRti`)."""
        if self.direct is not None:
            return self._solve_direct(p, w0, lam_w, shift, rate)
        if w0 is None:
            raise ValueError("a shifted warm start needs the direct path (DirectRti)")
        return self._solve_conic(p, w0, lam_w)

    def _solve_direct(self, p: np.ndarray, w0: np.ndarray | None, lam_w: np.ndarray | None,
                      shift: tuple[np.ndarray, float] | None, rate: bool = False) -> BackendResult:
        cfg = self.ocp.cfg
        cold = lam_w is None
        iters = cfg.max_iter if cold else cfg.sqp_iterations
        d = self.direct
        if p is not d.p:     # the controller's compiled reference writes into d.p itself
            d.p[:] = p
        if shift is not None:
            d.wprev[:] = shift[0]
            k = shift[1]
        else:
            d.wprev[:] = w0
            k = -1
        info, wout = d.info, d.wout
        clock = self.budget_clock
        t0 = clock() if clock is not None else 0.0
        status, done, compiled_ms = "not run", 0, 0.0
        w = d.wprev
        for it in range(iters):
            st = d(k, rate)
            compiled_ms += info[2] + info[3]
            done = it + 1
            if st == -2:
                self.compiled_ms = compiled_ms
                return BackendResult(wout.copy(), None, None, False, "non-finite input", 0, math.nan)
            if st != 0:
                self.compiled_ms = compiled_ms
                return BackendResult(wout.copy(), None, None, False, f"QP failed: {int(st)}",
                                     done, math.nan)
            step = float(np.max(np.abs(wout - w))) if cold else 0.0
            status = "RTI step" if not cold else "SQP converged"
            if cold and step < _COLD_STEP_TOL:
                break
            if clock is not None and clock() - t0 > cfg.max_cpu_time:
                status = "time budget"
                break
            if it + 1 < iters:
                if cold and k < 0:     # a damped step (_COLD_DAMPING) from w (d.wprev), unshifted
                    w += _COLD_DAMPING * (wout - w)
                else:
                    d.wprev[:] = wout
                w, k = d.wprev, -1
        else:
            if cold:
                status = "SQP iteration limit"
        self.compiled_ms = compiled_ms
        # finiteness is checked by the caller (NMPC.solve_params); non-None duals mark warm
        return BackendResult(wout.copy(), _NO_DUALS, _NO_DUALS, True, status, done, math.nan)

    def _solve_conic(self, p: np.ndarray, w0: np.ndarray, lam_w: np.ndarray | None
                     ) -> BackendResult:
        self._setup_conic()
        cfg = self.ocp.cfg
        cold = lam_w is None
        iters = cfg.max_iter if cold else cfg.sqp_iterations
        dcall, qcall = self._dcall, self._qcall
        w_in, p_in = dcall.args
        p_in[:] = p
        w = w0.copy()
        zx = self._zfull
        zx[:NX] = p[:NX]
        clock = self.budget_clock
        t0 = clock() if clock is not None else 0.0
        status, done = "not run", 0
        compiled_ms = 0.0
        w_lin = w
        for it in range(iters):
            w_in[:] = w_lin
            tc = time.perf_counter()
            dcall()
            qcall()
            compiled_ms += (time.perf_counter() - tc) * 1e3
            self.compiled_ms = compiled_ms
            st = qcall.stats()
            done = it + 1
            if not st.get("success", False):
                status = f"QP failed: {st.get('return_status', 'unknown')}"
                return BackendResult(w, None, None, False, status, done, math.nan)
            w_new = zx[self._z_of_w]
            step = float(np.max(np.abs(w_new - w_lin))) if cold else 0.0
            w = w_new        # the last QP's solution: what the solve returns
            # the next linearisation point: a damped step when cold (_COLD_DAMPING)
            w_lin = w_lin + _COLD_DAMPING * (w_new - w_lin) if cold else w_new
            status = "RTI step" if not cold else "SQP converged"
            if cold and step < _COLD_STEP_TOL:
                break
            if clock is not None and clock() - t0 > cfg.max_cpu_time:
                status = "time budget"
                break
        else:
            if cold:
                status = "SQP iteration limit"
        ok = bool(np.isfinite(w).all())
        # dual guesses are not used by this backend; a non-None marker makes later calls warm
        return BackendResult(w, np.zeros(0), np.zeros(0), ok, status, done, math.nan)


#: solver name in config -> backend class
BACKENDS: dict[str, Callable[[OCP], object]] = {"ipopt": IpoptBackend, "rti": RtiBackend}


class NMPC:
    """The receding-horizon controller: builds the OCP and backend once, warm-starts each solve.

    ``solve(x0, x_ref, tau_ref)`` with ``x_ref`` (N+1, 12) the reference states at the nodes and
    ``tau_ref`` (N, nu) the reference inputs (zeros for the paper's cost; with ``inputs:
    thrusts`` reference thrusts). ``B`` and ``u_bounds`` as for :class:`OCP` (thrusts only).
    """

    def __init__(self, vehicle: Vehicle, cfg: NMPCConfig, B: np.ndarray | None = None,
                 u_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if cfg.solver not in BACKENDS:
            raise ValueError(f"unknown NMPC solver {cfg.solver!r} (known: {', '.join(BACKENDS)})")
        self.cfg = cfg
        self.ocp = OCP(vehicle, cfg, B, u_bounds)
        self.backend = BACKENDS[cfg.solver](self.ocp)
        self.nu = self.ocp.nu
        N = self.ocp.N
        self._u_lo = self.ocp.lbw[NX * (N + 1): NX * (N + 1) + self.nu].copy()
        self._u_hi = self.ocp.ubw[NX * (N + 1): NX * (N + 1) + self.nu].copy()
        self._rate = (cfg.thrust_rate_max * cfg.dt
                      if cfg.inputs == "thrusts" and cfg.thrust_rate_max is not None else None)
        # node k may move (k + 1) rate dt from the last applied input (rate bound)
        self._reach_dt = np.arange(1, N + 1, dtype=float)[:, None] * (self._rate or 0.0)
        d = getattr(self.backend, "direct", None)
        if d is not None:
            # the C call writes node k's bounds straight into these (rate bound, module doc)
            self._stage_lo = d.stage_lo.reshape(N, self.nu)
            self._stage_hi = d.stage_hi.reshape(N, self.nu)
            self._stage_lo[:] = self._u_lo
            self._stage_hi[:] = self._u_hi
            d.reach[:] = np.broadcast_to(self._reach_dt, (N, self.nu)).ravel()
        else:
            self._stage_lo = np.tile(self._u_lo, (N, 1))
            self._stage_hi = np.tile(self._u_hi, (N, 1))
        self._set_tol()
        self._nodes = np.arange(self.ocp.N + 1, dtype=float)
        self.reset()

    def _set_tol(self) -> None:
        """The solver's tolerance on an input's bounds, relative to the input bounds (the stage
        bounds lie within them)."""
        self._tol = 1e-6 * np.maximum(np.abs(self._u_lo), np.abs(self._u_hi)) + 1e-9
        d = getattr(self.backend, "direct", None)
        if d is not None:     # what the C call checks against (rti_direct)
            d.ulo[:], d.uhi[:], d.tol[:] = self._u_lo, self._u_hi, self._tol

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of each input (nu,): the wrench box, or the thrust bounds (N)."""
        return self._u_lo.copy(), self._u_hi.copy()

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """``u`` (nu,) clipped to the input bounds (a new array)."""
        return np.minimum(np.maximum(u, self._u_lo), self._u_hi)

    def set_input_bounds(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Replace the input bounds (nu,) each, ``lower <= upper``, finite: they are data of
        the next solve (QP bounds), so nothing is regenerated or recompiled. ValueError on bad
        bounds (the old ones stay)."""
        lo = np.array(lower, dtype=float).ravel()
        hi = np.array(upper, dtype=float).ravel()
        if lo.size != self.nu or hi.size != self.nu or not (
                np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
            raise ValueError(f"input bounds must be {self.nu} finite pairs with lower <= upper")
        self._u_lo, self._u_hi = lo, hi
        self._set_tol()
        self._stage_lo[:] = lo
        self._stage_hi[:] = hi
        self._apply_stage_bounds()

    def _apply_stage_bounds(self) -> None:
        self.ocp.set_input_bounds(self._stage_lo, self._stage_hi)   # what IPOPT reads
        setter = getattr(self.backend, "set_input_bounds", None)
        if setter is not None:
            setter(self._stage_lo, self._stage_hi)

    def _apply_rate_bounds(self) -> None:
        setter = getattr(self.backend, "set_input_bounds", None)
        if setter is not None:   # the RTI backend keeps its own copy; the OCP's is IPOPT's
            setter(self._stage_lo, self._stage_hi)
        else:
            self.ocp.set_input_bounds(self._stage_lo, self._stage_hi)

    def _rate_bounds(self, u_prev: np.ndarray) -> None:
        """Node k within u_prev +- (k+1) rate dt, inside the input bounds (which win)."""
        lo, hi = self._u_lo, self._u_hi
        reach = self._reach_dt
        np.minimum(np.maximum(lo, u_prev - reach), hi, out=self._stage_lo)
        np.maximum(np.minimum(hi, u_prev + reach), lo, out=self._stage_hi)
        self._apply_rate_bounds()

    def reset(self) -> None:
        self._w: np.ndarray | None = None
        self._lam_w: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._plan_t: float | None = None   # time of node 0 of the stored plan
        self.tau_prev = np.zeros(self.nu)     # the last applied input (wrench or thrusts)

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
        k = round(s)
        if abs(s - k) < 1e-9:
            # a whole number of intervals (the controller solves on the NMPC grid): pure indexing
            kx = np.minimum(self._nodes.astype(np.intp) + k, N)
            return X[kx], U[np.minimum(kx[:N], N - 1)]
        idx = self._nodes + s
        kx = np.clip(idx, 0, N)
        lo = kx.astype(np.intp)          # kx >= 0: truncation is the floor
        hi = np.minimum(lo + 1, N)
        a = (kx - lo)[:, None]
        Xs = (1 - a) * X[lo] + a * X[hi]
        ku = np.minimum((idx[:N] + 1e-9).astype(np.intp), N - 1)   # idx + 1e-9 >= 0
        Us = U[ku]
        return Xs, Us

    def _plan_shift(self, t: float) -> float | None:
        """Intervals from the stored plan's start to ``t`` (a whole number when within 1e-9 of
        one: the controller solves on the NMPC grid in the benches and the campaign; fractional
        in real time, where a tick starts a few ms late and the look-ahead follows the measured
        round trip), or None (no plan, or ``t`` before it)."""
        if self._w is None or self._plan_t is None:
            return None
        s = (t - self._plan_t) / self.cfg.dt
        k = round(s)
        if s < -1e-9:
            return None
        return float(k) if abs(s - k) < 1e-9 else s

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
        tau_ref = np.asarray(tau_ref, dtype=float).reshape(N, self.nu)
        u_prev = self.tau_prev if tau_prev is None else np.asarray(tau_prev, dtype=float)
        return self.solve_params(t, self.ocp.params(x0, x_ref, tau_ref, u_prev))

    def solve_params(self, t: float, p: np.ndarray) -> NMPCResult:
        """:meth:`solve` from the OCP's parameter vector ``p`` = [x0, vec(X_R), vec(u_R),
        u_prev] (:meth:`OCP.params`), e.g. formed by compiled code (the controller's fast path)."""
        N = self.ocp.N
        k = self._plan_shift(t)
        d = getattr(self.backend, "direct", None)
        if k is not None and d is not None:
            return self._solve_shifted(t, p, k, d)
        if not np.isfinite(p).all():
            return NMPCResult(np.zeros(NU), False, "non-finite input", 0.0)
        x0 = p[:NX]
        if self._rate is not None:
            self._rate_bounds(p[-self.nu:])
        sh = self._shifted(t)
        if sh is None:
            # cold start: the reference inputs and the state held at x0 (x_0 exact)
            o = NX * (N + 2)
            tau_ref = p[o: o + self.nu * N].reshape(N, self.nu)
            Xg = np.repeat(x0[None, :], N + 1, axis=0)
            Ug = np.clip(tau_ref, self._stage_lo, self._stage_hi)
            lam_w = lam_g = None
        else:
            Xg, Ug = sh      # fresh arrays
            Xg[0] = x0
            lam_w, lam_g = self._lam_w, self._lam_g
        w0 = self.ocp.join(Xg, Ug)
        t0 = time.perf_counter()
        try:
            r = self.backend.solve(p, w0, lam_w, lam_g)
        except RuntimeError as exc:  # CasADi evaluation errors
            ms = (time.perf_counter() - t0) * 1e3
            return NMPCResult(np.zeros(NU), False, f"error: {exc}".splitlines()[0], ms)
        ms = (time.perf_counter() - t0) * 1e3
        lo, hi = self._stage_lo[0], self._stage_hi[0]
        u = r.w[NX * (N + 1): NX * (N + 1) + self.nu].copy()
        tol = self._tol
        ok = (r.ok and bool(np.isfinite(r.w).all())
              and bool(((u >= lo - tol) & (u <= hi + tol)).all()))
        if ok:
            u = np.minimum(np.maximum(u, lo), hi)  # clip the solver's tolerance overshoot
        return self._result(t, r, u, ok, ms)

    def _solve_shifted(self, t: float, p: np.ndarray, k: float, d: DirectRti) -> NMPCResult:
        """solve_params from the stored plan shifted by ``k`` intervals (fractional:
        interpolated, as :meth:`_shifted`) on the direct path: the shift, the rate bounds and the
        checks of ``p``, of the solution and of its first input are all in the C call
        (:class:`companion.control.rti_direct.DirectRti`). Real-time solves are never exactly on
        the NMPC grid, so before the fractional shift moved into C the service never took this
        path (issue 26)."""
        t0 = time.perf_counter()
        r = self.backend.solve(p, None, self._lam_w, self._lam_g, (self._w, k),
                               self._rate is not None)
        ms = (time.perf_counter() - t0) * 1e3
        info = d.info
        if info[0] == -2:
            return NMPCResult(np.zeros(NU), False, "non-finite input", 0.0)
        ok = r.ok and info[4] == 1.0 and info[5] == 1.0
        o = NX * (self.ocp.N + 1)
        u = d.u0.copy() if ok else r.w[o: o + self.nu].copy()
        return self._result(t, r, u, ok, ms)

    def _result(self, t: float, r: BackendResult, u: np.ndarray, ok: bool, ms: float
                ) -> NMPCResult:
        """The solve's result with ``u`` its first input (clipped when ``ok``); a good plan is
        kept for the next warm start."""
        X, U = self.ocp.split(r.w)
        if ok:
            self._w, self._lam_w, self._lam_g, self._plan_t = r.w, r.lam_w, r.lam_g, t
            self.tau_prev = u.copy()
        if self.ocp.B is None:
            return NMPCResult(u, ok, r.status, ms, r.iterations, r.cost, X, U)
        return NMPCResult(self.ocp.B @ u, ok, r.status, ms, r.iterations, r.cost, X, U, f=u)
