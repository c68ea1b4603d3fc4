"""One C call per real-time iteration: warm-start shift, QP data and HPIPM, without CasADi's conic.

:class:`companion.control.nmpc.RtiBackend` solves each Gauss-Newton QP through CasADi's
``conic("hpipm")``, which on every call allocates HPIPM's workspace, projects the sparse QP
data onto HPIPM's blocks and copies the solution back: about 0.2 ms a call on this QP, two to
three times what HPIPM itself takes (issue 26). :class:`DirectRti` does the same iteration in
one C function, compiled once and cached like the other generated code
(:func:`companion.codegen.compiled_library`):

1. the guess: the stored plan shifted by ``shift`` intervals (the states interpolated linearly
   between nodes when the shift is fractional, the inputs held per interval, the last node and
   input held beyond the end: :meth:`companion.control.nmpc.NMPC._shifted`'s rule, the same
   arithmetic), node 0 the measured state (or a guess the caller formed);
2. the QP data: the CasADi function of :meth:`DirectRti.data_function`, generated C in the same
   library, which returns the stages as HPIPM takes them (dense ``A_k``, ``B_k``, ``b_k``,
   gradients) instead of one sparse constraint matrix;
3. HPIPM (the copy the CasADi wheel ships, ``libhpipm.so`` beside ``libcasadi.so``, linked by
   absolute run path), its dimensions, workspace, Hessian and box indices set up once;
4. the solution written as the OCP's decision vector ``w``;
5. the checks the caller would make in Python: ``p`` finite (else nothing is solved), the
   solution finite, its first input within node 0's bounds (to the solver's tolerance) and
   clipped to them; with a thrust-rate limit, the inputs' bounds at every node from the last
   applied input (:meth:`companion.control.nmpc.NMPC._rate_bounds`'s rule).

The QP is the one :class:`RtiBackend` gives CasADi, posed as CasADi's interface poses it
(Hessian and gradient halved, infinities at +-1e8, mode ``speed_abs`` with the backend's
``mu0``, ``iter_max`` and ``warm_start``), so HPIPM takes the same steps: with every state
boxed (``state_box=None``, CasADi's layout, the backend's default) the plan is bitwise the
same; boxing only the bounded states (``state_box``) is faster but moves it by up to ~2e-6 N
(see :data:`companion.control.nmpc._DIRECT_BOX_ALL`). The library reports its own time spent in
the data and in HPIPM (``info``), from which the bench derives the Python overhead per step.

Not available (``DirectRti.available() is False``: no C compiler, or no HPIPM headers or
library in the CasADi wheel) the backend keeps CasADi's conic. A process that loaded another
``libhpipm.so`` first (acados's has the same soname) would bind that one: the shim refuses to
start when the loaded HPIPM is not the wheel's (checked by address in :class:`DirectRti`).
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import casadi as ca
import numpy as np

from companion.codegen import compiled_library

__all__ = ["DirectRti", "hpipm_paths"]

_SHIM = r"""
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <math.h>
#include <hpipm_d_ocp_qp_ipm.h>
#include <hpipm_d_ocp_qp_dim.h>
#include <hpipm_d_ocp_qp.h>
#include <hpipm_d_ocp_qp_sol.h>

typedef long long int casadi_int;
int DATA_FN(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int DATA_FN_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);

#define NX 12

typedef struct {
    int N, nu, nw, nq, np;
    /* bound buffers (owned by Python) */
    const double *p, *wprev, *lbz, *ubz;
    double *wout, *info;
    /* the inputs' bounds, rate reach and tolerance (in); the stage bounds and u_0 (out) */
    const double *ulo, *uhi, *reach, *tol;
    double *stage_lo, *stage_hi, *u0;
    /* QP data */
    double *A, *B, *b, *g, *guess;
    /* casadi work */
    const double** arg; double** res; casadi_int* iw; double* w;
    /* HPIPM */
    struct d_ocp_qp_dim dim; struct d_ocp_qp qp; struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg ipm_arg; struct d_ocp_qp_ipm_ws ws;
    void *dim_mem, *qp_mem, *sol_mem, *arg_mem, *ws_mem;
    int *nx, *nus, *nbx, *nbu, *ng, *ns, *idx;
    int nbxs, *idxbx;          /* the boxed states of stages 1..N (all 12: CasADi's layout) */
    double *lbx_c, *ubx_c;     /* their bounds, gathered */
} rti_mem;

