"""Reference trajectories: the paper's sine (eq. 33) and helix (eq. 34), and a hold.

Each position axis is ``offset + rate t + amp fn(omega t)`` with analytic first and second
derivatives, so the controller can use the reference velocity and acceleration (feed-forward).
Trajectories are chosen by name from ``config/scenarios/trajectories.yaml``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from companion.config import ConfigError, Section, read_yaml

__all__ = ["Axis", "Trajectory", "load_trajectory", "trajectory_names", "TRAJECTORIES_FILE"]

TRAJECTORIES_FILE = "scenarios/trajectories.yaml"


@dataclass(frozen=True)
class Axis:
    """p(t) = offset + rate t + amp fn(omega t), fn = sin or cos."""

    offset: float = 0.0
    rate: float = 0.0
    amp: float = 0.0
    omega: float = 0.0
    fn: str = "sin"

    def derivs(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, p_dot, p_ddot) at times ``t``."""
        wt = self.omega * t
        if self.fn == "sin":
            s, c = np.sin(wt), np.cos(wt)
            p = self.amp * s
            pd = self.amp * self.omega * c
            pdd = -self.amp * self.omega ** 2 * s
        else:
            s, c = np.sin(wt), np.cos(wt)
            p = self.amp * c
            pd = -self.amp * self.omega * s
            pdd = -self.amp * self.omega ** 2 * c
        return self.offset + self.rate * t + p, self.rate + pd, pdd


@dataclass(frozen=True)
class Trajectory:
    """A time-parametrised position reference with zero attitude and its initial pose."""

    name: str
    axes: tuple[Axis, Axis, Axis]
    eta0: np.ndarray = field(default_factory=lambda: np.zeros(6))
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def placed(self, origin: np.ndarray) -> "Trajectory":
        """The same trajectory shifted so that its t = 0 point is at ``origin`` (engage pose)."""
        start = self.position(0.0)
        return Trajectory(self.name, self.axes, self.eta0, self.origin + np.asarray(origin) - start)

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration in the earth frame, each (..., 3)."""
        tt = np.asarray(t, dtype=float)
        parts = [a.derivs(tt) for a in self.axes]
        p = np.stack([q[0] for q in parts], axis=-1) + self.origin
        v = np.stack([np.broadcast_to(q[1], tt.shape) for q in parts], axis=-1)
        a = np.stack([np.broadcast_to(q[2], tt.shape) for q in parts], axis=-1)
        return p, v, a

    def position(self, t: float | np.ndarray) -> np.ndarray:
        return self.sample(t)[0]

    def state(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference 12-state X_R(t) and body acceleration nu_dot_R(t) at zero attitude.

        With phi = theta = psi = 0 the body and earth axes coincide, so nu_R = [p_dot, 0] and
        nu_dot_R = [p_ddot, 0].
        """
        p, v, a = self.sample(t)
        shape = p.shape[:-1]
        zeros = np.zeros(shape + (3,))
        x = np.concatenate([p, zeros, v, zeros], axis=-1)
        nu_dot = np.concatenate([a, zeros], axis=-1)
        return x, nu_dot


def _parse_axis(sec: Section) -> Axis:
    sec.only(["offset", "rate", "amp", "omega", "fn"])
    return Axis(
        offset=sec.number("offset", -1e4, 1e4, 0.0),
        rate=sec.number("rate", -5.0, 5.0, 0.0),
        amp=sec.number("amp", -1e3, 1e3, 0.0),
        omega=sec.number("omega", 0.0, 100.0, 0.0),
        fn=sec.choice("fn", ["sin", "cos"], "sin"),
    )


def trajectory_names(path: str | os.PathLike[str] = TRAJECTORIES_FILE) -> list[str]:
    return read_yaml(path).keys()


def load_trajectory(name: str, path: str | os.PathLike[str] = TRAJECTORIES_FILE) -> Trajectory:
    """The trajectory called ``name`` in the scenarios file; unknown names give a ConfigError."""
    root = read_yaml(path)
    if name not in root.data:
        raise ConfigError(f"{root.file}: unknown trajectory {name!r} (known: {', '.join(root.keys())})")
    sec = root.section(name)
    sec.only(["x", "y", "z", "eta0"])
    axes = tuple(_parse_axis(sec.section(k, {})) for k in ("x", "y", "z"))
    eta0 = np.array(sec.vector("eta0", 6, -1e4, 1e4, [0.0] * 6))
    if any(abs(a) > math.pi for a in eta0[3:]):
        raise sec.fail("eta0", f"= {list(eta0)}: angles must be in [-pi, pi]")
    return Trajectory(name, axes, eta0)  # type: ignore[arg-type]
