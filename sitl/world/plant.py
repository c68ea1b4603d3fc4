"""The truth plant: the companion's model with the true parameters, plus the disturbances.

Integrates :func:`companion.model.rk4` at a fixed physics step that divides the control period.
The water velocity is sampled once per physics step (the random condition, eq. 39, draws anew
each step).

The water surface (optional, ``surface_z``; NED z down): the model's restoring forces g(eta)
assume a fully submerged hull. Near the surface only the submerged fraction of the hull gives
buoyancy: :func:`submerged_fraction` is 0 at or above ``surface_z`` (weight only), 1 from
``surface_z + hull_height`` down, linear in between (a box hull whose top is the body origin,
where the depth sensor sits), and the missing buoyancy ``(1 - s) g_B(eta)`` is added to the
wrench, held over the physics step like ``tau``. Fully submerged (s = 1) nothing changes, so
the model's energy and steady-speed properties under water are untouched. Added mass and
damping are not reduced out of the water (a simplification). Thrusters out of the water are
the emulator's business (:func:`wet_thrusters`): they give no thrust.
"""

from __future__ import annotations

import numpy as np

from companion.model import NU, NX, Vehicle, rk4
from sitl.world.disturbances import Condition, Disturbance

__all__ = ["Plant", "substeps", "submerged_fraction", "buoyancy_wrench", "wet_thrusters"]


def substeps(control_dt: float, physics_dt: float) -> int:
    """Number of physics steps per control period; they must divide it exactly."""
    n = round(control_dt / physics_dt)
    if n < 1 or abs(n * physics_dt - control_dt) > 1e-9 * max(1.0, control_dt):
        raise ValueError(
            f"physics step {physics_dt} s must divide the control period {control_dt} s")
    return n


def submerged_fraction(z: float, surface_z: float, hull_height: float) -> float:
    """Fraction (0..1) of the hull below the surface for the body origin at NED ``z``."""
    if hull_height <= 0:
        return 1.0 if z > surface_z else 0.0
    return min(max((float(z) - float(surface_z)) / float(hull_height), 0.0), 1.0)


def buoyancy_wrench(vehicle: Vehicle, eta: np.ndarray) -> np.ndarray:
    """The buoyancy part of the restoring forces, g_B(eta) (body FRD, N and N m), with the sign
    it has in g(eta) = g_W(eta) + g_B(eta) of :func:`companion.model.gvect` (CB at r_b)."""
    B = vehicle.B
    xb, yb, zb = vehicle.r_b
    phi, theta = float(eta[3]), float(eta[4])
    sth, cth = np.sin(theta), np.cos(theta)
    sphi, cphi = np.sin(phi), np.cos(phi)
    return np.array([
        -B * sth,
        B * cth * sphi,
        B * cth * cphi,
        yb * B * cth * cphi - zb * B * cth * sphi,
        -zb * B * sth - xb * B * cth * cphi,
        xb * B * cth * sphi + yb * B * sth,
    ])


def wet_thrusters(x: np.ndarray, positions: np.ndarray, surface_z: float) -> np.ndarray:
    """(n,) bool: thrusters (body positions ``positions``, n x 3) below the surface at state ``x``."""
    phi, theta = float(x[3]), float(x[4])
    # third row of R_zyx(phi, theta, psi): the NED z of a body vector
    row = np.array([-np.sin(theta), np.cos(theta) * np.sin(phi), np.cos(theta) * np.cos(phi)])
    return float(x[2]) + np.asarray(positions, dtype=float) @ row > float(surface_z)


class Plant:
    """Fixed-step simulation of the true vehicle in a disturbed sea."""

    def __init__(self, vehicle: Vehicle, condition: Condition | None = None, *,
                 physics_dt: float = 0.0025, seed: int = 0,
                 x0: np.ndarray | None = None, surface_z: float | None = None,
                 hull_height: float = 0.254) -> None:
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
        self.surface_z = None if surface_z is None else float(surface_z)
        self.hull_height = float(hull_height)

    def submerged(self) -> float:
        """Submerged fraction of the hull now (1 without a surface)."""
        if self.surface_z is None:
            return 1.0
        return submerged_fraction(self.x[2], self.surface_z, self.hull_height)

    def set_condition(self, condition: Condition, seed: int = 0) -> None:
        """From the next step on, the water of ``condition`` (e.g. a current switched on when a
        bench's run starts; a new :class:`Disturbance` drawing from ``seed``)."""
        self.condition = condition
        self.disturbance = Disturbance(condition, seed)

    def step(self, tau: np.ndarray) -> np.ndarray:
        """Advance one physics step with the body wrench ``tau`` held constant."""
        tau = np.asarray(tau, dtype=float).reshape(NU)
        s = self.submerged()
        if s < 1.0:                   # out of the water: the missing buoyancy, weight remains
            tau = tau + (1.0 - s) * buoyancy_wrench(self.vehicle, self.x)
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
