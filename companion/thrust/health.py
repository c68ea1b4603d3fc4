"""A dead or stuck thruster, named from an estimate of the wrench the vehicle did not get.

The evidence is the L1's estimate, or with NMPC alone the Kalman filter's disturbance estimate
(:meth:`companion.service.flight.Flight._watch_thrusters`). The L1 (:mod:`companion.control.l1`)
estimates ``sigma``, the wrench the vehicle receives on top of the
one the controller believes it applied (``tau``). The allocation turns ``tau`` into thrusts
``f`` (``tau ~ B f``, :mod:`companion.thrust.allocation`). If thruster ``j`` delivers ``g_j`` instead
of its commanded ``f_j`` (``g_j = 0``: dead; ``g_j = f_j(T)``: stuck at the failure time ``T``),
the vehicle receives ``B f - B[:, j] (f_j - g_j)``, so from one tick later::

    sigma_hat(k) ~ d + (B f(k-1) - tau(k-1)) - B[:, j] (f_j(k-1) - g_j)            (1)

with ``d`` the environment's slowly varying part (current, model error) and ``B f - tau`` the
allocation's own deficit when it saturated (known: subtracted). Write ``y(k) = sigma_hat(k) -
(B f(k-1) - tau(k-1)) - d_hat`` with ``d_hat`` the mean of the same quantity over a *baseline*
window that ends where the test window begins (``baseline_s`` before ``window_s``): what was
normal just before. Under hypothesis ``H_j`` (thruster j failed), ``y`` lies along the column
``b_j = B[:, j]`` and follows its commanded thrust::

    y(k) = b_j (s - a f_j(k-1)) + e(k),      a ~ 1 (the whole thrust lost), s = a g_j      (2)

That is the L1's ``sigma_hat``, which follows a change of thrust within a tick. The filter's
disturbance estimate (:mod:`companion.estimation.kalman`) is a
random walk fused against the measurements, and follows a step of force as a first-order lag:
fitted on twelve campaign runs with motor 5 dead, 0.1-1 s. Given such an evidence, the
commanded thrusts go through the same lag (``response_s``, :data:`FILTER_RESPONSE_S`) before
the fit: ``f_j`` below is then the lagged thrust. Without it, the filter's disturbance did not
follow ``f_j`` closely enough for ``R2`` and the watch named a motor dead from the start in 9 of
36 campaign runs with motor 5 dead flown by NMPC alone (28 of 36 with the lag of 1 s; 0.25 s:
18; 0.5 s: 26). With the L1 on, the same evidence named a dead motor more often than the L1's
own ``sigma_hat`` (full campaign: 255 against 151 of 336 runs) but the L1 + NMPC runs failed a
little more often (30 against 27 of 404 feasible runs), so the L1 keeps its own.

Both ``a`` and ``s`` act along ``b_j``: with the weighted inner product ``<u, v> = u^T W v``
(``W = diag(1, 1, 1, 1/l^2, 1/l^2, 1/l^2)``, ``l = torque_scale_m``, torques as forces at
``l``), the least-squares fit of (2) over the window is the projection ``z(k) = <b_j, y(k)> /
<b_j, b_j>`` (the deficit seen along the column), and a line fit ``z = s - a f_j`` over the
window. Its statistics:

- ``a_j``, the fitted fraction of the thrust lost (dead or stuck: 1; up to ~1.6 while the window
  straddles the failure, when the L1 has begun to raise the thrust the dead thruster no longer
  gives);
- ``R2_j = 1 - sum ||y - b_j (s - a f_j)||_W^2 / sum ||y||_W^2``: how much of the change of
  ``sigma_hat`` the column of thruster j explains, in direction (the part of ``y`` orthogonal
  to ``b_j`` is unexplained) and in time (``z`` must follow ``f_j``, not only sit along ``b_j``);
- ``E_j = sqrt(sum ||b_j (s - a f_j)||_W^2 / n)``, the explained size (N): small changes of
  ``sigma_hat`` (noise, a thruster that is commanded little) are not evidence.

Thruster j is a candidate at a tick when ``a_min <= a_j <= a_max``, ``R2_j >= r2_min``,
``E_j >= explained_min`` and no other thruster comes within ``margin`` of its ``R2``
(the columns of one group of the Heavy differ only in their moments), and unless every working
thruster losing one common fraction ``c`` of its thrust, ``y = s - c B f`` (a model error of mass
or added mass, which follows the whole commanded wrench), explains the variation of ``y`` better
than the column does by ``-uniform_margin`` of its variance (0.1). On a 384-run slice of the
campaign this cut the healthy motors named in intact runs from 19 to 13 (NMPC alone) and 17 to 12
(L1 + NMPC) of 64, with the same feasible failures (10 and 8 of 150) and 84 instead of 91 (51
instead of 57) dead motors named right of 128; a margin of -0.05 gave the same, +0.15 (blocking
when the common loss comes within 0.15) halved the motor-5 namings. It is *named* when it has
been the candidate on ``confirm_s`` of consecutive ticks (hysteresis: one tick that disagrees
resets the count). With the defaults (1 s window, 0.25 s confirmation, one tick of lag) a
thruster that is commanded is named about 0.5-1.5 s after it fails; one that is never
commanded cannot be told from a healthy one, nor does it matter until it is. Once named, a
thruster stays failed (the re-planned allocation no longer commands it, so there is nothing left
to test) and the others keep being tested. Motors declared failed in the vehicle file
(``thrusters.failed`` of ``config/vehicle/*.yaml``, :attr:`ThrusterConfig.failed`) are
allocated nothing from the start and are not tested.

A thruster dead from the start (before engage, or since the last naming) leaves no "normal"
to compare with: its deficit is in the baseline too. Until the baseline is full, the window is
judged against its own mean instead (``start_centred``). The fit's intercept ``s`` absorbs a
constant along the column either way; only the variation of ``f_j`` within the window names it.
On a 336-run slice of the full campaign (every motor dead from the start), this named the dead
motor right in 39 instead of 37 of 56 runs per dead motor with NMPC alone, and 37 instead of 29
(motor 1) with L1 + NMPC, after 3.2 instead of 3.8 s (NMPC) and 2.9 instead of 5.1 s (L1) in the
median, with as many healthy motors named in intact runs (10 and 11, against 10 and 9, of 56).
Judged that way, a clean start (ideal sensors, no model error, L1 + NMPC) once named a healthy
motor 2 at 2.5 s from a fit that explained 1.1-1.4 N; ``explained_min`` is 1.5 N for it (1 N
before). The slice gave the same rows at 1, 1.5 and 2 N: no campaign naming, right or wrong,
rests on less than 2 N.

The detector is pure: it sees numbers (no clock, no link) and never changes the control; the
caller re-plans (:func:`replan_allocator`) and reports (:meth:`ThrusterFailure.message`).
Re-planning the wrench-level presets: a new :class:`Allocator` with the motor failed; the
NMPC's wrench box is fixed when its QP is built (``nmpc.tau_max``; no runtime bound), so it
keeps planning within the eight-thruster box and the bounded allocation of the seven absorbs
the rest.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import casadi as ca
import numpy as np

from companion.codegen import FastCall, compiled
from companion.thrust.allocation import Allocator
from companion.thrust.thrusters import ThrusterConfig

__all__ = ["FILTER_RESPONSE_S", "HealthConfig", "ThrusterFailure", "ThrusterHealth", "column_fits",
           "fits_function", "diagonal_twin", "left_out", "pushes_vertically", "replan_allocator"]

log = logging.getLogger(__name__)

#: s: the response time of the filter's disturbance estimate to a step of force, as the watch
#: models it (module doc: measured 0.1-1 s; 1 s named the most dead motors in the campaign)
FILTER_RESPONSE_S = 1.0


@dataclass(frozen=True)
class HealthConfig:
    """Tuning of :class:`ThrusterHealth` (module doc); times in s, ``explained_min`` in N."""

    window_s: float = 1.0
    baseline_s: float = 2.0
    confirm_s: float = 0.25
    lag_ticks: int = 1
    r2_min: float = 0.7
    margin: float = 0.15
    a_min: float = 0.5
    a_max: float = 1.7
    explained_min: float = 1.5
    torque_scale_m: float = 0.2
    uniform_margin: float | None = -0.1     # None: no common-loss comparison (module doc)
    start_centred: bool = True              # judge before the baseline is full (module doc)

    def __post_init__(self) -> None:
        for name in ("window_s", "baseline_s", "confirm_s", "explained_min", "torque_scale_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"HealthConfig.{name} = {v!r}: must be a number > 0")
        if not (isinstance(self.lag_ticks, int) and 0 <= self.lag_ticks <= 10):
            raise ValueError(f"HealthConfig.lag_ticks = {self.lag_ticks!r}: must be an integer in [0, 10]")
        if not (0.0 < self.r2_min <= 1.0 and 0.0 <= self.margin < 1.0):
            raise ValueError("HealthConfig: need 0 < r2_min <= 1 and 0 <= margin < 1")
        if not (0.0 < self.a_min < self.a_max):
            raise ValueError("HealthConfig: need 0 < a_min < a_max")
        if self.uniform_margin is not None and not (isinstance(self.uniform_margin, (int, float))
                                                    and -1.0 < self.uniform_margin < 1.0):
            raise ValueError(f"HealthConfig.uniform_margin = {self.uniform_margin!r}: must be None or in (-1, 1)")


@dataclass(frozen=True)
class ThrusterFailure:
    """A thruster judged failed: motor number (1..n), when (the caller's clock, s), the fit."""

    motor: int
    t: float
    confidence: float      # R2 of the fit (module doc), in [0, 1]
    loss: float            # fitted gain a of (2): ~1 (above 1 while the window straddles T)
    explained_n: float     # size of the explained change of sigma_hat, N
    by_check: bool = False  # named by the engage check (companion.thrust.check), not the watch

    def message(self) -> str:
        """One line for the log and the Rerun event."""
        how = ("failed the engage check (dead): the disturbance estimate follows its share of the "
               "check's thrusts") if self.by_check else \
            "failed (dead or stuck): the disturbance estimate follows its column"
        return (f"thruster {self.motor} {how} (R2 {self.confidence:.2f}, loss gain {self.loss:.2f}, "
                f"1 = all of its thrust; {self.explained_n:.1f} N explained); re-planning on the others")


def wrench_weights(torque_scale_m: float) -> np.ndarray:
    """The diagonal of ``W`` (module doc): forces as they are, torques as forces at
    ``torque_scale_m``."""
    return np.array([1.0] * 3 + [1.0 / torque_scale_m ** 2] * 3)


def column_fits(y: np.ndarray, F: np.ndarray, B: np.ndarray, w: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit (2) of the module doc for every column at once: ``(a, R2, E)``, each (m,).

    ``y`` (n, 6) the deficits relative to the baseline, ``F`` (n, m) the commanded thrusts,
    ``B`` (6, m) the columns, ``w`` (6,) the weights. ``R2`` is in [0, 1] (0 for a column when
    ``y`` or its thrusts have no variation to explain); ``E`` in the units of ``y``.
    """
    n, m = F.shape
    zeros = np.zeros(m)
    BW = B * w[:, None]                                   # (6, m)
    bb = np.einsum("im,im->m", B, BW)
    total = float(np.einsum("ki,ki,i->", y, y, w))
    if n < 3 or total <= 0.0:
        return zeros, zeros.copy(), zeros.copy()
    ok = bb > 0.0
    Z = (y @ BW) / np.where(ok, bb, 1.0)                  # (n, m)
    fm, zm = F.mean(axis=0), Z.mean(axis=0)
    fc = F - fm
    sff = np.einsum("km,km->m", fc, fc)
    ok &= sff > 1e-12 * np.maximum(1.0, fm * fm) * n
    a = np.where(ok, -np.einsum("km,km->m", fc, Z - zm) / np.where(ok, sff, 1.0), 0.0)
    fit = zm - a * fc                                     # s - a f_j over the window, along b_j
    explained = np.where(ok, np.einsum("km,km->m", fit, fit) * bb, 0.0)
    # ||y - b_j fit||^2 = ||y||^2 - 2 fit . (b_j^T W y) + fit^2 ||b_j||^2 = total - explained
    # (the line fit's normal equations make the cross term equal to the explained part)
    r2 = np.clip(explained / total, 0.0, 1.0)
    return a, r2, np.sqrt(explained / n)


def fits_function(B: Any, w: Any, rows: int) -> ca.Function:
    """:func:`column_fits` for windows of ``rows`` rows as one CasADi function of ``(y, F)``
    (``rows`` x 6 and ``rows`` x m, column-major) to ``(a, R2, E)``, ``B`` and ``w`` built in:
    compiled (:func:`companion.codegen.compiled`), the watch's fit is one call a tick instead
    of some twenty numpy operations on small arrays (~0.07 ms; several times that inside the
    loop). The same sums in another order: equal to :func:`column_fits` to rounding."""
    B = np.array(B, dtype=float)
    w = np.array(w, dtype=float).ravel()
    m, n = B.shape[1], int(rows)
    BW = B * w[:, None]
    bb = np.einsum("im,im->m", B, BW)
    y, F = ca.SX.sym("y", n, 6), ca.SX.sym("F", n, m)
    zeros = ca.SX.zeros(m, 1)
    total = ca.sum1(ca.sum2((y * y) @ ca.DM(w)))
    Z = (y @ ca.DM(BW)) / ca.repmat(ca.DM(np.where(bb > 0.0, bb, 1.0)).T, n, 1)   # (n, m)
    fm, zm = ca.sum1(F) / n, ca.sum1(Z) / n                              # (1, m)
    fc = F - ca.repmat(fm, n, 1)
    sff = ca.sum1(fc * fc)
    ok = ca.logic_and(ca.DM(bb > 0.0).T, sff > 1e-12 * ca.fmax(1.0, fm * fm) * n)
    a = ca.if_else(ok, -ca.sum1(fc * (Z - ca.repmat(zm, n, 1))) / ca.if_else(ok, sff, 1.0), 0.0)
    fit = ca.repmat(zm, n, 1) - ca.repmat(a, n, 1) * fc
    explained = ca.if_else(ok, ca.sum1(fit * fit) * ca.DM(bb).T, 0.0)
    judged = ca.logic_and(n >= 3, total > 0.0)
    r2 = ca.if_else(judged, ca.fmin(ca.fmax(explained / ca.if_else(judged, total, 1.0), 0.0), 1.0), zeros.T)
    a = ca.if_else(judged, a, zeros.T)
    e = ca.if_else(judged, ca.sqrt(explained / n), zeros.T)
    return ca.Function(f"watch_fits_{m}x{n}", [y, F], [a.T, r2.T, e.T], ["y", "F"], ["a", "r2", "e"])


@functools.lru_cache(maxsize=16)
def _compiled_fits(B: tuple, w: tuple, rows: int) -> ca.Function:
    """:func:`fits_function` compiled, built once per process for a geometry, weighting and
    window (a watch is made at every preflight, and per run in the campaign; building the graph
    took ~0.03 s)."""
    return compiled(fits_function(np.array(B), np.array(w), rows))[0]


class _Rows:
    """The last ``cap`` rows of width ``k``, oldest first, as one contiguous view without a copy:
    each row is written twice, at its slot and ``cap`` slots later, so the window never wraps.
    (A deque of rows cost a (cap, k) array built every tick: ~30 us of the watch's ~0.25 ms.)"""

    def __init__(self, cap: int, k: int) -> None:
        self.cap = int(cap)
        self._buf = np.zeros((2 * self.cap, int(k)))
        self._i = 0          # the slot the next row goes to
        self._n = 0

    def append(self, row: np.ndarray) -> None:
        i = self._i
        self._buf[i] = row
        self._buf[i + self.cap] = row
        self._i = i + 1 if i + 1 < self.cap else 0
        if self._n < self.cap:
            self._n += 1

    def view(self) -> np.ndarray:
        """The rows held, oldest first (a view: valid until the next append)."""
        end = self._i + self.cap
        return self._buf[end - self._n:end]

    def clear(self) -> None:
        self._i = self._n = 0

    def __len__(self) -> int:
        return self._n


class ThrusterHealth:
    """Names a failed thruster from a disturbance estimate (the filter's or the L1's) and the
    commanded thrusts (module doc).

    ``B`` (6 x n) is the allocation matrix (:attr:`Allocator.B`), ``period`` the tick (s);
    ``declared`` are motors already known failed (not tested). Feed :meth:`update` every tick.
    """

    def __init__(self, B: Any, period: float, *, declared: Iterable[int] = (),
                 config: HealthConfig | None = None) -> None:
        self.B = np.array(B, dtype=float)
        if self.B.ndim != 2 or self.B.shape[0] != 6 or not np.isfinite(self.B).all():
            raise ValueError(f"B must be a finite 6 x n matrix, got shape {self.B.shape}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period = {period!r}: must be > 0 s")
        self.cfg = config or HealthConfig()
        self.n = self.B.shape[1]
        self.period = float(period)
        c = self.cfg
        self._w = wrench_weights(c.torque_scale_m)
        self._nw = max(3, int(round(c.window_s / period)))
        self._nb = max(1, int(round(c.baseline_s / period)))
        self._nconfirm = max(1, int(round(c.confirm_s / period)))
        self.failed: set[int] = {int(m) for m in declared}
        bad = sorted(m for m in self.failed if not 1 <= m <= self.n)
        if bad:
            raise ValueError(f"declared failed motors {bad} do not exist (1..{self.n})")
        self.failures: list[ThrusterFailure] = []
        self._response = 0.0                      # s: the evidence's lag the history was built on
        self._fits = FastCall(_compiled_fits(tuple(map(tuple, self.B)), tuple(self._w), self._nw))
        self.reset()

    def reset(self) -> None:
        """Forget the history (e.g. at engage); the failed set is kept."""
        self._pending: deque[tuple[np.ndarray, np.ndarray]] = deque()
        self._d = _Rows(self._nw + self._nb, 6)         # deficits (6,)
        self._f = _Rows(self._nw + self._nb, self.n)    # thrusts paired with them
        self._candidate: int | None = None
        self._count = 0
        self._lagged: np.ndarray | None = None    # the thrusts through the evidence's lag
        self.last: dict[int, tuple[float, float, float]] = {}   #: motor -> (a, R2, E), last tick

    def update(self, t: float, sigma_hat: Any, f_cmd: Any, tau_cmd: Any = None, *,
               response_s: float = 0.0) -> int | None:
        """One tick: ``sigma_hat`` (6,) of this tick's L1 update, ``f_cmd`` (n,) the thrusts this
        tick commands, ``tau_cmd`` (6,) the wrench they were allocated for (None: ``B f_cmd``,
        no saturation deficit); ``response_s`` the evidence's first-order lag (0: the L1's,
        within ``lag_ticks``; :data:`FILTER_RESPONSE_S` for the filter's disturbance; a change
        restarts the history). Returns the motor number (1..n) named failed at this tick, else
        None; each motor is named once (then in :attr:`failed` and :attr:`failures`).
        Non-finite input is skipped (the history restarts: no evidence from it).
        """
        s = np.asarray(sigma_hat, dtype=float).ravel()
        f = np.asarray(f_cmd, dtype=float).ravel()
        tau = None if tau_cmd is None else np.asarray(tau_cmd, dtype=float).ravel()
        if s.size != 6 or f.size != self.n or (tau is not None and tau.size != 6):
            raise ValueError(f"expected sigma_hat (6,), f_cmd ({self.n},), tau_cmd (6,)")
        if not (np.isfinite(s).all() and np.isfinite(f).all()
                and (tau is None or np.isfinite(tau).all())):
            self.reset()
            return None
        deficit = np.zeros(6) if tau is None else self.B @ f - tau
        if response_s != self._response:
            self.reset()
            self._response = float(response_s)
        if self._response > 0.0:
            k = -math.expm1(-self.period / self._response)
            f = self._lagged = f if self._lagged is None else self._lagged + k * (f - self._lagged)
        # sigma_hat now is about the thrusts of lag_ticks ago: pair them
        self._pending.append((f, deficit))
        if len(self._pending) <= self.cfg.lag_ticks:
            return None
        f_then, deficit_then = self._pending.popleft()
        self._d.append(s - deficit_then)
        self._f.append(f_then)
        if len(self._d) < (self._d.cap if not self.cfg.start_centred else self._nw):
            return None
        return self._judge(float(t))

    def _uniform_explains(self, y: np.ndarray, F: np.ndarray, motor: int, a: float) -> bool:
        """True when every working thruster losing one common fraction of its thrust (a model
        error: mass, added mass) explains the variation of the deficit about as well as
        ``motor`` alone (within ``uniform_margin`` of the variance): no naming then."""
        m = self.cfg.uniform_margin
        if m is None:
            return False
        yc = y - y.mean(axis=0)
        total = float(np.einsum("ki,ki,i->", yc, yc, self._w))
        if total <= 0.0:
            return False
        alive = [j for j in range(self.n) if j + 1 not in self.failed]
        g = F[:, alive] @ self.B[:, alive].T
        gc = g - g.mean(axis=0)
        gg = float(np.einsum("ki,ki,i->", gc, gc, self._w))
        share_u = 0.0 if gg <= 0.0 else float(np.einsum("ki,ki,i->", gc, yc, self._w)) ** 2 / (gg * total)
        j = motor - 1
        fc = F[:, j] - F[:, j].mean()
        bb = float(self.B[:, j] @ (self._w * self.B[:, j]))
        share_j = a * a * float(fc @ fc) * bb / total
        return share_u >= share_j - m

    def _judge(self, t: float) -> int | None:
        d = self._d.view()
        F = self._f.view()
        nb = len(d) - self._nw
        # what was normal: the baseline before the window; before there is one (at engage, after
        # a naming), the window's own mean (a thruster dead from the start, module doc)
        y = d[nb:] - (d[:nb] if nb >= self._nb else d[nb:]).mean(axis=0)
        Fw = F[nb:]
        call = self._fits               # column_fits, compiled for this window
        call.args[0][:] = y.ravel(order="F")
        call.args[1][:] = Fw.ravel(order="F")
        call()
        a_all, r2_all, e_all = call.res
        fits = {j + 1: (float(a_all[j]), float(r2_all[j]), float(e_all[j]))
                for j in range(self.n) if j + 1 not in self.failed}
        self.last = fits
        c = self.cfg
        best = max(fits, key=lambda m: fits[m][1], default=None)
        cand = None
        if best is not None:
            a, r2, e = fits[best]
            rival = max((fits[m][1] for m in fits if m != best), default=0.0)
            if c.a_min <= a <= c.a_max and r2 >= c.r2_min and e >= c.explained_min \
                    and r2 - rival >= c.margin and not self._uniform_explains(y, Fw, best, a):
                cand = best
        if cand is None or cand != self._candidate:
            self._candidate, self._count = cand, (1 if cand is not None else 0)
        else:
            self._count += 1
        if cand is None or self._count < self._nconfirm:
            return None
        a, r2, e = fits[cand]
        return self.declare(ThrusterFailure(cand, t, r2, a, e))

    def declare(self, failure: ThrusterFailure) -> int:
        """``failure`` named (by this watch, or by the engage check): in :attr:`failed` and
        :attr:`failures` from now on; returns its motor. ValueError for a motor that does not
        exist or is already failed."""
        if not 1 <= failure.motor <= self.n or failure.motor in self.failed:
            raise ValueError(f"motor {failure.motor} cannot be named failed (1..{self.n}, "
                             f"failed: {sorted(self.failed)})")
        self.failed.add(failure.motor)
        self.failures.append(failure)
        self._candidate, self._count = None, 0
        # the history holds the failed thruster's signature: start afresh for the others
        self._d.clear()
        self._f.clear()
        log.warning("%s", failure.message())
        return failure.motor


def pushes_vertically(B: Any, cols: Any) -> bool:
    """Whether thrusters ``cols`` (indexes or a mask) of ``B`` push more up and down than across,
    by their summed |force|: the Heavy's vertical group."""
    f = np.asarray(B, dtype=float)[:3, cols]
    return float(np.abs(f[2]).sum()) > float(np.abs(f[:2]).sum())


def diagonal_twin(B: Any, motor: int, tol: float = 0.05) -> int | None:
    """The vertical thruster whose column has ``motor``'s force and the opposite moments (on the
    Heavy 5 and 8, 6 and 7: the diagonal pairs), if ``motor`` is vertical and has one; else None.

    The engage check tells such twins apart only by the phase of the estimate's moments against
    its forces (:mod:`companion.thrust.check`), and names the wrong one of the pair now and then."""
    B = np.asarray(B, dtype=float)
    j = int(motor) - 1
    bj = B[:, j]
    if not pushes_vertically(B, [j]) or float(np.abs(bj[3:]).max()) <= tol:
        return None
    for k in range(B.shape[1]):
        if k == j:
            continue
        for sign in (1.0, -1.0):        # a column of the other sign: the same line of thrust
            bk = sign * B[:, k]
            if float(np.abs(bk[:3] - bj[:3]).max()) < tol and float(np.abs(bk[3:] + bj[3:]).max()) < tol:
                return k + 1
    return None


def left_out(B: Any, failed: Iterable[int], twins_of: Iterable[int] = ()) -> set[int]:
    """The motors the plan leaves out: those named ``failed`` and the diagonal twin
    (:func:`diagonal_twin`) of each vertical one in ``twins_of``, the motors named by the engage
    check.

    Why. The check's probe gives both of a vertical pair the same sine, so it tells them apart
    only by the moments' phase, and now and then names the wrong one: the plan then counts on the
    dead one and leaves the working one idle. With both out, the other diagonal pair still gives
    pure heave (two thrusters of equal thrust: no roll or pitch moment), so the plan is right
    whichever of the pair is dead. The cost is roll and pitch trim, which the pair left couples
    (one thrust difference makes both) and the vehicle's righting moments give back: in lockstep,
    a motor 5 that the watch named in mid-flight gave 0.16 m of mean error with 8 left out too,
    against 0.013 m with all eight and under 0.03 m with only 5 out. So a motor the watch names
    (by its commanded thrust over time, where the twins differ) keeps its twin in the plan. A
    horizontal pair cannot stand in for the lost one this way: the Heavy's other diagonal pair
    cannot surge without swaying. On the full campaign (1008 runs, against naming one): feasible
    failures NMPC 27 -> 24 and L1 + NMPC 19 -> 18 of 404, all runs 57 -> 54 and 56 -> 51 of 504;
    leaving the twin out after the watch's namings too gave 24 / 19 and 54 / 55."""
    out = {int(m) for m in failed}
    for m in sorted({int(m) for m in twins_of}):
        twin = diagonal_twin(B, m)
        if twin is not None:
            out.add(twin)
    return out


def replan_allocator(thrusters: ThrusterConfig, directions: Sequence[int],
                     failed: Iterable[int]) -> Allocator:
    """The allocation on the thrusters that work: ``thrusters`` with the vehicle's motor
    directions and ``failed`` added to those the configuration already declares failed."""
    cfg = thrusters.with_directions(directions)
    return Allocator(cfg.with_failed(sorted(set(cfg.failed) | {int(m) for m in failed})))
