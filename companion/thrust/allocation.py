"""Thrust allocation for the BlueROV2 Heavy: body wrench <-> eight thrusts <-> eight PWM pulses.

The thrust configuration matrix (Fossen 2021, sec. 11.2, fixed thrusters) maps the thrusts
``f`` (N, along each thruster's direction ``d_i``) to the body wrench ``tau = [X Y Z K M N]``::

    tau = B f,   B = [d_1 ... d_n; r_1 x d_1 ... r_n x d_n]   (6 x n)

Inverse allocation (:class:`Allocator`) solves, with the T200's asymmetric limits at the battery
voltage ``lower_i <= f_i <= upper_i`` (failed thrusters pinned to 0)::

    minimise ||B f - tau||^2  subject to the bounds

which gives ``B f = tau`` exactly whenever that is feasible. Three paths, cheapest first:

1. the precomputed pseudo-inverse, the minimum-norm exact solution, if it is within bounds;
2. B splits into independent blocks (for the Heavy: horizontals 1-4 carry X, Y, N, verticals 5-8
   carry Z, K, M, like ArduSub's two mixer groups), each with a one-dimensional null space ``n``:
   the exact solutions are ``f + z n`` and the bounds cut an interval of ``z`` out of that line;
   the ``z`` nearest 0 is the minimum-norm exact solution within bounds. This uses the T200's
   larger forward thrust (e.g. surge up to sqrt(2) (F + R) instead of 2 sqrt(2) R);
3. a block whose interval is empty is infeasible: bounded least squares. For a block of up to
   six thrusters every face of the box (each thruster free, at its lower or at its upper bound:
   3^k faces, 81 for four) has its face-restricted least-squares solution ``x = G b + h``, linear
   in the wrench with ``G``, ``h`` precomputed; the optimum is the best feasible one (exact, see
   :class:`BoundedLeastSquares`), found with a handful of vectorised numpy operations, or, for
   the Allocator, by the same enumeration generated as C (CasADi), compiled and cached like the
   NMPC's code (:func:`companion.codegen.compiled`), with the thrust bounds as inputs (so a new
   battery voltage or a failed thruster needs no new code). Larger problems use the active-set
   method (Stark & Parker 1995) in plain Python.

:func:`thrusts_to_pwm` is the path from thrusts straight to pulses (a controller that plans the
thrusts itself, ``inputs: thrusts`` in config/controller.yaml): T200 inverse curve and
MOT_n_DIRECTION, no allocation.

:func:`pwm_to_wrench` is the forward map the plant uses: PWM -> T200 curve -> MOT_n_DIRECTION ->
B f.
"""

from __future__ import annotations

import functools
import itertools
import logging
from typing import Any, Sequence

import numpy as np

from companion.thrust.thrusters import T200Curve, ThrusterConfig, allocation_matrix

__all__ = ["Allocator", "pwm_to_wrench", "thrusts_to_pwm", "scale_within",
           "thrust_bounds", "BoundedLeastSquares", "AXES"]

log = logging.getLogger(__name__)

AXES = ("X", "Y", "Z", "K", "M", "N")  #: wrench components, body FRD (N, N m)
_TABLE_MAX_COLS = 12                  # precompute subset pseudo-inverses up to 2**12 subsets
_ENUM_MAX_COLS = 6                    # enumerate the 3**k faces of the box up to k = 6 (729)


def _validated_directions(dirs: Sequence[int] | None, cfg: ThrusterConfig) -> np.ndarray:
    a = np.asarray(dirs, dtype=float).ravel()
    if a.size != cfg.n or not np.all(np.abs(a) == 1.0):
        raise ValueError(f"true_directions = {dirs!r}: must be {cfg.n} values, each 1 or -1")
    return a


def pwm_to_wrench(pwm: Any, cfg: ThrusterConfig, true_directions: Sequence[int] | None = None,
                  curve: T200Curve | None = None) -> np.ndarray:
    """The body wrench (6,) that n PWM pulses produce: tau = B f, f_i = dir_i T(pwm_i).

    ``T`` is the T200 curve at ``cfg.voltage`` (or ``curve``, e.g. at the emulated pack's
    voltage now; PWM clamped to [1100, 1900]) and ``dir_i`` the
    motor's real MOT_n_DIRECTION (``true_directions``; default ``cfg.motor_directions``). Failed
    thrusters give no thrust, nor does a 0 us pulse: ArduPilot's "no output" (e.g. a passthrough
    channel after RC_OVERRIDE_TIME), on which the ESC stops. 1500 us x n gives exactly 0.
    """
    p = np.asarray(pwm, dtype=float).ravel()
    if p.size != cfg.n:
        raise ValueError(f"pwm: expected {cfg.n} pulses, got {p.size}")
    dirs = (np.asarray(cfg.motor_directions, dtype=float) if true_directions is None
            else _validated_directions(true_directions, cfg))
    c = cfg.curve if curve is None else curve
    f = c.thrust(p) * dirs * cfg.active * (p > 0.0)
    return cfg.matrix @ f


