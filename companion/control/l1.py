"""L1 adaptive augmentation of eqs. (22)-(31): state predictor, piecewise-constant law, filter.

The uncertain kinetics (eq. 23) with a matched disturbance ``sigma`` (a body wrench)::

    M nu_dot + C(nu) nu + D(nu) nu + g(eta) = tau + sigma

State predictor (eq. 24), with the controller's model through :func:`companion.model.dynamics`
at ``v_c = 0`` (the controller does not know the current)::

    V_hat_dot = f_nu(x, tau + sigma_hat) + A_s V_tilde,   V_tilde = V_hat - V

where ``f_nu(x, tau) = M^-1 (tau - C(V) V - D(V) V - g(eta))`` is the velocity part of the model
and ``tau`` is the wrench actually applied (after saturation). Over one sample ``Ts`` with
``x``, ``tau`` and ``sigma_hat`` held, write ``e = e^{A_s Ts}``, ``Phi = A_s^-1 (e - I)``
(eq. 27), ``dV(k) = V_{k+1} - V_k`` and ``f_hat(k) = f_nu(x_k, tau_k + sigma_hat_k)``. The paper
holds the measured ``V`` over the sample (zero-order hold, ``l1.law: paper``)::

    V_tilde(k+1) = e V_tilde(k) + Phi f_hat(k) - dV(k)                                  (ZOH)

``l1.law: unbiased`` integrates the same eq. (24) exactly with ``V`` moving linearly between
its samples (first-order hold: what a sampled velocity says about the motion in between)::

    V_tilde(k+1) = e V_tilde(k) + Phi (f_hat(k) - dV(k) / Ts)                          (FOH)

Paper law (eqs. 25-28), signs derived as in the reading notes: with ``B = M^-1`` (eq. 26
without its stray minus) and ``mu = e V_tilde`` (eq. 28)::

    sigma_hat(k) = -B^-1 Phi^-1 mu(k) = -M Phi^-1 e^{A_s Ts} V_tilde(k)

It cancels the propagated predictor error at the next sample, but not the estimate's own error.
``f_nu`` is affine in its input, ``f_hat = f_true + B (sigma_hat - sigma)`` with
``f_true(k) = f_nu(x_k, tau_k + sigma)``, so both predictors are::

    V_tilde(k+1) = e V_tilde(k) + Phi B (sigma_hat(k) - sigma) + r(k)                    (*)

with the one-sample residual ``r = Phi f_true - dV`` (ZOH) or ``r = Phi (f_true - dV / Ts)``
(FOH); both vanish at an equilibrium of the true model (``dV = 0``), the FOH one also whenever
the acceleration is constant over the sample. With the paper's law the first two terms of (*)
cancel: ``V_tilde(k+1) = -Phi B sigma + r(k)``, ``sigma_hat(k+1) = e sigma - M Phi^-1 e r(k)``.
A constant disturbance leaves ``V_tilde = -Phi M^-1 sigma`` and ``sigma_hat = e^{A_s Ts} sigma``,
the law's O(Ts) bias (``e^{-5 Ts}`` on forces, ``e^{-10 Ts}`` on torques: 97.5 % / 95 % at
Ts = 5 ms, 78 % / 61 % at the companion's 20 Hz).

Unbiased law. (*) at sample k gives the disturbance over the last sample exactly,
``sigma = sigma_hat(k-1) - (Phi B)^-1 (V_tilde(k) - e V_tilde(k-1) - r(k-1))``. Take it with
``r = 0`` as the estimate: the previous estimate corrected by the part of the predictor error
that it did not predict (it includes the previous estimate's own contribution)::

    sigma_hat(k) = sigma_hat(k-1) - M Phi^-1 (V_tilde(k) - e^{A_s Ts} V_tilde(k-1))     (FOH V_tilde)

Per axis (``M``, ``A_s`` diagonal; ``b = 1/M_ii``, scalar ``e``, ``phi``) the recursion of
``(V_tilde, sigma_hat)``, forced by ``sigma`` and ``r`` (:func:`estimator_matrix`), is::

    unbiased: [V_tilde, sigma_hat](k+1) = [[e, phi b], [0, 0]] [V_tilde, sigma_hat](k)
                                          + [r - phi b sigma,  sigma - r / (phi b)]
    paper:    [[e, phi b], [-e^2 / (phi b), -e]]   (+ forcing)

Eigenvalues: unbiased ``{e^{a Ts}, 0}``, in (0, 1) for every ``a < 0``, ``Ts > 0`` (0.78 / 0.61
at 20 Hz for a = -5 / -10); paper ``{0, 0}``. Both are deadbeat in ``sigma_hat``: one sample
after a change the unbiased estimate is ``sigma - r / (phi b)``, and for constant ``sigma``,
``r = 0`` its fixed point is ``sigma_hat = sigma``, ``V_tilde = 0``, at any Ts. (The integral
form ``sigma_hat(k) = sigma_hat(k-1) - M Phi^-1 e V_tilde(k)`` is unbiased too, but has the
characteristic polynomial ``z^2 - z + e``: complex poles of modulus ``sqrt(e)``, an
oscillating estimate; not used.) Eliminating the predictor, both laws are one-sample
inverse-dynamics estimates (what ``tests/companion/control/test_l1.py`` checks)::

    sigma_hat_unbiased(k) = M (dV(k-1) / Ts - f_nu(x_{k-1}, tau_{k-1}))
    sigma_hat_paper(k)    = M e^{A_s Ts} (dV(k-1) / Phi - f_nu(x_{k-1}, tau_{k-1}))

(``M`` diagonal.) So the ZOH law with only its gain divided by ``e`` (``M (dV/Phi - f_nu)``,
outside the predictor loop; inside it the loop would leave ``sigma / (2 - e)``) would be
unbiased in steady state too, but would count ``Ts/Phi - 1 ~ -a Ts/2`` too much of the inertia
while accelerating (+13 % on forces, +27 % on torques at 20 Hz: a step overshoots by that);
the FOH residual ``M (dV/Ts - nu_dot(t_k))`` is only the change of the acceleration within the
sample, about ``M Ts nu_ddot / 2`` (at 20 Hz after a step: 1 % on forces, 3 % on yaw, 7 % on
roll and pitch, which swing on their restoring moment; ``tests/companion/control/test_l1.py`` bounds it).

Measurement noise (:func:`noise_gain`): white noise of std ``n`` on the measured ``V`` of an
axis gives ``sigma_hat`` a std of ``sqrt(2) M_ii n / Ts`` (unbiased; paper
``sqrt(2) M_ii n e / phi``) and ``tau_L1`` one of ``M_ii n (1 - alpha) / Ts sqrt(2 / (1 + alpha))``
(paper: ``e / phi`` for ``1 / Ts``), ``alpha = e^{-omega_co Ts}``; the damping term of ``f_nu``
adds O(Ts d / M). Relative to the paper law at the same Ts that is ``phi / (e Ts)`` (1.14 on
forces, 1.30 on torques at 20 Hz; 1.01 / 1.03 at 5 ms), and about equal (0.99 / 1.00) to the
paper law at 5 ms, which the benches ran: the filter's low pass, not the law, sets it.

Control law (eqs. 29-30): ``tau_L1 = -C(s) sigma_hat`` with ``C(s) = omega_co / (s + omega_co)``
per axis, discretised exactly (eq. 30 is its Euler form, with the minus of eq. 29 restored)::

    tau_L1(k) = a tau_L1(k-1) - (1 - a) sigma_hat(k),   a = e^{-omega_co Ts}

Filtered, delayed measurements (``TrackingController.step(..., disturbance=d_hat)``). On a real
vehicle the state comes from the Kalman filter (:mod:`companion.estimation.kalman`), fused from
samples 30-300 ms old and propagated to a look-ahead time. The one-sample laws above, fed with
that state, read every measurement correction of the filter as disturbance: a velocity
correction ``dv`` within one tick becomes ``M dv / Ts`` (about 340 kg/s times ``dv`` in surge at
20 Hz), and the look-ahead state they differentiate was itself predicted with the previous
``tau_L1``, which closes a loop through the delay. So with a filter the L1 takes its estimate
from the filter's predictor instead of its own. The filter's disturbance state ``d`` is the
matched uncertainty of eq. (23) in the same units and frame, and it is adapted exactly as this
section's predictor error asks: each sample's innovation (the predictor error) at the sample's
own time, against the wrench that acted then (the commands, their delay and the thrusters' lag
replayed), with a gain set by the noise (Kalman) instead of the deadbeat gain ``M Phi^-1``.
The look-ahead never enters it. The control law is eq. (29) unchanged::

    sigma_hat(k) = d_hat(k),      tau_L1(k) = a tau_L1(k-1) - (1 - a) sigma_hat(k)

and the filter's bandwidth ``omega_co`` is bounded by the measured delay
(:func:`delay_bandwidth`, ``docs/l1-delay.md``): the delay ``T`` from a change of the
disturbance to its compensation acting (:func:`compensation_delay`: the samples' way, the
command's way and one tick) may cost at most ``delay_phase`` of phase at ``omega_co``:
``omega_co <= delay_phase / T``.

Anti-windup: the caller applies ``tau = sat(tau_b + tau_L1)`` and hands that applied wrench to
:meth:`L1Adaptive.propagate`. Because the predictor sees the saturated input, ``sigma_hat``
keeps estimating the disturbance, not the saturation deficit, and so does not wind up; the
filter state is also kept within the actuator box, where a larger value can have no effect.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.config import Section
from companion.estimation.linkdelay import round_trip
from companion.model import NU, Vehicle, dynamics, mass_matrix
from companion.codegen import FastCall

__all__ = ["L1Config", "L1Adaptive", "parse_l1_config", "LAWS", "estimator_matrix",
           "steady_fraction", "noise_gain", "delay_bandwidth", "compensation_delay"]

LAWS = ("paper", "unbiased")


@dataclass(frozen=True)
class L1Config:
    """A_s (diagonal, Hurwitz: all entries < 0), the filter bandwidth omega_co (rad/s) and the
    adaptive law: ``paper`` (eq. 28, biased by e^{A_s Ts}) or ``unbiased`` (module doc), and
    ``delay_phase`` (rad): the phase the measured delay may cost at ``omega_co``
    (:func:`delay_bandwidth`)."""

    A_s: tuple[float, ...] = (-5.0, -5.0, -5.0, -10.0, -10.0, -10.0)
    omega_co: tuple[float, ...] = (2.0,) * 6
    law: str = "unbiased"
    delay_phase: float = 0.5


def compensation_delay(rtt_s: float | None, period: float) -> float:
    """The delay (s) from a change of the disturbance to its compensation acting, as the
    companion measures its link: the sample's way to the companion and the command's way back
    (the measured round trip ``rtt_s``) plus one control period (the tick that reads the sample
    and the hold of its command). The round trip as :func:`~companion.estimation.linkdelay.round_trip`
    sanitises it (missing, non-finite or negative: 0)."""
    return round_trip(rtt_s) + max(float(period), 0.0)


def delay_bandwidth(omega_co, delay_s: float, delay_phase: float) -> np.ndarray:
    """The L1 filter bandwidth (rad/s per axis) at a delay ``delay_s`` from a disturbance to its
    compensation acting: ``min(omega_co, delay_phase / delay_s)`` (module doc,
    ``docs/l1-delay.md``). A delay that is not finite or not positive leaves ``omega_co``."""
    w = np.asarray(omega_co, dtype=float)
    d = float(delay_s)
    if not math.isfinite(d) or d <= 0.0:
        return w.copy()
    return np.minimum(w, delay_phase / d)


def parse_l1_config(sec: Section) -> L1Config:
    sec.only(["A_s", "omega_co", "law", "delay_phase"])
    a_s = sec.vector("A_s", NU, -1e4, 0.0)
    if any(a >= 0 for a in a_s):
        raise sec.fail("A_s", f"= {a_s}: every diagonal entry must be < 0 (Hurwitz)")
    w = sec.vector("omega_co", NU, 0.0, 1e4)
    if any(x <= 0 for x in w):
        raise sec.fail("omega_co", f"= {w}: every entry must be > 0 rad/s")
    law = sec.choice("law", LAWS, L1Config.law)
    phase = sec.number("delay_phase", 0.0, math.pi / 2, L1Config.delay_phase, lo_open=True)
    return L1Config(tuple(a_s), tuple(w), law, phase)


def _check(a: float, ts: float, law: str) -> tuple[float, float]:
    if not (a < 0 and ts > 0):
        raise ValueError(f"need a < 0 and Ts > 0, got a = {a}, Ts = {ts}")
    if law not in LAWS:
        raise ValueError(f"unknown L1 law {law!r} (known: {', '.join(LAWS)})")
    e = math.exp(a * ts)
    return e, (e - 1.0) / a


def estimator_matrix(a: float, ts: float, law: str, b: float = 1.0) -> np.ndarray:
    """The 2x2 matrix of one axis' recursion of ``(V_tilde, sigma_hat)`` from one sample to the
    next (module doc), for the predictor pole ``a < 0``, period ``ts`` and input gain ``b``
    (1 / M_ii). Its eigenvalues are {e^{a Ts}, 0} (unbiased) and {0, 0} (paper)."""
    e, phi = _check(a, ts, law)
    if law == "unbiased":
        return np.array([[e, phi * b], [0.0, 0.0]])
    return np.array([[e, phi * b], [-e * e / (phi * b), -e]])


def steady_fraction(a: float, ts: float, law: str) -> float:
    """The fraction of a constant matched disturbance that ``sigma_hat`` settles at when the
    model is exact and the velocity steady: e^{a Ts} (paper), 1 (unbiased)."""
    e, _ = _check(a, ts, law)
    return 1.0 if law == "unbiased" else e


def noise_gain(a: float, omega_co: float, ts: float, law: str) -> tuple[float, float]:
    """Standard deviations of ``sigma_hat`` and of ``tau_L1`` per unit ``M_ii n``, for white
    noise of std ``n`` on the measured velocity of one axis (module doc; the damping term of
    f_nu neglected): ``(sqrt(2) g, (1 - alpha) g sqrt(2/(1 + alpha)))`` with ``g = 1/Ts``
    (unbiased) or ``e^{a Ts}/phi`` (paper), ``alpha = e^{-omega_co Ts}``."""
    e, phi = _check(a, ts, law)
    if not omega_co > 0:
        raise ValueError(f"need omega_co > 0, got {omega_co}")
    alpha = math.exp(-omega_co * ts)
    g = 1.0 / ts if law == "unbiased" else e / phi
    return math.sqrt(2.0) * g, (1.0 - alpha) * g * math.sqrt(2.0 / (1.0 + alpha))


class L1Adaptive:
    """The L1 augmentation at sample period ``dt`` on the controller's model ``vehicle``.

    Per sample: ``update(x)`` returns ``(tau_l1, sigma_hat)`` from the measured state; after the
    caller has saturated ``tau_b + tau_l1``, ``propagate(x, tau_applied)`` (same ``x``) advances
    the predictor. ``cfg.law`` selects the adaptive law (module doc). With a filter,
    ``adopt(d_hat)`` replaces both: the filter's disturbance estimate is ``sigma_hat`` (module
    doc, "Filtered, delayed measurements"); ``set_delay`` bounds the bandwidth.
    """

    def __init__(self, vehicle: Vehicle, cfg: L1Config, dt: float,
                 tau_max: np.ndarray | tuple[float, ...]) -> None:
        if not dt > 0:
            raise ValueError(f"L1 sample period must be > 0, got {dt}")
        if cfg.law not in LAWS:
            raise ValueError(f"unknown L1 law {cfg.law!r} (known: {', '.join(LAWS)})")
        self.cfg = cfg
        self.dt = float(dt)
        self._f = dynamics(vehicle)
        self._fcall = FastCall(self._f)     # v_c input left at zero: the model without current
        M = mass_matrix(vehicle)
        a = np.array(cfg.A_s, dtype=float)
        self.expA = np.exp(a * self.dt)                 # e^{A_s Ts}, diagonal
        self.Phi = (self.expA - 1.0) / a                # A_s^-1 (e^{A_s Ts} - I), diagonal
        self.law = cfg.law
        # paper: sigma_hat = -M Phi^-1 e^{A_s Ts} V_tilde                 (ZOH predictor)
        # unbiased: sigma_hat += -M Phi^-1 (V_tilde - e^{A_s Ts} V_tilde_prev)  (FOH predictor)
        k = self.expA if self.law == "paper" else np.ones(NU)
        self.gain = -M @ np.diag(k / self.Phi)
        self._Phi_dt = self.Phi / self.dt
        self._set_omega(np.array(cfg.omega_co, dtype=float))
        self.tau_max = np.asarray(tau_max, dtype=float)
        self._neg_tau_max = -self.tau_max
        self.reset(np.zeros(12))

    def _set_omega(self, omega: np.ndarray) -> None:
        """The filter's bandwidth (rad/s per axis) and its discrete pole alpha = e^{-omega Ts}."""
        self.omega = omega
        self.alpha = np.exp(-self.omega * self.dt)
        self._one_minus_alpha = 1.0 - self.alpha

    def reset(self, x: np.ndarray) -> None:
        """Start with the predictor on the measured velocity and no estimate."""
        x = np.asarray(x, dtype=float).ravel()
        self.V_hat = x[6:12].copy()
        self.sigma_hat = np.zeros(NU)
        self.tau_l1 = np.zeros(NU)
        self._V_tilde_prev = np.zeros(NU)
        self._V_prev = self.V_hat.copy()     # FOH: V at the last propagate
        self._ahead = np.zeros(NU)           # FOH: e V_tilde + Phi f_hat of the last propagate

    def set_delay(self, delay_s: float) -> np.ndarray:
        """Bound the filter's bandwidth by the delay ``delay_s`` (s) from a disturbance to its
        compensation acting (:func:`delay_bandwidth`); returns the bandwidth now used."""
        self._set_omega(delay_bandwidth(self.cfg.omega_co, delay_s, self.cfg.delay_phase))
        return self.omega.copy()

    def adopt(self, d_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The law with a filter (module doc): ``sigma_hat`` is the filter's disturbance estimate
        ``d_hat`` (body wrench, N and N m), then the low-pass of eq. (29). A non-finite estimate
        keeps the previous one. Returns (tau_L1, sigma_hat)."""
        d = np.asarray(d_hat, dtype=float).ravel()
        if d.shape == (NU,) and np.isfinite(d).all():
            self.sigma_hat = d.copy()
        return self._low_pass()

    def correct_actuation(self, phantom: np.ndarray) -> None:
        """A wrench ``phantom`` (6,) that was commanded but never acted (a thruster found dead)
        had been estimated as the disturbance ``-phantom``: now that the plan no longer counts
        on it, the estimate drops it (``sigma_hat += phantom``), as the filter's does
        (:meth:`companion.estimation.kalman.KalmanEstimator.correct_actuation`). The low-pass
        ``tau_L1`` follows at its own bandwidth: stepping it as well made the NMPC's re-plan
        around a dead vertical motor fail three RTI steps in a row (issue 15's lockstep test)."""
        d = np.asarray(phantom, dtype=float).ravel()
        if d.shape == (NU,) and np.isfinite(d).all():
            self.sigma_hat = self.sigma_hat + d

    def _low_pass(self) -> tuple[np.ndarray, np.ndarray]:
        tl = self.alpha * self.tau_l1 - self._one_minus_alpha * self.sigma_hat
        self.tau_l1 = np.minimum(np.maximum(tl, self._neg_tau_max), self.tau_max)   # np.clip, faster
        return self.tau_l1.copy(), self.sigma_hat.copy()

    def update(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Adaptive law and filter at a sample: returns (tau_L1, sigma_hat)."""
        V = np.asarray(x, dtype=float).ravel()[6:12]
        if self.law == "paper":
            V_tilde = self.V_hat - V
            self.sigma_hat = self.gain @ V_tilde
        else:
            # (FOH): V_tilde(k) = e V_tilde(k-1) + Phi (f_hat(k-1) - (V_k - V_{k-1}) / Ts)
            V_tilde = self._ahead - self._Phi_dt * (V - self._V_prev)
            self.V_hat = V + V_tilde
            self.sigma_hat = self.sigma_hat + self.gain @ (V_tilde - self.expA * self._V_tilde_prev)
            self._V_tilde_prev = V_tilde
        return self._low_pass()

    def propagate(self, x: np.ndarray, tau_applied: np.ndarray) -> None:
        """Advance the predictor over one sample with the applied (saturated) wrench."""
        x = np.asarray(x, dtype=float).ravel()
        V = x[6:12]
        fx, fu, _ = self._fcall.args
        fx[:] = x
        np.add(np.asarray(tau_applied, dtype=float).ravel(), self.sigma_hat, out=fu)
        self._fcall()
        nu_dot = self._fcall.res[0][6:12]
        if self.law == "paper":
            self.V_hat = V + self.expA * (self.V_hat - V) + self.Phi * nu_dot
        else:
            self._ahead = self.expA * (self.V_hat - V) + self.Phi * nu_dot
            self._V_prev = V.copy()