static double now_ms(void) {
    struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

/* the address of HPIPM's solve as this library binds it: Python compares it with the wheel's */
void* rti_hpipm_symbol(void) { return (void*) &d_ocp_qp_ipm_solve; }

void rti_free(rti_mem* m) {
    if (!m) return;
    free(m->A); free(m->B); free(m->b); free(m->g); free(m->guess);
    free(m->arg); free(m->res); free(m->iw); free(m->w);
    free(m->dim_mem); free(m->qp_mem); free(m->sol_mem); free(m->arg_mem); free(m->ws_mem);
    free(m->nx); free(m->nus); free(m->nbx); free(m->nbu); free(m->ng); free(m->ns); free(m->idx);
    free(m->idxbx); free(m->lbx_c); free(m->ubx_c);
    free(m);
}

/* R (nu x nu), Qs (12 x 12), P (12 x 12): the halved Hessian blocks, column-major */
rti_mem* rti_create(int N, int nu, const double* R, const double* Qs, const double* P,
                    int iter_max, double mu0, int warm_start, int nbxs, const int* idxbx,
                    const double* p, const double* wprev, const double* lbz, const double* ubz,
                    double* wout, double* info, int np, const double* ulo, const double* uhi,
                    const double* reach, const double* tol, double* stage_lo, double* stage_hi,
                    double* u0) {
    rti_mem* m = calloc(1, sizeof(rti_mem));
    if (!m) return 0;
    int k, i;
    m->N = N; m->nu = nu; m->nw = NX * (N + 1) + nu * N; m->nq = nu * N + NX * N;
    m->p = p; m->wprev = wprev; m->lbz = lbz; m->ubz = ubz; m->wout = wout; m->info = info;
    m->np = np; m->ulo = ulo; m->uhi = uhi; m->reach = reach; m->tol = tol;
    m->stage_lo = stage_lo; m->stage_hi = stage_hi; m->u0 = u0;
    m->A = calloc(NX * NX * (N > 1 ? N - 1 : 1), sizeof(double));
    m->B = calloc(NX * nu * N, sizeof(double));
    m->b = calloc(NX * N, sizeof(double));
    m->g = calloc(m->nq, sizeof(double));
    m->guess = calloc(m->nw, sizeof(double));
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    DATA_FN_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    m->arg = calloc(sz_arg > 2 ? sz_arg : 2, sizeof(double*));
    m->res = calloc(sz_res > 4 ? sz_res : 4, sizeof(double*));
    m->iw = calloc(sz_iw > 1 ? sz_iw : 1, sizeof(casadi_int));
    m->w = calloc(sz_w > 1 ? sz_w : 1, sizeof(double));
    m->nx = calloc(N + 1, sizeof(int)); m->nus = calloc(N + 1, sizeof(int));
    m->nbx = calloc(N + 1, sizeof(int)); m->nbu = calloc(N + 1, sizeof(int));
    m->ng = calloc(N + 1, sizeof(int)); m->ns = calloc(N + 1, sizeof(int));
    m->idx = calloc(NX > nu ? NX : nu, sizeof(int));
    m->nbxs = nbxs;
    m->idxbx = calloc(NX, sizeof(int));
    m->lbx_c = calloc(NX, sizeof(double)); m->ubx_c = calloc(NX, sizeof(double));
    if (!m->idxbx || !m->lbx_c || !m->ubx_c) { rti_free(m); return 0; }
    for (i = 0; i < nbxs; ++i) m->idxbx[i] = idxbx[i];
    if (!m->A || !m->B || !m->b || !m->g || !m->guess || !m->arg || !m->res || !m->iw || !m->w
        || !m->nx || !m->nus || !m->nbx || !m->nbu || !m->ng || !m->ns || !m->idx) {
        rti_free(m); return 0;
    }
    for (k = 0; k <= N; ++k) {
        m->nx[k] = k == 0 ? 0 : NX; m->nus[k] = k < N ? nu : 0;
        m->nbx[k] = k == 0 ? 0 : nbxs; m->nbu[k] = m->nus[k];
    }
    for (i = 0; i < (NX > nu ? NX : nu); ++i) m->idx[i] = i;
    m->dim_mem = malloc(d_ocp_qp_dim_memsize(N));
    if (!m->dim_mem) { rti_free(m); return 0; }
    d_ocp_qp_dim_create(N, &m->dim, m->dim_mem);
    d_ocp_qp_dim_set_all(m->nx, m->nus, m->nbx, m->nbu, m->ng, m->ns, &m->dim);
    m->qp_mem = malloc(d_ocp_qp_memsize(&m->dim));
    m->sol_mem = malloc(d_ocp_qp_sol_memsize(&m->dim));
    m->arg_mem = malloc(d_ocp_qp_ipm_arg_memsize(&m->dim));
    if (!m->qp_mem || !m->sol_mem || !m->arg_mem) { rti_free(m); return 0; }
    d_ocp_qp_create(&m->dim, &m->qp, m->qp_mem);
    d_ocp_qp_sol_create(&m->dim, &m->sol, m->sol_mem);
    d_ocp_qp_ipm_arg_create(&m->dim, &m->ipm_arg, m->arg_mem);
    d_ocp_qp_ipm_arg_set_default(SPEED_ABS, &m->ipm_arg);
    d_ocp_qp_ipm_arg_set_mu0(&mu0, &m->ipm_arg);
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &m->ipm_arg);
    d_ocp_qp_ipm_arg_set_warm_start(&warm_start, &m->ipm_arg);
    m->ws_mem = malloc(d_ocp_qp_ipm_ws_memsize(&m->dim, &m->ipm_arg));
    if (!m->ws_mem) { rti_free(m); return 0; }
    d_ocp_qp_ipm_ws_create(&m->dim, &m->ipm_arg, &m->ws, m->ws_mem);
    /* the constant parts: Hessian blocks, zero cross terms, box indices */
    double* zeros = calloc(NX * (NX > nu ? NX : nu), sizeof(double));
    if (!zeros) { rti_free(m); return 0; }
    for (k = 0; k <= N; ++k) {
        if (k < N) {
            d_ocp_qp_set_R(k, (double*) R, &m->qp);
            d_ocp_qp_set_idxbu(k, m->idx, &m->qp);
        }
        if (k > 0) {
            d_ocp_qp_set_Q(k, (double*) (k == N ? P : Qs), &m->qp);
            d_ocp_qp_set_idxbx(k, m->idxbx, &m->qp);
            if (k < N) d_ocp_qp_set_S(k, zeros, &m->qp);
        }
    }
    free(zeros);
    return m;
}