def thrust_bounds(cfg: ThrusterConfig, curve: T200Curve | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) thrust per thruster (n,) each, N along d_i, at ``cfg.voltage``.

    A motor with MOT_n_DIRECTION = +1 spans ``[-max_reverse, +max_forward]`` of the T200 curve
    (``curve``, default ``cfg.curve``), one with -1 the mirror ``[-max_forward, +max_reverse]``;
    a failed thruster ``[0, 0]``. Always ``lower <= 0 <= upper``.
    """
    c = cfg.curve if curve is None else curve
    dirs = np.asarray(cfg.motor_directions, dtype=float)
    active = np.asarray(cfg.active)
    F, R = c.max_forward, c.max_reverse
    lower = np.where(active, np.where(dirs > 0, -R, -F), 0.0)
    upper = np.where(active, np.where(dirs > 0, F, R), 0.0)
    return lower, upper


def scale_within(f: np.ndarray, d: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """The largest ``s`` in [0, 1] with ``lower <= f + s d <= upper`` for thrusts ``f`` within
    the bounds (a thruster already past one gives 0); entries of ``d`` within 1e-12 of zero do
    not bind. For what is added on top of thrusts already chosen: the engage check's probe, the
    L1's share on top of the NMPC's plan."""
    up, down = d > 1e-12, d < -1e-12
    s = 1.0
    if up.any():
        s = min(s, float(np.min(np.maximum(upper[up] - f[up], 0.0) / d[up])))
    if down.any():
        s = min(s, float(np.min(np.maximum(f[down] - lower[down], 0.0) / -d[down])))
    return s


def thrusts_to_pwm(thrusts: Any, cfg: ThrusterConfig, curve: T200Curve | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(pwm (n,) int64 in [pwm_min, pwm_max], delivered wrench (6,)) for thrusts ``f`` (n,).

    ``pwm_i = round(T^-1(dir_i f_i))`` with ``T`` the T200 curve at ``cfg.voltage`` (or
    ``curve``) and ``dir_i`` = MOT_n_DIRECTION; failed thrusters get neutral, 0 N gives neutral,
    thrusts beyond a limit clamp to 1100 / 1900 us. The delivered wrench is what the rounded
    pulses produce, ``B T(pwm) dir``. No allocation: the thrusts are taken as they are.
    Non-finite or wrongly sized thrusts raise ValueError.
    """
    f = np.asarray(thrusts, dtype=float).ravel()
    if f.size != cfg.n or not np.isfinite(f).all():
        raise ValueError(f"thrusts: expected {cfg.n} finite values, got {thrusts!r}")
    c = cfg.curve if curve is None else curve
    sign = np.asarray(cfg.motor_directions, dtype=float) * np.asarray(cfg.active)
    inv_t, inv_p = c.inverse_knots()
    fwd_p, fwd_t = c.knots()
    p = np.rint(np.interp(sign * f, inv_t, inv_p))
    delivered = cfg.matrix @ (np.interp(p, fwd_p, fwd_t) * sign)
    return p.astype(np.int64), delivered


