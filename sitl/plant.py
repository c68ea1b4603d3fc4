"""The truth plant: the companion's model with the true parameters, plus the disturbances.

Integrates :func:`companion.model.rk4` at a fixed physics step that divides the control period.
The water velocity is sampled once per physics step (the random condition, eq. 39, draws anew
each step).
"""

from __future__ import annotations

import numpy as np

from companion.model import NU, NX, Vehicle, rk4
from sitl.disturbances import Condition, Disturbance

__all__ = ["Plant", "substeps"]


def substeps(control_dt: float, physics_dt: float) -> int:
    """Number of physics steps per control period; they must divide it exactly."""
    n = round(control_dt / physics_dt)
    if n < 1 or abs(n * physics_dt - control_dt) > 1e-9 * max(1.0, control_dt):
        raise ValueError(
            f"physics step {physics_dt} s must divide the control period {control_dt} s")
    return n


class Plant:
    """Fixed-step simulation of the true vehicle in a disturbed sea."""

    def __init__(self, vehicle: Vehicle, condition: Condition | None = None, *,
                 physics_dt: float = 0.0025, seed: int = 0,
                 x0: np.ndarray | None = None) -> None:
        if not physics_dt > 0:
            raise ValueError(f"physics_dt must be > 0, got {physics_dt}")
        self.vehicle = vehicle
        self.condition = condition or Condition("none")
        self.physics_dt = float(physics_dt)
        self._step = rk4(vehicle, self.physics_dt)
        self.disturbance = Disturbance(self.condition, seed)
        self.x = np.zeros(NX) if x0 is None else np.asarray(x0, dtype=float).copy()
        self.t = 0.0
        self.steps = 0
        self.v_c = np.zeros(3)

    def step(self, tau: np.ndarray) -> np.ndarray:
        """Advance one physics step with the body wrench ``tau`` held constant."""
        tau = np.asarray(tau, dtype=float).reshape(NU)
        self.v_c = self.disturbance(self.t)
        self.x = np.asarray(self._step(self.x, tau, self.v_c)).ravel()
        self.steps += 1
        self.t = self.steps * self.physics_dt
        return self.x

    def advance(self, tau: np.ndarray, duration: float) -> np.ndarray:
        """Advance ``duration`` seconds (a whole number of physics steps) with ``tau`` held."""
        for _ in range(substeps(duration, self.physics_dt)):
            self.step(tau)
        return self.x
