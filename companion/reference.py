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

from companion.config import Section, read_yaml

__all__ = ["Axis", "Reference", "Trajectory", "Waypoints", "HoldAfter", "load_trajectory",
           "trajectory_names", "parse_waypoints", "TRAJECTORIES_FILE"]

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


class Reference:
    """A position reference p(t) with zero attitude; subclasses define :meth:`sample`."""

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration in the earth frame, each (..., 3)."""
        raise NotImplementedError

    def position(self, t: float | np.ndarray) -> np.ndarray:
        return self.sample(t)[0]

    def state(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference 12-state X_R(t) and body acceleration nu_dot_R(t) at zero attitude.

        With phi = theta = psi = 0 the body and earth axes coincide, so nu_R = [p_dot, 0] and
        nu_dot_R = [p_ddot, 0].
        """
        p, v, a = self.sample(t)
        zeros = np.zeros(p.shape[:-1] + (3,))
        x = np.concatenate([p, zeros, v, zeros], axis=-1)
        nu_dot = np.concatenate([a, zeros], axis=-1)
        return x, nu_dot


@dataclass(frozen=True)
class Trajectory(Reference):
    """A time-parametrised analytic position reference with zero attitude and its initial pose."""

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



@dataclass(frozen=True)
class Waypoints(Reference):
    """Straight legs between points flown at constant speeds; holds the last point at the end.

    ``points`` (n, 3) earth-frame positions, ``speeds`` (n - 1,) m/s for each leg.
    """

    points: np.ndarray
    speeds: np.ndarray

    @property
    def times(self) -> np.ndarray:
        legs = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(legs / self.speeds)])

    @property
    def eta0(self) -> np.ndarray:
        """The start pose: the first waypoint, level."""
        return np.concatenate([self.points[0], np.zeros(3)])

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def placed(self, origin: np.ndarray) -> "Waypoints":
        return Waypoints(self.points - self.points[0] + np.asarray(origin), self.speeds)

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tt = np.asarray(t, dtype=float)
        times = self.times
        leg = np.clip(np.searchsorted(times, tt, side="right") - 1, 0, len(times) - 2)
        t0, t1 = times[leg], times[leg + 1]
        frac = np.clip((tt - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)[..., None]
        p0, p1 = self.points[leg], self.points[leg + 1]
        p = p0 + frac * (p1 - p0)
        moving = ((tt >= 0) & (tt < times[-1]))[..., None]
        v = np.where(moving, (p1 - p0) / np.maximum(t1 - t0, 1e-12)[..., None], 0.0)
        return p, v, np.zeros_like(p)


@dataclass(frozen=True)
class HoldAfter(Reference):
    """``inner`` until ``t_end``, then hold its position at ``t_end`` (zero velocity)."""

    inner: Reference
    t_end: float

    @property
    def eta0(self) -> np.ndarray:
        return self.inner.eta0

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tt = np.asarray(t, dtype=float)
        p, v, a = self.inner.sample(np.minimum(tt, self.t_end))
        after = (tt > self.t_end)[..., None]
        return p, np.where(after, 0.0, v), np.where(after, 0.0, a)


def parse_waypoints(sec: Section, key: str = "waypoints") -> Waypoints:
    """``[{p: [x, y, z], speed: m/s}, ...]``: the speed of an entry is that of the leg into it."""
    items = sec.items(key)
    if len(items) < 2:
        raise sec.fail(key, "needs at least 2 waypoints")
    pts, speeds = [], []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise sec.fail(f"{key}[{i}]", "must be a mapping {p: [x, y, z], speed: m/s}")
        ws = Section(item, sec.file, sec.where(f"{key}[{i}]"))
        ws.only(["p", "speed"])
        pts.append(ws.vector("p", 3, -1e4, 1e4))
        if i > 0:
            speeds.append(ws.number("speed", 0.01, 2.0, 0.3, lo_open=False))
    pts_a = np.array(pts)
    if np.any(np.linalg.norm(np.diff(pts_a, axis=0), axis=1) < 1e-6):
        raise sec.fail(key, "two consecutive waypoints are the same point")
    return Waypoints(pts_a, np.array(speeds))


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
    sec = root.entry(name, "trajectory")
    sec.only(["x", "y", "z", "eta0"])
    axes = tuple(_parse_axis(sec.section(k, {})) for k in ("x", "y", "z"))
    eta0 = np.array(sec.vector("eta0", 6, -1e4, 1e4, [0.0] * 6))
    if any(abs(a) > math.pi for a in eta0[3:]):
        raise sec.fail("eta0", f"= {list(eta0)}: angles must be in [-pi, pi]")
    return Trajectory(name, axes, eta0)  # type: ignore[arg-type]