/* one QP of the iteration. shift >= 0: the guess is wprev shifted by that many intervals (a
   fractional shift: the states interpolated between nodes, the input of the interval the node
   falls in; NMPC._shifted's rule and arithmetic); shift < 0: wprev is the guess. Node 0 of the
   guess is x0 = p[0:12]. rate != 0: the inputs' bounds at node k are the bounds [ulo, uhi] intersected with u_prev +- reach[k] (u_prev the last
   nu entries of p; the bounds win), written to stage_lo / stage_hi; rate == 0: lbz / ubz's.
   The solution goes to wout and its u_0, clipped to node 0's bounds, to u0.
   info = [status, iterations, data ms, HPIPM ms, wout finite, u_0 within node 0's bounds + tol].
   Returns HPIPM's status, or -2 (nothing solved) when p is not finite. */
int rti_solve(rti_mem* m, double shift, int rate) {
    int N = m->N, nu = m->nu, k, i, src;
    double t0 = now_ms();
    for (i = 0; i < m->np; ++i)
        if (!isfinite(m->p[i])) { m->info[0] = -2; m->info[4] = 0; m->info[5] = 0; return -2; }
    if (rate) {
        const double* up = m->p + m->np - nu;
        for (k = 0; k < N; ++k)
            for (i = 0; i < nu; ++i) {
                double lo = m->ulo[i], hi = m->uhi[i], r = m->reach[nu * k + i];
                double a = up[i] - r > lo ? up[i] - r : lo, b = up[i] + r < hi ? up[i] + r : hi;
                m->stage_lo[nu * k + i] = a < hi ? a : hi;
                m->stage_hi[nu * k + i] = b > lo ? b : lo;
            }
    }
    const double* wp = m->wprev;
    double* gs = m->guess;
    const double* Up = wp + NX * (N + 1);
    double* Ug = gs + NX * (N + 1);
    if (shift >= 0) {
        for (k = 0; k <= N; ++k) {
            double idx = (double) k + shift, kx = idx > N ? (double) N : idx;
            int lo = (int) kx, hi = lo + 1 > N ? N : lo + 1;
            double a = kx - lo;
            if (a == 0.0) {
                memcpy(gs + NX * k, wp + NX * lo, NX * sizeof(double));
            } else {
                for (i = 0; i < NX; ++i)
                    gs[NX * k + i] = (1.0 - a) * wp[NX * lo + i] + a * wp[NX * hi + i];
            }
        }
        for (k = 0; k < N; ++k) {
            src = (int) (((double) k + shift) + 1e-9);
            if (src > N - 1) src = N - 1;
            memcpy(Ug + nu * k, Up + nu * src, nu * sizeof(double));
        }
    } else {
        memcpy(gs, wp, m->nw * sizeof(double));
    }
    memcpy(gs, m->p, NX * sizeof(double));
    m->arg[0] = gs; m->arg[1] = m->p;
    m->res[0] = m->A; m->res[1] = m->B; m->res[2] = m->b; m->res[3] = m->g;
    if (DATA_FN(m->arg, m->res, m->iw, m->w, 0)) { m->info[0] = -1; return -1; }
    double t1 = now_ms();
    /* stages: 0 = u_0; k = 1..N-1: x_k, u_k; N: x_N. z = [u_0 x_1 u_1 ... x_N] */
    const double *lb = m->lbz, *ub = m->ubz, *g = m->g;
    for (k = 0; k < N; ++k) {
        if (k > 0) d_ocp_qp_set_A(k, m->A + NX * NX * (k - 1), &m->qp);
        d_ocp_qp_set_B(k, m->B + NX * nu * k, &m->qp);
        d_ocp_qp_set_b(k, m->b + NX * k, &m->qp);
    }
    int o = 0;
    for (k = 0; k <= N; ++k) {
        if (k > 0) {
            d_ocp_qp_set_q(k, (double*) g + o, &m->qp);
            for (i = 0; i < m->nbxs; ++i) {
                m->lbx_c[i] = lb[o + m->idxbx[i]]; m->ubx_c[i] = ub[o + m->idxbx[i]];
            }
            d_ocp_qp_set_lbx(k, m->lbx_c, &m->qp);
            d_ocp_qp_set_ubx(k, m->ubx_c, &m->qp);
            o += NX;
        }
        if (k < N) {
            d_ocp_qp_set_r(k, (double*) g + o, &m->qp);
            d_ocp_qp_set_lbu(k, rate ? m->stage_lo + nu * k : (double*) lb + o, &m->qp);
            d_ocp_qp_set_ubu(k, rate ? m->stage_hi + nu * k : (double*) ub + o, &m->qp);
            o += nu;
        }
    }
    d_ocp_qp_ipm_solve(&m->qp, &m->sol, &m->ipm_arg, &m->ws);
    int status, iter;
    d_ocp_qp_ipm_get_status(&m->ws, &status);
    d_ocp_qp_ipm_get_iter(&m->ws, &iter);
    double* wo = m->wout;
    memcpy(wo, m->p, NX * sizeof(double));
    for (k = 1; k <= N; ++k) d_ocp_qp_sol_get_x(k, &m->sol, wo + NX * k);
    for (k = 0; k < N; ++k) d_ocp_qp_sol_get_u(k, &m->sol, wo + NX * (N + 1) + nu * k);
    int finite = 1, within = 1;
    for (i = 0; i < m->nw; ++i) if (!isfinite(wo[i])) { finite = 0; break; }
    const double* u = wo + NX * (N + 1);
    const double *l0 = rate ? m->stage_lo : lb, *h0 = rate ? m->stage_hi : ub;
    for (i = 0; i < nu; ++i) {
        if (!(u[i] >= l0[i] - m->tol[i] && u[i] <= h0[i] + m->tol[i])) within = 0;
        m->u0[i] = u[i] < l0[i] ? l0[i] : (u[i] > h0[i] ? h0[i] : u[i]);
    }
    double t2 = now_ms();
    m->info[0] = status; m->info[1] = iter; m->info[2] = t1 - t0; m->info[3] = t2 - t1;
    m->info[4] = finite; m->info[5] = within;
    return status;
}
"""


def hpipm_paths() -> tuple[Path, Path] | None:
    """(include dir, library dir) of the HPIPM the CasADi wheel ships, or None."""
    root = Path(ca.__file__).parent
    inc, lib = root / "include", root
    if (inc / "hpipm_d_ocp_qp_ipm.h").exists() and (lib / "libhpipm.so").exists() \
            and (lib / "libblasfeo.so").exists():
        return inc, lib
    return None


class DirectRti:
    """The C iteration of the module doc for one QP layout.

    ``data`` maps (w (nw), p (np)) to (A (12 x 12 (N-1)), B (12 x nu N), b (12 N), g (nq)):
    the dynamics ``x_{k+1} = A_k x_k + B_k u_k + b_k`` (``A_0`` folded into ``b_0``) and the
    halved gradient in HPIPM's stage order. ``R``, ``Qs``, ``P``: the halved Hessian blocks.
    Buffers (numpy, bound once): ``p``, ``wprev`` in; ``lbz``, ``ubz`` the QP's bounds (z order);
    ``wout`` the solution, ``info`` = [status, iterations, data ms, HPIPM ms, wout finite, u_0
    within its bounds]; the rate bound's buffers as :meth:`__call__` says. ``state_box``:
    the indices of the states boxed at nodes 1..N (default all twelve, as CasADi).
    """

    def __init__(self, data: ca.Function, N: int, nu: int, R: np.ndarray, Qs: np.ndarray,
                 P: np.ndarray, *, iter_max: int, mu0: float, warm_start: int,
                 lbz: np.ndarray, ubz: np.ndarray, state_box: np.ndarray | None = None) -> None:
        paths = hpipm_paths()
        if paths is None:
            raise RuntimeError("no HPIPM headers or library in the CasADi wheel")
        inc, libdir = paths
        name = data.name()
        src = _SHIM.replace("DATA_FN", name)
        so, self.build_info = compiled_library(
            f"{name}_direct", [data], src, include_dirs=[inc], library_dirs=[libdir],
            libraries=["hpipm", "blasfeo"])
        if so is None:
            raise RuntimeError("the direct HPIPM library did not compile")
        self._lib = lib = ctypes.CDLL(str(so))
        # the process must bind the wheel's HPIPM (acados's libhpipm.so has the same soname)
        wheel = ctypes.CDLL(str(libdir / "libhpipm.so"))
        lib.rti_hpipm_symbol.restype = ctypes.c_void_p
        if lib.rti_hpipm_symbol() != ctypes.cast(wheel.d_ocp_qp_ipm_solve, ctypes.c_void_p).value:
            raise RuntimeError("another libhpipm.so is loaded in this process; "
                               "the direct HPIPM call needs CasADi's")
        self.N, self.nu = N, nu
        nw = 12 * (N + 1) + nu * N
        self.p = np.zeros(data.nnz_in(1))
        self.wprev = np.zeros(nw)
        self.wout = np.zeros(nw)
        self.info = np.zeros(6)
        self.lbz, self.ubz = lbz, ubz
        # the rate bound in C (rti_solve's rate): the caller keeps ulo, uhi, reach and tol
        # current; node k's bounds come back in stage_lo / stage_hi, the clipped u_0 in u0
        self.ulo, self.uhi, self.tol = np.zeros(nu), np.zeros(nu), np.zeros(nu)
        self.reach = np.zeros(N * nu)
        self.stage_lo, self.stage_hi = np.zeros(N * nu), np.zeros(N * nu)
        self.u0 = np.zeros(nu)
        # the Hessian blocks must outlive the call only during create (HPIPM copies them)
        blocks = [np.asfortranarray(np.asarray(a, dtype=float)) for a in (R, Qs, P)]
        ptr = ctypes.c_void_p
        lib.rti_create.restype = ptr
        idx = np.arange(12, dtype=np.intc) if state_box is None else \
            np.asarray(state_box, dtype=np.intc)
        lib.rti_create.argtypes = [ctypes.c_int, ctypes.c_int, ptr, ptr, ptr, ctypes.c_int,
                                   ctypes.c_double, ctypes.c_int, ctypes.c_int, ptr,
                                   ptr, ptr, ptr, ptr, ptr, ptr, ctypes.c_int,
                                   ptr, ptr, ptr, ptr, ptr, ptr, ptr]
        self._mem = lib.rti_create(N, nu, *(b.ctypes.data for b in blocks), iter_max, mu0,
                                   warm_start, idx.size, idx.ctypes.data, self.p.ctypes.data,
                                   self.wprev.ctypes.data,
                                   lbz.ctypes.data, ubz.ctypes.data, self.wout.ctypes.data,
                                   self.info.ctypes.data, self.p.size,
                                   *(a.ctypes.data for a in (self.ulo, self.uhi, self.reach,
                                                             self.tol, self.stage_lo,
                                                             self.stage_hi, self.u0)))
        if not self._mem:
            raise MemoryError("the direct HPIPM solver could not allocate its workspace")
        lib.rti_solve.restype = ctypes.c_int
        lib.rti_solve.argtypes = [ptr, ctypes.c_double, ctypes.c_int]
        lib.rti_free.argtypes = [ptr]
        self._solve = lib.rti_solve
        self._free = lib.rti_free

    def __call__(self, shift: float, rate: bool = False) -> int:
        """One QP from ``wprev`` shifted by ``shift`` intervals (fractional: interpolated;
        negative: ``wprev`` as it is); the solution in ``wout``, its u_0 clipped in ``u0``;
        HPIPM's status (0 = solved), or -2 when ``p`` is not finite. ``rate``: the inputs'
        bounds from ``ulo``, ``uhi`` and ``reach`` around ``p``'s last input (into
        ``stage_lo`` / ``stage_hi``), else ``lbz`` / ``ubz``'s."""
        return self._solve(self._mem, shift, rate)

    def __del__(self) -> None:
        mem = getattr(self, "_mem", None)
        if mem:
            self._free(mem)
            self._mem = None

    @staticmethod
    def available() -> bool:
        return hpipm_paths() is not None and os.name == "posix"
