"""The thruster check at engage: thrusts that cancel on a working vehicle, and a lock-in that
names the thruster that does not give its share.

Why. A thruster dead before engage (a cut cable, a jammed propeller) shows in the disturbance
estimate only as its share of the thrusts the plan commands; the thruster watch
(:mod:`companion.thrust.health`) names it when that share varies enough to be told from the
current and the model error. On the robustness campaign (``config/campaigns/full.yaml``, every
dead motor dead from the start) it named the dead motor in 59-118 of 168 runs per motor and
controller, at a median 2.6-3.5 s after the start, and most of the runs that failed while
feasible had a dead motor. Told the dead motor at 1 s (an oracle), 38 failing seed pairs went
from 27 / 21 failures (NMPC / L1 + NMPC) to 7 / 8; at 2 s, 9 / 9.

What. For ``duration_s`` after the mission starts, the companion adds to the thrusts ``f`` it
commands a probe ``n`` in the null space of the working thrusters' columns (``B n = 0``)::

    n(t) = A s(t) sum_g V[:, g] sin(2 pi h_g t)

``V`` a basis of null(B) with each column scaled to max |V| = 1, built group by group
(:func:`null_basis`: on the Heavy one column holds the four horizontal thrusters and one the
four vertical ones), ``h_g`` one frequency per column,
``A`` the amplitude (N), and ``s(t)`` in [0, 1] the largest scale that keeps ``f + n`` within the
thrust bounds (a saturated thruster: less probe or none). With every thruster working the
vehicle gets ``B (f + n) = B f``: the plan, the L1 and the filter see nothing. With thruster
``j`` dead it misses ``b_j n_j(t)``: a sine at the frequency of ``j``'s column, along ``b_j``.

The lock-in. Over the last ``window_s`` the evidence ``y`` (what the watch reads: the L1's
``sigma_hat``, or with NMPC alone the filter's disturbance estimate) is fitted, for each
column ``g``, by least squares on a constant and on ``S = s sin(w_g t)``, ``C = s cos(w_g t)``
(the probe at any phase: the link's delay and the estimate's lag shift it). The in-band part
``Y_g = a_S S + a_C C`` (6-D in time) is the response to the probe, its moments' part turned
back by the column's ``moment_phase_deg`` (below, "The moments' phase"). For each thruster
``j`` of column ``g``, with the weighted inner product of :mod:`companion.thrust.health`:

- ``gain_j = |<b_j, (a_S, a_C)>| / (<b_j, b_j> A |V_jg|)``, the fraction of its probe missing
  (1: dead);
- ``R2_j``, the share of the in-band energy along ``b_j``;
- ``E_j``, the explained size in N.

Thruster ``j`` is the candidate at a tick when ``R2_j >= r2_min``, no other comes within
``margin``, ``gain_min <= gain_j <= gain_max`` (``gain_min_strong`` instead of ``gain_min`` when
``R2_j >= r2_strong``: below, "A strong fit") and ``E_j >= explained_min``; it is named when it
has been the candidate on ``confirm_s`` of consecutive ticks. The check ends at ``duration_s``,
or as soon as a thruster is named (by it or by the watch, which keeps running).

Its limit: the probe moves all four thrusters of a column with one sine, so two thrusters
whose columns differ only in the sign of the force against the moments (the Heavy's diagonal
pairs: 1 and 4, 5 and 8; 2 and 3, 6 and 7) are told apart only by the moments' phase against
the forces'. The lag of the forces behind the probe was no help: over 42 campaign runs with
motor 1 dead it was spread over the whole circle (the link's delay, the filter's response).

The moments' phase. The estimate's moment response is not in phase with its force response:
over the campaign's seeds 0-13 (212 runs with motor 1 or 5 dead, the fit at 1.5 s) the dead
thruster's moment response led its force response by a median 38-46 deg on the horizontal
column (0.7 Hz; interquartile about 10-80 deg) and 11-16 deg on the vertical one (1.1 Hz;
about -40..35 deg). Projected as they are, a lead beyond 90 deg names the twin. So before the
projection the moments' response of a column is turned back by ``moment_phase_deg`` (its
horizontal, vertical entry, chosen by the column's thrusters' force): 40 and 0 deg. On the
full campaign, against the lock-in without it: feasible runs failed NMPC 29 -> 27 and
L1 + NMPC 21 -> 19 of 404, all runs 59 -> 57 and 59 -> 56 of 504; the dead motor named right
249 -> 258 and 223 -> 233 of 336, named for another 15 -> 14 and 13 -> 8; a healthy motor
named in intact runs 36 -> 27 and 32 -> 28 of 168. On the seeds the phase was not measured on
(14-41) alone: feasible 21 -> 19 and 12 -> 11 of 274, named for another 9 -> 10 and 10 -> 6,
intact namings 25 -> 19 and 21 -> 18.

Vertical twins. A vertical motor and its diagonal twin (:func:`~companion.thrust.health.diagonal_twin`:
5 and 8, 6 and 7) are judged as one candidate: their entry's ``R2`` and ``E`` are those of the
span of both columns (the same force, opposite moments), and it is named by the one of the two
that explains more alone; the confirmation counts ticks of the pair, whichever of the two is
ahead. The flight leaves both out of the plan after a check naming (``health.left_out``), so
which of the two it names changes only the message. Why: with the estimate's moments near a
quarter period off its forces, each twin alone explains about half of the response and the lead
flips between them from tick to tick, so neither was confirmed; with NMPC alone a dead motor 5
went unnamed in 7 of its 15 feasible failures. On the full campaign, against judging each
thruster alone: feasible failures NMPC 24 -> 19 and L1 + NMPC 18 -> 18 of 404, all runs 54 -> 48
and 51 -> 47 of 504; the dead motor itself named 258 -> 266 and 233 -> 257 of 336, another (its
twin, mostly) 14 -> 20 and 8 -> 10; a healthy motor named in intact runs 27 -> 28 and 28 -> 29 of
168.

A strong fit. The estimate follows the probe with less than its full size: the filter's
disturbance estimate on realistic sensors gave a dead vertical motor's pair R2 above 0.9 with a
gain of 0.3-0.45 for seconds (campaign runs 432, 454, 488: named by the watch at 2.9-6.65 s, or
never, each a failure). So a fit that explains at least ``r2_strong`` of the in-band response
needs only ``gain_min_strong`` of the probe missing; a weaker fit still needs ``gain_min``. On
the full campaign, against ``gain_min`` alone: feasible failures NMPC 19 -> 16 and L1 + NMPC
16 -> 14 of 404, all runs 48 -> 43 and 49 -> 44 of 504, a healthy motor named in intact runs
28 -> 29 and 29 -> 30 of 168; ``gain_min`` 0.3 for every fit gave 16 / 16 feasible, 44 / 46 all
and 32 / 33 intact namings. Also measured against it and not kept: ``r2_min`` 0.5 for a fit
whose gain is 0.8-1.25 (a whole motor's share; a dead motor 1's fit explained only 0.4-0.65 at
a full gain in runs 389, 599, 886): 17 / 15 feasible, 45 / 46 all, intact namings 37 / 33; the
probe at 15 N (``engage.thruster_check_n``): 18 / 23, 52 / 58; at 7.5 N: 17 / 20, 48 / 52;
``confirm_s`` 0.15 (the twins' flip that the confirmation was for is now one candidate's):
15 / 16, 42 / 47.
``duration_s`` 6 s instead of 3: the dead motor named in 283 / 283 of 336 (267 / 266), but
for another in 29 / 26 (22 / 16): 17 / 18 feasible, 47 / 48 all. Leaving a vertical motor's
twin in the plan after a check naming (the pair named 5 for a dead 5 in 133 and 8 in 12 of 168
NMPC runs): 19 / 17 feasible, 47 / 51 all. The ceiling: the dead motor told at t = 0 (an
oracle) gives 7 / 9 feasible, 35 / 37 all. ``window_s`` 1.0: 13 / 16 feasible, 41 / 45 all,
intact namings 40 / 39 (29 / 30); 1.25: 18 / 20, 47 / 50: the campaign moves by +-4 runs for a
small change of a knob, so a tuning within that is not evidence either way.

Tried and not kept (full campaign, 1008 runs; feasible failures NMPC / L1 + NMPC of 404, all
runs of 504, dead motor named for another of 336 each):

- the plan kept ``A sum_g |V_jg|`` inside each thrust's range on both sides while the check
  runs, so that the probe is never scaled down (in run 690, motor 5 dead in 0.78 m/s, the plan
  saturated and the probe's scale was 0 on about half the ticks of the lock-in): 18 / 19
  feasible, 51 / 54 all, 26 / 21 named for another, the dead motor named right 267 / 259;
- confirmation on ``confirm_s`` of the last ``2 confirm_s`` of ticks instead of consecutive
  ones (one tick that disagrees no longer restarts it): 16 / 14 feasible, 43 / 44 all, 23 / 17
  named for another: the same as the defaults;
- the check lasting until it has probed ``duration_s`` at full amplitude (saturation scales
  the probe down), within twice that: 17 / 17 feasible, 47 / 48 all, 27 / 18 named for
  another (the dead motor named right 269 / 270, a healthy one in 31 / 30 intact runs);
- no confirmation: 21 / 21 feasible, 51 / 56 all, 23 / 20 named for another (the watch alone:
  27 / 21, 74 / 69, 16 / 6): fewer failures, but a dead 5 taken for 8 three times as often;
- the forces' lag behind the probe within -45..160 deg to tell the pairs apart: 41 / 39
  feasible, motor 1 taken for 4 in 52 / 61 runs;
- the start's slow transient fitted too (``t``, ``t^2``): it took part of the probe with it over
  so short a window (three runs: named at 3.75 s or never, against 1.45 s without);
- telling a candidate from its twin by probing it alone at its column's frequency (1.25-2 s
  more, named when its force response held at least 0.6 of the pair's): 42 / 29 feasible,
  a dead 1 taken for 4 in 22 / 20 runs and a dead 5 for 8 in 27 / 22 (6 / 4 and 6 / 6 with the
  lock-in alone). A thruster probed alone is a real wrench on a working vehicle, and the model's
  error on the motion it gives showed as a response as large as a dead thruster's (over the
  campaign's seeds 0-13 the ratio had a median 0.49 / 0.83 with motor 1 / 5 dead, 0.54 / 1.0
  with the candidate working);
- ``gain_min`` 0.3: 27 / 21 feasible, 56 / 56 all, named for another 17 / 15, a healthy motor
  named in intact runs 40 / 35 (within the seeds' spread of the defaults'); with the check 4 s
  long as well: 26 / 22, 54 / 60, 22 / 21, 41 / 44.

Measured before the moments' phase (``rov-bench campaign``, full.yaml, against the watch alone): feasible
runs failed NMPC 27 -> 29 and L1 + NMPC 21 -> 21 of 404, all runs 74 -> 59 and 69 -> 59 of 504;
the dead motor named right NMPC 226 -> 249 and L1 + NMPC 177 -> 223 of 336 (motor 1: 112 -> 125
and 118 -> 128; motor 5: 114 -> 124 and 59 -> 95), at a median of 2.2-2.45 s (was 2.6-3.45 s);
named for another 16 -> 15 and 6 -> 13; a healthy motor named in intact runs 34 -> 36 and
35 -> 32 of 168.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from companion.thrust.allocation import scale_within
from companion.thrust.health import ThrusterFailure, diagonal_twin, pushes_vertically, wrench_weights

__all__ = ["CheckConfig", "ThrusterCheck", "null_basis"]


@dataclass(frozen=True)
class CheckConfig:
    """Tuning of :class:`ThrusterCheck` (module doc): times in s, forces in N, frequencies in Hz.
    ``duration_s`` and ``amplitude_n`` are companion.yaml's ``engage.thruster_check_s`` and
    ``engage.thruster_check_n``. ``moment_phase_deg``: the lead of the estimate's moment
    response over its force response, (horizontal, vertical) column (module doc, "The moments'
    phase")."""

    duration_s: float = 3.0
    amplitude_n: float = 10.0
    hz: tuple[float, ...] = (0.7, 1.1)
    window_s: float = 1.5
    confirm_s: float = 0.25
    r2_min: float = 0.7
    margin: float = 0.15
    gain_min: float = 0.5
    gain_min_strong: float = 0.3
    r2_strong: float = 0.9
    gain_max: float = 1.7
    explained_min: float = 1.5
    torque_scale_m: float = 0.2
    moment_phase_deg: tuple[float, float] = (40.0, 0.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and 0.0 <= self.duration_s <= 60.0):
            raise ValueError(f"thruster check duration {self.duration_s!r} s: must be in [0, 60]")
        if not (math.isfinite(self.amplitude_n) and 0.0 < self.amplitude_n <= 50.0):
            raise ValueError(f"thruster check amplitude {self.amplitude_n!r} N: must be in (0, 50]")
        if not self.hz or any(not (0.0 < h < 10.0) for h in self.hz):
            raise ValueError(f"thruster check frequencies {self.hz!r} Hz: each in (0, 10)")
        if not (0.0 < self.gain_min_strong <= self.gain_min and self.r2_min <= self.r2_strong <= 1.0):
            raise ValueError(f"thruster check strong fit (R2 {self.r2_strong!r}, gain "
                             f"{self.gain_min_strong!r}): need 0 < gain <= gain_min and "
                             "r2_min <= R2 <= 1")
        if len(self.moment_phase_deg) != 2 or any(not (math.isfinite(p) and abs(p) <= 180.0)
                                                 for p in self.moment_phase_deg):
            raise ValueError(f"thruster check moment phase {self.moment_phase_deg!r} deg: "
                             "(horizontal, vertical), each in [-180, 180]")


def _canonical(N: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """The basis of span(``N``)'s columns in reduced row echelon form (one pivot entry 1 per
    column, zeros at the others' pivots): the same basis whatever rotation LAPACK returned."""
    R = N.T.copy()
    row = 0
    for col in range(R.shape[1]):
        if row == R.shape[0]:
            break
        piv = row + int(np.argmax(np.abs(R[row:, col])))
        if abs(R[piv, col]) <= tol:
            continue
        R[[row, piv]] = R[[piv, row]]
        R[row] /= R[row, col]
        for r in range(R.shape[0]):
            if r != row:
                R[r] -= R[r, col] * R[row]
        row += 1
    R[np.abs(R) <= tol] = 0.0
    return R[:row].T


def null_basis(B: np.ndarray, alive: list[int]) -> np.ndarray:
    """A basis (n x k) of the thrusts that give no wrench, using only the thrusters ``alive``.

    ``scipy.linalg.null_space`` returns an orthonormal basis in whatever rotation the LAPACK
    build gives (two numpy wheels gave two different ones for the same Heavy), and the check's
    columns must each hold one group of thrusters. So the basis is built by group: first the
    null space of the horizontal thrusters alone, then of the vertical ones (each in reduced
    row echelon form), then whatever of the whole null space those two do not span. Each column's
    sign makes its first thruster push forward (horizontal; sideways if it has no surge) or down
    (vertical, NED) as the probe's sine starts. The sign is arbitrary physically, but not for a
    single run: it decides which thrusters saturate first against the plan. Flipped, the service
    test's dead motors (lockstep, from boot) named by the check within 6 s went from 6 of 8 (3 by
    the watch, 5 by nobody) to 7 of 8 (6 by nobody), but the full campaign got worse: feasible
    failures NMPC / L1 + NMPC 27 / 19 -> 24 / 23 of 404, all runs 57 / 56 -> 61 / 62 of 504, the
    dead motor named right 258 / 233 -> 255 / 214 of 336. The module doc's numbers are this sign's.
    """
    from scipy.linalg import null_space

    n = B.shape[1]
    parts: list[np.ndarray] = []
    for want_vertical in (False, True):
        idx = [j for j in alive if pushes_vertically(B, [j]) == want_vertical]
        if idx:
            N = _canonical(null_space(B[:, idx]))
            full = np.zeros((n, N.shape[1]))
            full[idx] = N
            parts.append(full)
    V = np.concatenate(parts, axis=1) if parts else np.zeros((n, 0))
    if alive:
        Na = null_space(B[:, alive])
        whole = np.zeros((n, Na.shape[1]))
        whole[alive] = Na
        if whole.shape[1] > V.shape[1]:     # a null space that mixes the groups: the rest of it
            Q = np.linalg.qr(V)[0] if V.size else np.zeros((n, 0))
            rest = whole - Q @ (Q.T @ whole)
            u, sv, _ = np.linalg.svd(rest, full_matrices=False)
            extra = u[:, sv > 1e-9 * max(1.0, float(sv[0]) if sv.size else 1.0)]
            V = np.concatenate([V, _canonical(extra)], axis=1)
    for g in range(V.shape[1]):            # the sign: the first thruster pushes forward / down
        j = int(np.nonzero(np.abs(V[:, g]) > 0.5 * np.abs(V[:, g]).max())[0][0])
        axis = 2 if pushes_vertically(B, [j]) else (0 if abs(B[0, j]) > 1e-9 else 1)
        if B[axis, j] * V[j, g] < 0.0:
            V[:, g] = -V[:, g]
    return V


class ThrusterCheck:
    """The engage check of the thrusters ``B`` (6 x n) at the tick ``period`` (module doc);
    ``failed``: motors known dead (left out of the probe). :meth:`start` it at the mission's
    start, pass every commanded ``f`` through :meth:`probe` and every tick's evidence to
    :meth:`judge`."""

    def __init__(self, B: Any, period: float, config: CheckConfig | None = None,
                 failed: Iterable[int] = ()) -> None:
        self.cfg = c = config or CheckConfig()
        self.B = np.array(B, dtype=float)
        self.n = self.B.shape[1]
        self.period = float(period)
        alive = [j for j in range(self.n) if j + 1 not in {int(m) for m in failed}]
        V = null_basis(self.B, alive)[:, : len(c.hz)]
        self.V = V / np.abs(V).max(axis=0) if V.size else V
        self.omega = 2.0 * math.pi * np.array(c.hz[: self.V.shape[1]], dtype=float)
        self._w = w = wrench_weights(c.torque_scale_m)
        # per probe column: its thrusters j with b_j W and <b_j, b_j> (constant: computed once)
        self._members: list[list[tuple[int, np.ndarray, float]]] = [[] for _ in range(self.V.shape[1])]
        for g, members in enumerate(self._members):
            for j in np.nonzero(np.abs(self.V[:, g]) > 0.5)[0]:
                bw = self.B[:, j] * w
                bb = float(self.B[:, j] @ bw)
                if bb > 1e-12:
                    members.append((int(j), bw, bb))
        # per column: its vertical diagonal twins (health.diagonal_twin), judged as one candidate
        # (module doc, "Vertical twins"): (j, k, P) with P = W B_jk (B_jk' W B_jk)^-1 B_jk', so
        # that resp @ P is the in-band response's weighted projection onto the span of both
        self._pairs: list[list[tuple[int, int, np.ndarray]]] = []
        for members in self._members:
            idx = {j for j, _, _ in members}
            pairs = []
            for j in sorted(idx):
                twin = diagonal_twin(self.B, j + 1)
                k = None if twin is None else twin - 1
                if k is not None and k in idx and j < k:
                    Bp = self.B[:, [j, k]]
                    BpW = Bp * w[:, None]
                    pairs.append((j, k, BpW @ np.linalg.inv(Bp.T @ BpW) @ Bp.T))
            self._pairs.append(pairs)
        self._key = {j + 1: j + 1 for j in range(self.n)}       # a candidate's identity
        for pairs in self._pairs:
            for j, k, _ in pairs:
                self._key[k + 1] = j + 1
        # per column, by its thrusters' force: (horizontal, vertical) of moment_phase_deg
        self._phase = []
        for g in range(self.V.shape[1]):
            vertical = pushes_vertically(self.B, np.abs(self.V[:, g]) > 0.5)
            self._phase.append(math.radians(c.moment_phase_deg[1 if vertical else 0]))
        self._nw = max(4, int(round(c.window_s / self.period)))
        self._nconfirm = max(1, int(round(c.confirm_s / self.period)))
        self._t0: float | None = None
        self._y: deque[np.ndarray] = deque(maxlen=self._nw)
        self._ts: deque[tuple[float, float]] = deque(maxlen=self._nw)
        self._scale = 0.0
        self._candidate: int | None = None
        self._count = 0
        self.last: list[tuple[float, float, int, float]] = []   #: (R2, gain, motor, E), best first

    def start(self, t: float) -> None:
        """Begin the check at ``t`` (the caller's clock, s); nothing happens if it has no probe."""
        self._t0 = t if self.V.shape[1] and self.cfg.duration_s > 0 else None
        self._y.clear()
        self._ts.clear()
        self._candidate, self._count = None, 0

    def stop(self) -> None:
        self._t0 = None

    def active(self, t: float) -> bool:
        return self._t0 is not None and 0.0 <= t - self._t0 < self.cfg.duration_s

    def probe(self, t: float, f: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """``f`` plus the probe at ``t``, scaled to stay within [lower, upper] (a new array);
        ``f`` itself when the check is not active."""
        if not self.active(t):
            self._scale = 0.0
            return f
        assert self._t0 is not None
        n = self.cfg.amplitude_n * (self.V @ np.sin(self.omega * (t - self._t0)))
        self._scale = s = scale_within(f, n, lower, upper)
        return f + s * n

    def judge(self, t: float, evidence: Any) -> ThrusterFailure | None:
        """This tick's evidence (6,) into the lock-in; the thruster it names (once), else None."""
        if not self.active(t):
            return None
        assert self._t0 is not None
        y = np.asarray(evidence, dtype=float).ravel()
        if y.size != 6 or not np.isfinite(y).all():
            self._y.clear()
            self._ts.clear()
            return None
        self._y.append(y.copy())
        self._ts.append((t - self._t0, self._scale))
        if len(self._y) < self._nw:
            return None
        cand = self._fit()
        key = None if cand is None else self._key[cand[2]]
        if cand is None or key != self._candidate:
            self._candidate, self._count = (None, 0) if cand is None else (key, 1)
        else:
            self._count += 1
        if cand is None or self._count < self._nconfirm:
            return None
        r2, gain, motor, e = cand
        self.stop()
        return ThrusterFailure(motor, t, r2, gain, e, by_check=True)

    def _fit(self) -> tuple[float, float, int, float] | None:
        Y = np.array(self._y)
        ts = np.array(self._ts)
        tt, sc = ts[:, 0], ts[:, 1]
        w = self._w
        ranked: list[tuple[float, float, int, float]] = []
        for g, om in enumerate(self.omega):
            S, C = sc * np.sin(om * tt), sc * np.cos(om * tt)
            X = np.column_stack([np.ones_like(tt), S, C])
            coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
            resp = coef[1:]                              # (2, 6): the in-band response
            ph = self._phase[g]
            if ph != 0.0:      # the moments' response turned back onto the forces' phase
                z = (resp[0, 3:] + 1j * resp[1, 3:]) * complex(math.cos(ph), -math.sin(ph))
                resp[0, 3:], resp[1, 3:] = z.real, z.imag     # coef is this fit's own
            band = X[:, 1:] @ resp                       # (k, 6)
            total = float(np.einsum("ki,ki,i->", band, band, w))
            if total <= 0.0:
                continue
            alone: dict[int, tuple[float, float, int, float]] = {}
            for j, bw, bb in self._members[g]:
                ab = resp @ bw / bb                      # (2,): the fit along b_j
                fit = X[:, 1:] @ ab
                e_j = float(fit @ fit) * bb
                gain = math.hypot(*ab) / (self.cfg.amplitude_n * abs(self.V[j, g]))
                alone[j] = (e_j / total, gain, j + 1, math.sqrt(e_j / len(tt)))
            for j, k, P in self._pairs[g]:
                # the span of both twins: R2 and E of the pair, named by the better of the two
                fit = X[:, 1:] @ (resp @ P)                                     # (k, 6)
                e_p = float(np.einsum("ki,ki,i->", fit, fit, w))
                best = max(alone.pop(j), alone.pop(k))
                ranked.append((e_p / total, best[1], best[2], math.sqrt(e_p / len(tt))))
            ranked.extend(alone.values())
        ranked.sort(reverse=True)
        self.last = ranked[:3]
        if not ranked:
            return None
        c = self.cfg
        r2, gain, motor, e = ranked[0]
        rival = ranked[1][0] if len(ranked) > 1 else 0.0
        gain_min = c.gain_min_strong if r2 >= c.r2_strong else c.gain_min
        if r2 >= c.r2_min and r2 - rival >= c.margin and gain_min <= gain <= c.gain_max \
                and e >= c.explained_min:
            return ranked[0]
        return None