def _blocks(B: np.ndarray, cols: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Independent (rows, cols) blocks of B over the given columns (connected by shared rows)."""
    nz = np.abs(B) > 1e-12 * max(1.0, float(np.abs(B).max()))
    remaining = [int(c) for c in cols]
    out = []
    while remaining:
        block_cols = {remaining.pop(0)}
        block_rows: set[int] = set()
        grew = True
        while grew:
            rows = set(np.flatnonzero(nz[:, sorted(block_cols)].any(axis=1)).tolist())
            new_cols = {c for c in remaining if nz[sorted(rows), c].any()} if rows else set()
            grew = bool(new_cols) or rows != block_rows
            block_rows = rows
            block_cols |= new_cols
            remaining = [c for c in remaining if c not in new_cols]
        out.append((np.array(sorted(block_rows), dtype=int), np.array(sorted(block_cols), dtype=int)))
    return out


class BoundedLeastSquares:
    """min ||A x - b|| subject to lo <= x <= hi, for a small fixed A (m x k) and fixed bounds.

    For k <= 6 the bounded solve enumerates the 3^k faces of the box (module doc; exact, no
    iterations, a fixed handful of numpy operations). Otherwise: bounded-variable least
    squares, active-set (Stark & Parker 1995, "Bounded-variable least
    squares: an algorithm and applications", Comput. Stat. 10:129-141), started from the clipped
    minimum-norm solution, with the variables that ended the previous bounded solve on a bound
    bound as well (``warm_start``: a control loop in saturation asks for similar wrenches; the
    optimum does not depend on the start, only the number of iterations does). Each step solves the least-squares problem over the free variables with
    a precomputed pseudo-inverse (one per free subset; for k <= 12 all computed up front, else on
    first use), so a solve is a handful of small matrix-vector products. A wide, rank-deficient A (more thrusters than wrench rows) makes
    the free subproblems non-unique, which can stall an active-set method; the active-set steps
    therefore minimise ``||A x - b||^2 + mu ||x||^2`` with ``mu = 1e-14 ||A||^2`` (unique
    subproblems; among equally good solutions the smaller thrusts; the residual moves by ~1e-10).
    """

    def __init__(self, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, *,
                 warm_start: bool = True) -> None:
        A = np.asarray(A, dtype=float)
        lo = np.asarray(lo, dtype=float).ravel()
        hi = np.asarray(hi, dtype=float).ravel()
        m, k = A.shape
        if lo.size != k or hi.size != k or np.any(lo > hi):
            raise ValueError("BoundedLeastSquares: bounds must be k values with lo <= hi")
        self.A, self.lo, self.hi, self.k = A, lo, hi, k
        self._weights = 1 << np.arange(k)
        self._scale = float(np.abs(A).max()) if A.size else 1.0
        self._eps = 1e-12 * max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
        self.m = m
        self._P_all = np.linalg.pinv(A, rcond=1e-10)        # fast path: exact minimum norm
        self._sqrt_mu = 1e-7 * (float(np.linalg.norm(A, 2)) if A.size else 1.0)
        self._table: tuple[np.ndarray, np.ndarray] | None = None
        if k <= _TABLE_MAX_COLS:
            masks = np.arange(1 << k)
            sel = ((masks[:, None] >> np.arange(k)) & 1).astype(float)
            self._table = self._regularised_pinv(sel)
        # A one-dimensional null space (4 thrusters for 3 wrench rows, as each group of the Heavy):
        # the exact solutions are x0 + z n, and the bounds cut an interval of z out of that line.
        self.null_vector: np.ndarray | None = None   #: unit basis of a 1-D null space, if so
        self._inv_null: np.ndarray | None = None
        _, sv, vt = np.linalg.svd(A)
        rank = int(np.sum(sv > 1e-10 * max(1.0, float(sv[0]) if sv.size else 1.0)))
        if k - rank == 1 and np.all(np.abs(vt[-1]) > 1e-9):
            self.null_vector = vt[-1].copy()
            self._inv_null = 1.0 / self.null_vector
        # Faces of the box (up to _ENUM_MAX_COLS variables): face j fixes the bound variables at
        # their bounds and solves the regularised least squares over the free ones, which is
        # affine in b: x_j = G_j b + h_j. The optimum x* lies in the relative interior of one
        # face, where it is that face's solution; every other feasible face solution has a cost
        # >= cost(x*) (the problem is strictly convex). So the best feasible x_j is x*.
        self._faces: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        if 0 < k <= _ENUM_MAX_COLS:
            codes = np.array(list(itertools.product((0, 1, 2), repeat=k)))   # free, lo, hi
            xb = np.where(codes == 1, lo, np.where(codes == 2, hi, 0.0))
            Pb, _ = self._regularised_pinv((codes == 0).astype(float))      # bound rows are 0
            h = xb - np.einsum("pkm,mj,pj->pk", Pb, A, xb)
            tol = 1e-9 * max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
            self._faces = (np.ascontiguousarray(Pb.reshape(-1, m)), h, lo - tol, hi + tol)
        self.last_iterations = 0
        self.warm_start = warm_start
        self._warm: tuple[list[bool], list[bool]] | None = None
        self._A, self._At = A.tolist(), A.T.tolist()
        self._lo, self._hi = lo.tolist(), hi.tolist()
        self._lists: dict[int, tuple[list[list[float]], list[list[float]]]] = {}

    def _regularised_pinv(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For free-column selections ``sel`` (s, k): pinv([A_free; sqrt(mu) I_free]) split into
        the part acting on the residual (s, k, m) and the part acting on -sqrt(mu) x (s, k, k)."""
        aug = np.concatenate([self.A[None, :, :] * sel[:, None, :],
                              self._sqrt_mu * sel[:, None, :] * np.eye(self.k)[None]], axis=1)
        P = np.linalg.pinv(aug, rcond=1e-12)
        return (np.ascontiguousarray(P[:, :, :self.m]),
                np.ascontiguousarray(-self._sqrt_mu * P[:, :, self.m:]))

    def _tables(self, mask: int) -> tuple[list[list[float]], list[list[float]]]:
        """The regularised pseudo-inverse of free subset ``mask`` as lists (the solve is scalar)."""
        cached = self._lists.get(mask)
        if cached is None:
            if self._table is not None:
                Pb, Px = self._table[0][mask], self._table[1][mask]
            else:
                free = ((mask >> np.arange(self.k)) & 1).astype(float)
                Pb, Px = (a[0] for a in self._regularised_pinv(free[None, :]))
            cached = self._lists[mask] = (Pb.tolist(), Px.tolist())
        return cached

    def solve(self, b: np.ndarray) -> np.ndarray:
        """The bounded least-squares solution for right-hand side ``b`` (never NaN, within bounds)."""
        x = self._P_all @ b
        self.last_iterations = 0
        if np.maximum(self.lo - x, x - self.hi).max() <= 0.0:
            return x
        if self._inv_null is not None:
            # Minimum-norm exact solution inside the box, if the line x + z n crosses it
            # (x is orthogonal to n, so the smallest |z| gives the smallest ||f||).
            a = (self.lo - x) * self._inv_null
            c = (self.hi - x) * self._inv_null
            z_lo, z_hi = np.minimum(a, c).max(), np.maximum(a, c).min()
            if z_lo <= z_hi:
                z = min(max(0.0, z_lo), z_hi)
                return np.clip(x + z * self.null_vector, self.lo, self.hi)
        return self.bounded(b, x)

    def bounded(self, b: np.ndarray, x_unconstrained: np.ndarray) -> np.ndarray:
        """The bounded solve alone (faces when k <= 6, else the active set started from the
        unconstrained solution ``x_unconstrained``); within bounds, never NaN for finite b."""
        if self._faces is None:
            return self._bvls(b, x_unconstrained)
        G, h, lo_t, hi_t = self._faces
        X = (G @ b).reshape(h.shape)
        X += h
        feasible = ((X >= lo_t) & (X <= hi_t)).all(axis=1)
        R = X @ self.A.T
        R -= b
        cost = (R * R).sum(axis=1)
        cost += self._sqrt_mu ** 2 * (X * X).sum(axis=1)
        cost[~feasible] = np.inf          # the corners are always feasible
        self.last_iterations = 1
        return np.minimum(np.maximum(X[int(np.argmin(cost))], self.lo), self.hi)

    def _bvls(self, b_arr: np.ndarray, x_unconstrained: np.ndarray) -> np.ndarray:
        # Plain Python on lists: for k = 4 thrusters this is about twice as fast as numpy calls.
        A, At, lo, hi, eps, k = self._A, self._At, self._lo, self._hi, self._eps, self.k
        idx = range(k)
        b = b_arr.tolist()
        x = [min(max(v, l), h) for v, l, h in zip(x_unconstrained.tolist(), lo, hi)]
        free = [l + eps < v < h - eps for v, l, h in zip(x, lo, hi)]
        upper = [not f and v >= h - eps for f, v, h in zip(free, x, hi)]
        if self._warm is not None:
            # also bind what the previous solution had bound (on the same side)
            for i, (wf, wu) in enumerate(zip(*self._warm)):
                if free[i] and not wf:
                    free[i], upper[i] = False, wu
        # bound variables sit exactly on their bound: at hi if upper, else at lo
        x = [v if f else (h if u else l) for v, f, u, l, h in zip(x, free, upper, lo, hi)]
        gtol = 1e-11 * self._scale * (1.0 + max(abs(v) for v in b))
        mu = self._sqrt_mu ** 2
        tried = [False] * k                        # freed, but the step bound it again at once
        iterations = 0
        for _ in range(3 * k + 5):
            # Inner loop: regularised least squares over the free variables, stepping back into
            # the box when the solution leaves it (the blocking variable becomes bound).
            x_before = x
            for _ in range(k + 1):
                mask = sum(1 << i for i in idx if free[i])
                if not mask:
                    break
                iterations += 1
                Pb, Px = self._tables(mask)
                r = [bi - sum(a * v for a, v in zip(row, x)) for bi, row in zip(b, A)]
                d = [sum(p * ri for p, ri in zip(pb, r)) + sum(p * v for p, v in zip(px, x))
                     if free[i] else 0.0 for i, pb, px in zip(idx, Pb, Px)]
                alpha, j, j_upper = 1.0, -1, False
                for i in idx:
                    if free[i]:
                        zi = x[i] + d[i]
                        if zi < lo[i] - eps and (lo[i] - x[i]) / d[i] < alpha:
                            alpha, j, j_upper = (lo[i] - x[i]) / d[i], i, False
                        elif zi > hi[i] + eps and (hi[i] - x[i]) / d[i] < alpha:
                            alpha, j, j_upper = (hi[i] - x[i]) / d[i], i, True
                if j < 0:
                    x = [min(max(v + di, l), h) for v, di, l, h in zip(x, d, lo, hi)]
                    break
                alpha = max(alpha, 0.0)
                x = [v + alpha * di for v, di in zip(x, d)]
                free, upper = list(free), list(upper)
                x[j], free[j], upper[j] = (hi[j] if j_upper else lo[j]), False, j_upper
                for i in idx:
                    if free[i] and x[i] <= lo[i] + eps:
                        x[i], free[i], upper[i] = lo[i], False, False
                    elif free[i] and x[i] >= hi[i] - eps:
                        x[i], free[i], upper[i] = hi[i], False, True
            # KKT: a bound variable is optimal when the negative gradient pushes it outwards;
            # otherwise free the one that most wants in.
            if max(abs(u - v) for u, v in zip(x, x_before)) > eps:
                tried = [False] * k
            r = [bi - sum(a * v for a, v in zip(row, x)) for bi, row in zip(b, A)]
            best, j = gtol, -1
            for i in idx:
                if not (free[i] or tried[i]):
                    g = sum(a * ri for a, ri in zip(At[i], r)) - mu * x[i]
                    if (-g if upper[i] else g) > best:
                        best, j = (-g if upper[i] else g), i
            if j < 0:
                break
            free, upper, tried = list(free), list(upper), list(tried)
            free[j], upper[j], tried[j] = True, False, True
        if self.warm_start:
            self._warm = (free, upper)
        self.last_iterations = iterations
        out = np.minimum(np.maximum(np.array(x), self.lo), self.hi)
        if not np.isfinite(out).all():   # cannot happen with finite b; never hand out NaN
            log.warning("bounded allocation produced non-finite thrusts; using the clipped solution")
            out = np.minimum(np.maximum(np.nan_to_num(x_unconstrained), self.lo), self.hi)
        return out


def _all_faces(blocks: list, n: int) -> tuple:
    """The faces of every block's box as one affine map of the full wrench ``w`` (6,):
    ``Y = M w + c`` reshaped (blocks, faces, k + m + k) holds each face's thrusts ``x`` (k) and
    its regularised residual ``[A x - b; sqrt(mu) x]`` (m + k), whose squared norm is the
    face's cost. Blocks are padded to a common face count (repeating face 0) and size (extra
    variables fixed at 0, extra residual rows 0); ``pick`` scatters the chosen thrusts into
    an (n + 1) array whose last slot takes the padding."""
    nb = len(blocks)
    F = max(s._faces[1].shape[0] for _, _, s in blocks)
    k = max(cols.size for _, cols, _ in blocks)
    m = max(rows.size for rows, _, _ in blocks)
    width = 2 * k + m
    M = np.zeros((nb, F, width, 6))
    c = np.zeros((nb, F, width))
    lo = np.zeros((nb, 1, k))
    hi = np.zeros((nb, 1, k))
    pick = np.full((nb, k), n, dtype=np.intp)
    for bi, (rows, cols, s) in enumerate(blocks):
        G, h, lo_t, hi_t = s._faces
        kb, mb, Fb = cols.size, rows.size, h.shape[0]
        G = G.reshape(Fb, kb, mb)
        sq = s._sqrt_mu
        E = np.einsum("jk,fkl->fjl", s.A, G) - np.eye(mb)[None]      # A x - b = E b + e
        e = h @ s.A.T
        for f in range(F):
            g = f if f < Fb else 0
            M[bi, f, :kb][:, rows] = G[g]
            c[bi, f, :kb] = h[g]
            M[bi, f, k:k + mb][:, rows] = E[g]
            c[bi, f, k:k + mb] = e[g]
            M[bi, f, k + m:k + m + kb][:, rows] = sq * G[g]
            c[bi, f, k + m:k + m + kb] = sq * h[g]
        lo[bi, 0, :kb], hi[bi, 0, :kb] = lo_t, hi_t
        lo[bi, 0, kb:], hi[bi, 0, kb:] = -1e-9, 1e-9
        pick[bi, :kb] = cols
    return (np.ascontiguousarray(M.reshape(-1, 6)), c, lo, hi, pick.ravel(), k)


_FACE_TOL = 1e-7   #: N: a face solution this far outside a bound still counts as inside


@functools.lru_cache(maxsize=8)
def _compiled_faces(B_bytes: bytes, shape: tuple[int, int]):
    """The face enumeration of every block of B (all thrusters) as one compiled CasADi function
    ``f = F(w, lower, upper)``, or None without a compiler (the numpy path is used then).
    Built once per geometry and process; the bounds are inputs, so voltage and failures are data.
    """
    import casadi as ca

    from companion.codegen import compiled

    B = np.frombuffer(B_bytes, dtype=float).reshape(shape)
    n = shape[1]
    w, lo, hi = ca.SX.sym("w", 6), ca.SX.sym("lo", n), ca.SX.sym("hi", n)
    out = [ca.SX(0)] * n
    for rows, cols in _blocks(B, np.arange(n)):
        A = B[np.ix_(rows, cols)]
        k, m = cols.size, rows.size
        if k > _ENUM_MAX_COLS:
            return None
        helper = BoundedLeastSquares(A, -np.ones(k), np.ones(k))
        codes = list(itertools.product((0, 1, 2), repeat=k))
        Pb, _ = helper._regularised_pinv((np.array(codes) == 0).astype(float))
        mu = helper._sqrt_mu ** 2
        b = [w[int(r)] for r in rows]
        lb = [lo[int(c)] for c in cols]
        ub = [hi[int(c)] for c in cols]
        best_cost, best_x = ca.SX(1e300), [ca.SX(0)] * k
        for j, code in enumerate(codes):
            xb = [lb[i] if c == 1 else ub[i] if c == 2 else 0 for i, c in enumerate(code)]
            # residual the free variables see: b - A_B x_B
            rb = [b[r] - sum(A[r, i] * xb[i] for i in range(k) if code[i]) for r in range(m)]
            x = [sum(Pb[j, i, r] * rb[r] for r in range(m)) if c == 0 else xb[i]
                 for i, c in enumerate(code)]
            res = [sum(A[r, i] * x[i] for i in range(k)) - b[r] for r in range(m)]
            cost = sum(v * v for v in res) + mu * sum(v * v for v in x)
            ok = ca.SX(1)
            for i, c in enumerate(code):
                if c == 0:
                    ok = ca.logic_and(ok, ca.logic_and(x[i] >= lb[i] - _FACE_TOL,
                                                       x[i] <= ub[i] + _FACE_TOL))
            better = ca.logic_and(ok, cost < best_cost)
            best_cost = ca.if_else(better, cost, best_cost)
            best_x = [ca.if_else(better, xi, bi) for xi, bi in zip(x, best_x)]
        for i, c in enumerate(cols):
            out[int(c)] = ca.fmin(ca.fmax(best_x[i], lb[i]), ub[i])
    fn = ca.Function("alloc_faces", [w, lo, hi], [ca.vertcat(*out)])
    cfn, info = compiled(fn)
    return cfn if info["compiled"] else None


class Allocator:
    """Inverse allocation wrench -> thrusts -> PWM for one :class:`ThrusterConfig`.

    Stateful only through the warm start of the bounded solve (results do not depend on it).
    ``B``, ``lower`` and ``upper`` (per-thruster bounds, N) are public for a controller that
    works on the thrusts directly (tau = B u with lower <= u <= upper).

    Per-thruster bounds come from the T200 curve at ``cfg.voltage``: a motor with
    MOT_n_DIRECTION = +1 gives ``[-max_reverse, +max_forward]`` along its direction, one with -1
    the mirror ``[-max_forward, +max_reverse]``; failed thrusters ``[0, 0]``.
    """

    def __init__(self, cfg: ThrusterConfig, curve: T200Curve | None = None, *,
                 warm_start: bool = True, compiled: bool = True) -> None:
        self.cfg = cfg
        self.curve = curve if curve is not None else cfg.curve
        self.B = cfg.matrix
        self._dirs = np.asarray(cfg.motor_directions, dtype=float)
        self._active = np.asarray(cfg.active)
        self.lower, self.upper = thrust_bounds(cfg, self.curve)
        # Fast path: the minimum-norm exact solution f = P tau over the working thrusters.
        self._P = np.linalg.pinv(self.B * self._active, rcond=1e-10)
        self._blocks = []
        for rows, cols in _blocks(self.B, np.flatnonzero(self._active)):
            solver = BoundedLeastSquares(self.B[np.ix_(rows, cols)], self.lower[cols],
                                         self.upper[cols], warm_start=warm_start)
            self._blocks.append((rows, cols, solver))
        # Second path, vectorised over the blocks: when every block has a one-dimensional null
        # space n_b, the exact solutions are f + sum_b z_b n_b, and each z_b has an interval.
        self._null_path = bool(self._blocks) and all(
            s.null_vector is not None for _, _, s in self._blocks)
        if self._null_path:
            self._order = np.concatenate([cols for _, cols, _ in self._blocks])
            sizes = [cols.size for _, cols, _ in self._blocks]
            self._starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
            null_o = np.concatenate([s.null_vector for _, _, s in self._blocks])
            self._inv_null_o = 1.0 / null_o
            self._lo_o, self._hi_o = self.lower[self._order], self.upper[self._order]
            self._block_of_o = np.repeat(np.arange(len(sizes)), sizes)
            self._null_o = null_o
        # Third path, all blocks at once: every face of every block (BoundedLeastSquares doc),
        # padded to a common face count and size, as one affine map of the wrench.
        self._faces = _all_faces(self._blocks, self.n) if self._blocks and all(
            s._faces is not None for _, _, s in self._blocks) else None
        # ... and compiled, over the blocks of all thrusters (failed ones bounded to [0, 0])
        self._cfaces = None
        if compiled:
            fn = _compiled_faces(self.B.tobytes(), self.B.shape)
            if fn is not None:
                from companion.codegen import FastCall
                self._cfaces = FastCall(fn)
                w_in, lo_in, hi_in = self._cfaces.args
                lo_in[:], hi_in[:] = self.lower, self.upper
                self._cfaces_w = w_in
        # thrust -> PWM with MOT_n_DIRECTION (and failed -> neutral) folded into one interpolation
        self._cmd_sign = self._dirs * self._active
        self._inv_t, self._inv_p = self.curve.inverse_knots()
        self._fwd_p, self._fwd_t = self.curve.knots()
        for a in (self.lower, self.upper, self._P, self._cmd_sign):
            a.setflags(write=False)
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None
        self.last_bounded = False   #: whether the last :meth:`thrusts` needed the bounded solve

    @property
    def n(self) -> int:
        return self.cfg.n

    @property
    def pseudo_inverse(self) -> np.ndarray:
        """(n, 6) read-only: ``f = P tau`` is the minimum-norm thrusts with ``B f = tau`` over
        the working thrusters (failed ones get 0), bounds not applied."""
        return self._P

    def thrusts_to_pwm(self, thrusts: Any) -> tuple[np.ndarray, np.ndarray]:
        """(pwm (n,) int, delivered wrench (6,)) straight from thrusts: :func:`thrusts_to_pwm`
        with this allocator's config and curve."""
        return thrusts_to_pwm(thrusts, self.cfg, self.curve)

    # -- wrench -> thrusts ------------------------------------------------------------------------
    def thrusts(self, wrench: Any) -> np.ndarray:
        """Thrusts (n,) in N along each d_i: exact when feasible, else bounded least squares.

        Always within ``[lower, upper]``, failed thrusters at 0, never NaN. A wrench that is not
        6 finite numbers raises ValueError.
        """
        w = np.asarray(wrench, dtype=float).ravel()
        if w.size != 6 or not np.isfinite(w).all():
            raise ValueError(f"wrench must be 6 finite numbers, got {wrench!r}")
        f = self._P @ w
        if np.maximum(self.lower - f, f - self.upper).max() <= 0.0:
            self.last_bounded = False
            return f
        self.last_bounded = True
        if self._cfaces is not None:
            self._cfaces_w[:] = w
            self._cfaces()
            return self._cfaces.res[0].copy()
        if self._faces is not None:
            M, c, lo, hi, pick, k = self._faces
            Y = (M @ w).reshape(c.shape)
            Y += c
            X = Y[:, :, :k]
            R = Y[:, :, k:]
            cost = (R * R).sum(axis=2)
            cost[~((X >= lo) & (X <= hi)).all(axis=2)] = np.inf   # the corners are feasible
            best = X[np.arange(X.shape[0]), cost.argmin(axis=1)]
            out = np.zeros(self.n + 1)
            out[pick] = best.ravel()        # padding goes to the extra slot n
            return np.minimum(np.maximum(out[:self.n], self.lower), self.upper)
        if not self._null_path:
            out = np.zeros(self.n)
            for rows, cols, solver in self._blocks:
                out[cols] = solver.solve(w[rows])
            return out
        fo = f[self._order]
        a = (self._lo_o - fo) * self._inv_null_o
        c = (self._hi_o - fo) * self._inv_null_o
        z_lo = np.maximum.reduceat(np.minimum(a, c), self._starts)
        z_hi = np.minimum.reduceat(np.maximum(a, c), self._starts)
        # where the interval is not empty: exact, with the smallest thrusts (f is min-norm)
        z = np.minimum(np.maximum(0.0, z_lo), z_hi)
        out = np.zeros(self.n)
        out[self._order] = fo + z[self._block_of_o] * self._null_o
        out = np.minimum(np.maximum(out, self.lower), self.upper)
        for b in np.flatnonzero(z_lo > z_hi):   # infeasible blocks: bounded least squares
            rows, cols, solver = self._blocks[b]
            out[cols] = solver.bounded(w[rows], f[cols])
        return out

    # -- thrusts -> PWM ---------------------------------------------------------------------------
    def pwm(self, thrusts: Any) -> np.ndarray:
        """Integer pulse widths (n,): pwm_i = curve.pwm(dir_i * f_i), MOT_n_DIRECTION applied here.

        Failed motors get neutral. Thrusts beyond a limit clamp to 1100 / 1900 us.
        """
        f = np.asarray(thrusts, dtype=float).ravel()
        if f.size != self.n or not np.isfinite(f).all():
            raise ValueError(f"thrusts: expected {self.n} finite values, got {thrusts!r}")
        return np.rint(np.interp(self._cmd_sign * f, self._inv_t, self._inv_p)).astype(np.int64)

    def wrench_to_pwm(self, wrench: Any) -> tuple[np.ndarray, np.ndarray]:
        """(pwm (n,) int, delivered wrench (6,)): the wrench the integer pulses really produce."""
        f = self.thrusts(wrench)
        p = np.rint(np.interp(self._cmd_sign * f, self._inv_t, self._inv_p))
        delivered = self.B @ (np.interp(p, self._fwd_p, self._fwd_t) * self._cmd_sign)
        return p.astype(np.int64), delivered

    def delivered(self, pwm: Any) -> np.ndarray:
        """The wrench (6,) of pulses ``pwm`` on this vehicle (same as :func:`pwm_to_wrench`)."""
        return pwm_to_wrench(pwm, self.cfg, curve=self.curve)

    # -- what the thrusters can do ----------------------------------------------------------------
    def wrench_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(most negative, most positive) achievable pure wrench per axis (6,) each.

        A pure wrench on axis j has all other components 0; solved once by linear programming.
        """
        if self._bounds is None:
            from scipy.optimize import linprog

            lo6, hi6 = np.zeros(6), np.zeros(6)
            bounds = list(zip(self.lower, self.upper))
            for j in range(6):
                others = [k for k in range(6) if k != j]
                for sign in (1.0, -1.0):
                    res = linprog(-sign * self.B[j], A_eq=self.B[others], b_eq=np.zeros(5),
                                  bounds=bounds, method="highs")
                    best = float(self.B[j] @ res.x) if res.status == 0 else 0.0
                    if sign > 0:
                        hi6[j] = max(best, 0.0)
                    else:
                        lo6[j] = min(best, 0.0)
            self._bounds = (lo6, hi6)
        return self._bounds[0].copy(), self._bounds[1].copy()

    def wrench_limits(self) -> np.ndarray:
        """Per-axis achievable magnitude (6,): min(|most negative|, most positive), for a box."""
        lo6, hi6 = self.wrench_bounds()
        return np.minimum(-lo6, hi6)

    def __repr__(self) -> str:
        failed = sorted(self.cfg.failed)
        return (f"Allocator({self.n} thrusters, {self.curve!r}"
                f"{', failed ' + str(failed) if failed else ''})")
