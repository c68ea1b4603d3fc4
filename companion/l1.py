"""L1 adaptive augmentation of eqs. (22)-(31): state predictor, piecewise-constant law, filter.

The uncertain kinetics (eq. 23) with a matched disturbance ``sigma`` (a body wrench)::

    M nu_dot + C(nu) nu + D(nu) nu + g(eta) = tau + sigma

State predictor (eq. 24), with the controller's model through :func:`companion.model.dynamics`
at ``v_c = 0`` (the controller does not know the current)::

    V_hat_dot = f_nu(x, tau + sigma_hat) + A_s V_tilde,   V_tilde = V_hat - V

where ``f_nu(x, tau) = M^-1 (tau - C(V) V - D(V) V - g(eta))`` is the velocity part of the model
and ``tau`` is the wrench actually applied (after saturation). Over one sample ``Ts`` with ``x``,
``tau`` and ``sigma_hat`` held, the predictor is integrated exactly::

    V_tilde^-(k+1) = e^{A_s Ts} V_tilde(k) + Phi f_nu(x_k, tau_k + sigma_hat_k) - (V_{k+1} - V_k)

Piecewise-constant adaptive law (eqs. 25-28), signs derived as in the reading notes: with
``B = M^-1`` (eq. 26 without its stray minus), ``Phi = A_s^-1 (e^{A_s Ts} - I)`` (eq. 27) and
``mu = e^{A_s Ts} V_tilde`` (eq. 28)::

    sigma_hat(k) = -B^-1 Phi^-1 mu(k) = -M Phi^-1 e^{A_s Ts} V_tilde(k)

This is the estimate that cancels the propagated predictor error at the next sample. For a
constant disturbance the error settles at ``V_tilde = -Phi M^-1 sigma`` and ``sigma_hat`` at
``e^{A_s Ts} sigma``: the law's known O(Ts) bias (``e^{-5 Ts}`` on forces, ``e^{-10 Ts}`` on
torques), which is why the L1 runs at the fast control tick, not at the NMPC's interval.

Control law (eqs. 29-30): ``tau_L1 = -C(s) sigma_hat`` with ``C(s) = omega_co / (s + omega_co)``
per axis, discretised exactly (eq. 30 is its Euler form, with the minus of eq. 29 restored)::

    tau_L1(k) = a tau_L1(k-1) - (1 - a) sigma_hat(k),   a = e^{-omega_co Ts}

Anti-windup: the caller applies ``tau = sat(tau_b + tau_L1)`` and hands that applied wrench to
:meth:`L1Adaptive.propagate`. Because the predictor sees the saturated input, ``sigma_hat``
keeps estimating the disturbance, not the saturation deficit, and so does not wind up; the
filter state is also kept within the actuator box, where a larger value can have no effect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.config import Section
from companion.model import NU, Vehicle, dynamics, mass_matrix
from companion.nmpc import FastCall

__all__ = ["L1Config", "L1Adaptive", "parse_l1_config"]


@dataclass(frozen=True)
class L1Config:
    """A_s (diagonal, Hurwitz: all entries < 0) and the filter bandwidth omega_co (rad/s)."""

    A_s: tuple[float, ...] = (-5.0, -5.0, -5.0, -10.0, -10.0, -10.0)
    omega_co: tuple[float, ...] = (2.0,) * 6


def parse_l1_config(sec: Section) -> L1Config:
    sec.only(["A_s", "omega_co"])
    a_s = sec.vector("A_s", NU, -1e4, 0.0)
    if any(a >= 0 for a in a_s):
        raise sec.fail("A_s", f"= {a_s}: every diagonal entry must be < 0 (Hurwitz)")
    w = sec.vector("omega_co", NU, 0.0, 1e4)
    if any(x <= 0 for x in w):
        raise sec.fail("omega_co", f"= {w}: every entry must be > 0 rad/s")
    return L1Config(tuple(a_s), tuple(w))


class L1Adaptive:
    """The L1 augmentation at sample period ``dt`` on the controller's model ``vehicle``.

    Per sample: ``update(x)`` returns ``(tau_l1, sigma_hat)`` from the measured state; after the
    caller has saturated ``tau_b + tau_l1``, ``propagate(x, tau_applied)`` advances the predictor.
    """

    def __init__(self, vehicle: Vehicle, cfg: L1Config, dt: float,
                 tau_max: np.ndarray | tuple[float, ...]) -> None:
        if not dt > 0:
            raise ValueError(f"L1 sample period must be > 0, got {dt}")
        self.cfg = cfg
        self.dt = float(dt)
        self._f = dynamics(vehicle)
        self._fcall = FastCall(self._f)     # v_c input left at zero: the model without current
        M = mass_matrix(vehicle)
        a = np.array(cfg.A_s, dtype=float)
        self.expA = np.exp(a * self.dt)                 # e^{A_s Ts}, diagonal
        self.Phi = (self.expA - 1.0) / a                # A_s^-1 (e^{A_s Ts} - I), diagonal
        # sigma_hat = -M Phi^-1 e^{A_s Ts} V_tilde
        self.gain = -M @ np.diag(self.expA / self.Phi)
        self.alpha = np.exp(-np.array(cfg.omega_co, dtype=float) * self.dt)
        self.tau_max = np.asarray(tau_max, dtype=float)
        self.reset(np.zeros(12))

    def reset(self, x: np.ndarray) -> None:
        """Start with the predictor on the measured velocity and no estimate."""
        x = np.asarray(x, dtype=float).ravel()
        self.V_hat = x[6:12].copy()
        self.sigma_hat = np.zeros(NU)
        self.tau_l1 = np.zeros(NU)

    def update(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Adaptive law and filter at a sample: returns (tau_L1, sigma_hat)."""
        V = np.asarray(x, dtype=float).ravel()[6:12]
        V_tilde = self.V_hat - V
        self.sigma_hat = self.gain @ V_tilde
        tl = self.alpha * self.tau_l1 - (1.0 - self.alpha) * self.sigma_hat
        self.tau_l1 = np.clip(tl, -self.tau_max, self.tau_max)
        return self.tau_l1.copy(), self.sigma_hat.copy()

    def propagate(self, x: np.ndarray, tau_applied: np.ndarray) -> None:
        """Advance the predictor over one sample with the applied (saturated) wrench."""
        x = np.asarray(x, dtype=float).ravel()
        V = x[6:12]
        fx, fu, _ = self._fcall.args
        fx[:] = x
        np.add(np.asarray(tau_applied, dtype=float).ravel(), self.sigma_hat, out=fu)
        self._fcall()
        nu_dot = self._fcall.res[0][6:12]
        self.V_hat = V + self.expA * (self.V_hat - V) + self.Phi * nu_dot
