"""Thruster geometry, ArduSub motor directions and the Blue Robotics T200 thrust curve.

A :class:`ThrusterConfig` is the validated ``thrusters:`` and ``battery:`` sections of a vehicle
YAML: where each of the eight T200s sits (body frame FRD, metres), which way a positive motor
output pushes (unit vector), the vehicle's ``MOT_n_DIRECTION`` parameters and the battery voltage
that picks the thrust curve.

:class:`T200Curve` is Blue Robotics' published thrust-against-pulse-width data at that voltage
(linearly interpolated between the published voltages), made strictly monotone outside its zero
band so that thrust -> PWM is an exact inverse of PWM -> thrust.

Sign convention (the one ArduSub's mixer uses): the physical thrust of motor ``i`` along its
direction ``d_i`` is ``MOT_i_DIRECTION * T(pwm_i)``. With RC passthrough ArduSub no longer applies
``MOT_n_DIRECTION``, so the companion applies it itself (:meth:`companion.thrust.allocation.Allocator.pwm`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from companion.config import ConfigError, Section, read_yaml, resolve

__all__ = [
    "allocation_matrix",
    "KGF", "Thruster", "ThrusterConfig", "T200Curve", "load_thrusters", "directions_from_params",
    "DEFAULT_CURVE",
]

log = logging.getLogger(__name__)

KGF = 9.80665  #: newtons per kilogram-force (standard gravity); the T200 data is in kgf
DEFAULT_CURVE = "thrusters/t200.yaml"
_MAX_MOTORS = 8          # ArduSub VECTORED_6DOF drives motors 1..8
_UNIT_TOL = 0.05         # a configured direction must have a norm within 1 +- this (catches typos)
_TINY = 1e-300           # N: where the inverse curve leaves neutral for the zero band edges


def _frozen_array(values: Any, name: str) -> np.ndarray:
    a = np.array(values, dtype=float).reshape(3)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {values!r}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Thruster:
    """One thruster: ArduSub motor number (1..8), position (FRD, m) and unit thrust direction.

    ``direction`` is the direction of the force on the vehicle for a positive motor output; it is
    normalised on construction.
    """

    motor: int
    position: np.ndarray
    direction: np.ndarray

    def __post_init__(self) -> None:
        if isinstance(self.motor, bool) or not isinstance(self.motor, (int, np.integer)) \
                or not 1 <= int(self.motor) <= _MAX_MOTORS:
            raise ValueError(f"Thruster.motor = {self.motor!r}: must be an integer in [1, {_MAX_MOTORS}]")
        object.__setattr__(self, "motor", int(self.motor))
        object.__setattr__(self, "position", _frozen_array(self.position, "Thruster.position"))
        d = np.array(self.direction, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if not math.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"Thruster.direction = {self.direction!r}: must be a non-zero vector")
        object.__setattr__(self, "direction", _frozen_array(d / norm, "Thruster.direction"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Thruster):
            return NotImplemented
        return (self.motor == other.motor and np.array_equal(self.position, other.position)
                and np.array_equal(self.direction, other.direction))

    def __hash__(self) -> int:
        return hash((self.motor, tuple(self.position), tuple(self.direction)))


def _check_directions(dirs: Iterable[Any], n: int, what: str) -> tuple[int, ...]:
    out = []
    for v in dirs:
        if isinstance(v, bool) or v not in (1, -1):
            raise ValueError(f"{what}: {v!r} is not a motor direction (must be 1 or -1)")
        out.append(int(v))
    if len(out) != n:
        raise ValueError(f"{what}: {len(out)} values for {n} motors")
    return tuple(out)


@dataclass(frozen=True)
class ThrusterConfig:
    """The vehicle's thrusters, in motor order: ``thrusters[i].motor == i + 1``.

    ``motor_directions[i]`` is ``MOT_{i+1}_DIRECTION`` (+1 / -1); ``voltage`` (V) picks the T200
    curve; ``failed`` holds motor numbers the allocation must not use.
    """

    thrusters: tuple[Thruster, ...]
    motor_directions: tuple[int, ...]
    voltage: float
    failed: frozenset[int] = frozenset()
    curve_path: str = DEFAULT_CURVE
    source: str = dataclasses.field(default="", compare=False)

    def __post_init__(self) -> None:
        thrusters = tuple(self.thrusters)
        if not thrusters:
            raise ValueError("ThrusterConfig: no thrusters")
        for i, t in enumerate(thrusters):
            if not isinstance(t, Thruster):
                raise ValueError(f"ThrusterConfig.thrusters[{i}] is not a Thruster")
            if t.motor != i + 1:
                raise ValueError(f"ThrusterConfig: thrusters must be in motor order 1..n, "
                                 f"position {i} holds motor {t.motor}")
        n = len(thrusters)
        dirs = _check_directions(self.motor_directions, n, "ThrusterConfig.motor_directions")
        failed = frozenset(int(m) for m in self.failed)
        bad = sorted(m for m in failed if not 1 <= m <= n)
        if bad:
            raise ValueError(f"ThrusterConfig.failed: motors {bad} do not exist (1..{n})")
        v = float(self.voltage)
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"ThrusterConfig.voltage = {self.voltage!r}: must be a positive number")
        object.__setattr__(self, "thrusters", thrusters)
        object.__setattr__(self, "motor_directions", dirs)
        object.__setattr__(self, "failed", failed)
        object.__setattr__(self, "voltage", v)

    # -- derived, cached (the dataclass is frozen, so these never go stale) ----------------------
    @property
    def n(self) -> int:
        """Number of thrusters."""
        return len(self.thrusters)

    @functools.cached_property
    def positions(self) -> np.ndarray:
        """(n, 3) thruster positions r_i, body FRD, m (read-only)."""
        a = np.array([t.position for t in self.thrusters])
        a.setflags(write=False)
        return a

    @functools.cached_property
    def directions(self) -> np.ndarray:
        """(n, 3) unit thrust directions d_i for a positive motor output (read-only)."""
        a = np.array([t.direction for t in self.thrusters])
        a.setflags(write=False)
        return a

    @functools.cached_property
    def active(self) -> np.ndarray:
        """(n,) bool: True for thrusters that are not failed (read-only)."""
        a = np.array([t.motor not in self.failed for t in self.thrusters])
        a.setflags(write=False)
        return a

    @functools.cached_property
    def matrix(self) -> np.ndarray:
        """B = :func:`allocation_matrix` of this config, cached (read-only)."""
        B = allocation_matrix(self)
        B.setflags(write=False)
        return B

    @functools.cached_property
    def curve(self) -> "T200Curve":
        """The T200 curve at :attr:`voltage` (loaded once per config object)."""
        return T200Curve.load(self.voltage, self.curve_path)

    # -- copies ----------------------------------------------------------------------------------
    def with_directions(self, dirs: Sequence[int]) -> "ThrusterConfig":
        """A copy with ``MOT_n_DIRECTION`` replaced (one +1/-1 per motor, in motor order)."""
        return dataclasses.replace(self, motor_directions=_check_directions(
            dirs, self.n, "with_directions"))

    def with_failed(self, motors: Iterable[int]) -> "ThrusterConfig":
        """A copy with exactly ``motors`` (motor numbers 1..n) marked failed."""
        return dataclasses.replace(self, failed=frozenset(int(m) for m in motors))

    def with_params(self, params: Mapping[str, Any]) -> "ThrusterConfig":
        """A copy with ``MOT_n_DIRECTION`` taken from the vehicle's parameters where present."""
        return self.with_directions(directions_from_params(params, self.motor_directions))


def directions_from_params(params: Mapping[str, Any], current: Sequence[int]) -> tuple[int, ...]:
    """``MOT_1_DIRECTION`` .. ``MOT_n_DIRECTION`` from an ArduSub parameter mapping.

    Motors whose parameter is absent keep ``current``. Values arrive as floats over MAVLink
    (1.0 / -1.0); anything else raises ValueError naming the parameter.
    """
    out = list(current)
    for i in range(len(out)):
        key = f"MOT_{i + 1}_DIRECTION"
        if key in params:
            v = params[key]
            try:
                x = float(v)
            except (TypeError, ValueError):
                x = math.nan
            if x not in (1.0, -1.0):
                raise ValueError(f"vehicle parameter {key} = {v!r}: must be 1 or -1")
            out[i] = int(x)
    return tuple(out)


# ------------------------------------------------------------------------------------------------
# Loading the vehicle's thrusters
# ------------------------------------------------------------------------------------------------
def _parse_motor(item: Any, file: str, where: str) -> Thruster:
    if not isinstance(item, dict):
        raise ConfigError(f"{file}: {where}: must be a mapping with motor, position, direction")
    s = Section(item, file, where)
    s.only(["motor", "position", "direction"])
    motor = s.integer("motor", 1, _MAX_MOTORS)
    pos = s.vector("position", 3, -2.0, 2.0)
    d = s.vector("direction", 3, -1.0, 1.0)
    norm = math.sqrt(sum(x * x for x in d))
    if abs(norm - 1.0) > _UNIT_TOL:
        raise s.fail("direction", f"= {d!r}: must be a unit vector (norm {norm:.3f}, allowed "
                                  f"{1 - _UNIT_TOL:g}..{1 + _UNIT_TOL:g})")
    return Thruster(motor, np.array(pos), np.array(d))


def load_thrusters(path: str | os.PathLike[str] = "vehicle/bluerov2_heavy.yaml") -> ThrusterConfig:
    """Read the ``thrusters:`` and ``battery:`` sections of a vehicle YAML.

    Raises :class:`~companion.config.ConfigError` with one line naming file, field and range.
    """
    root = read_yaml(path)
    sec = root.section("thrusters")
    sec.only(["model", "curve", "motors", "motor_directions", "failed"])
    sec.choice("model", ["t200"], "t200")
    curve_path = str(sec.path("curve", DEFAULT_CURVE))   # relative to the vehicle file
    items = sec.items("motors")
    thrusters = [_parse_motor(it, root.file, f"{sec.where('motors')}[{k}]")
                 for k, it in enumerate(items)]
    thrusters.sort(key=lambda t: t.motor)
    motors = [t.motor for t in thrusters]
    if motors != list(range(1, len(motors) + 1)):
        raise sec.fail("motors", f"motor numbers {motors}: must be 1..n, each once")
    n = len(thrusters)
    dirs = sec.data.get("motor_directions", [1] * n)
    if not isinstance(dirs, list) or len(dirs) != n or any(
            isinstance(v, bool) or v not in (1, -1) for v in dirs):
        raise sec.fail("motor_directions", f"= {dirs!r}: must be a list of {n} values, each 1 or -1")
    failed = sec.data.get("failed", []) or []
    if not isinstance(failed, list) or any(
            isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= n for m in failed):
        raise sec.fail("failed", f"= {failed!r}: must be a list of motor numbers in [1, {n}]")
    bat = root.section("battery")
    bat.only(["voltage", "monitor"])   # monitor: companion.vehicle.battery
    lo, hi = T200Curve.voltage_range(curve_path)
    voltage = bat.number("voltage", lo, hi)
    cfg = ThrusterConfig(tuple(thrusters), tuple(int(v) for v in dirs), voltage,
                         frozenset(failed), curve_path, source=root.file)
    return cfg


# ------------------------------------------------------------------------------------------------
# The T200 curve
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Table:
    file: str
    voltages: np.ndarray   # (V,) ascending
    pwm: np.ndarray        # (P,) ascending, common to all voltages
    force_kgf: np.ndarray  # (V, P)
    current_a: np.ndarray | None   # (V, P), A drawn by one thruster; None: no current_a column
    neutral: float


@functools.lru_cache(maxsize=8)
def _read_table(meta_path: str) -> _Table:
    """Read and check the curve metadata YAML and its CSV (cached: the files are read-only data)."""
    root = read_yaml(meta_path)
    root.only(["name", "data", "pwm_min", "pwm_max", "pwm_neutral"])
    data_name = root.string("data")
    pmin = root.number("pwm_min", 800, 2200)
    pmax = root.number("pwm_max", 800, 2200)
    neutral = root.number("pwm_neutral", 800, 2200)
    csv = Path(root.file).parent / data_name
    try:
        raw = np.genfromtxt(csv, delimiter=",", names=True, dtype=float)
    except OSError:
        raise ConfigError(f"{root.file}: data = {data_name!r}: file {csv} not found") from None
    try:
        v, p, f = raw["voltage_v"], raw["pwm_us"], raw["force_kgf"]
    except (ValueError, IndexError):
        raise ConfigError(f"{csv}: must have columns voltage_v, pwm_us, force_kgf") from None
    cur = raw["current_a"] if "current_a" in (raw.dtype.names or ()) else None
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(p)) and np.all(np.isfinite(f))
            and (cur is None or np.all(np.isfinite(cur)) and np.all(cur >= 0.0))):
        raise ConfigError(f"{csv}: non-numeric, missing or negative values")
    volts = np.unique(v)
    grid = np.sort(p[v == volts[0]])
    forces, currents = [], []
    for volt in volts:
        sel = v == volt
        order = np.argsort(p[sel])
        if not np.array_equal(p[sel][order], grid):
            raise ConfigError(f"{csv}: voltage {volt:g} V has a different PWM grid than {volts[0]:g} V")
        forces.append(f[sel][order])
        if cur is not None:
            currents.append(cur[sel][order])
    if np.any(np.diff(grid) <= 0) or grid[0] != pmin or grid[-1] != pmax or neutral not in grid:
        raise ConfigError(f"{csv}: PWM grid must rise strictly from pwm_min {pmin:g} to pwm_max "
                          f"{pmax:g} through pwm_neutral {neutral:g}")
    arrays = [volts, grid, np.array(forces)] + ([np.array(currents)] if cur is not None else [])
    for a in arrays:
        a.setflags(write=False)
    return _Table(str(csv), arrays[0], arrays[1], arrays[2],
                  arrays[3] if cur is not None else None, neutral)


class T200Curve:
    """Thrust (N) against ESC pulse width (us) of one T200 at one supply voltage.

    Built from sampled data: inside the zero band around neutral the thrust is exactly 0; outside
    it the samples are made strictly monotone by keeping the published end points (1100 / 1900 us)
    and dropping the few interior samples that break monotonicity (measurement noise: at most
    2 per published voltage), then interpolated linearly. Hence

    - :meth:`thrust` is monotone, 0 in the zero band, and clamps PWM to [pwm_min, pwm_max];
    - :meth:`pwm` is its exact inverse outside the zero band, maps 0 N to neutral (1500 us) and
      clamps thrusts beyond the limits to pwm_min / pwm_max.
    """

    def __init__(self, pwm_us: Sequence[float], thrust_n: Sequence[float], *,
                 voltage: float = math.nan, neutral: float = 1500.0, source: str = "",
                 current_a: Sequence[float] | None = None) -> None:
        p = np.asarray(pwm_us, dtype=float).ravel()
        t = np.asarray(thrust_n, dtype=float).ravel()
        if p.size != t.size or p.size < 3 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
            raise ValueError("T200Curve: pwm and thrust must be equal-length finite arrays (>= 3)")
        if np.any(np.diff(p) <= 0):
            raise ValueError("T200Curve: pwm samples must rise strictly")
        hits = np.flatnonzero(p == neutral)
        if hits.size != 1 or t[hits[0]] != 0.0:
            raise ValueError(f"T200Curve: the samples must contain neutral {neutral:g} us at 0 N")
        lo = hi = int(hits[0])
        while lo > 0 and t[lo - 1] == 0.0:
            lo -= 1
        while hi < p.size - 1 and t[hi + 1] == 0.0:
            hi += 1
        rev_p, rev_t = [], []
        last = -math.inf
        for pi, ti in zip(p[:lo], t[:lo]):          # from pwm_min inwards: thrust must rise to 0
            if last < ti < 0.0:
                rev_p.append(pi)
                rev_t.append(ti)
                last = ti
        fwd_p, fwd_t = [], []
        last = math.inf
        for pi, ti in zip(p[hi + 1:][::-1], t[hi + 1:][::-1]):   # from pwm_max inwards
            if 0.0 < ti < last:
                fwd_p.append(pi)
                fwd_t.append(ti)
                last = ti
        if not rev_p or not fwd_p or rev_p[0] != p[0] or fwd_p[0] != p[-1]:
            raise ValueError("T200Curve: need reverse thrust at pwm_min and forward thrust at pwm_max")
        fwd_p.reverse()
        fwd_t.reverse()
        self.dropped = int((lo - len(rev_p)) + (p.size - 1 - hi - len(fwd_p)))
        self.voltage = float(voltage)
        self.neutral = float(neutral)
        self.source = source
        self.pwm_min, self.pwm_max = float(p[0]), float(p[-1])
        self.deadband = (float(p[lo]), float(p[hi]))
        # thrust(pwm): knots through the zero band (np.interp holds the end values beyond them).
        self._knot_p = np.array(rev_p + [p[lo], p[hi]] + fwd_p)
        self._knot_t = np.array(rev_t + [0.0, 0.0] + fwd_t)
        # pwm(thrust): the same knots with the zero band collapsed to neutral at exactly 0 N; the
        # band edges sit at +-_TINY N, so the inverse is exact for every representable thrust.
        self._inv_t = np.array(rev_t + [-_TINY, 0.0, _TINY] + fwd_t)
        self._inv_p = np.array(rev_p + [p[lo], float(neutral), p[hi]] + fwd_p)
        # current(pwm): the published samples as they are (no monotonicity to keep)
        self._cur_p: np.ndarray | None = None
        self._cur_a: np.ndarray | None = None
        if current_a is not None:
            c = np.asarray(current_a, dtype=float).ravel()
            if c.size != p.size or not np.all(np.isfinite(c)) or np.any(c < 0.0):
                raise ValueError("T200Curve: current must be one finite value >= 0 A per pwm sample")
            self._cur_p, self._cur_a = p.copy(), c
        for a in (self._knot_p, self._knot_t, self._inv_t, self._inv_p, self._cur_p, self._cur_a):
            if a is not None:
                a.setflags(write=False)
        if self.dropped:
            log.debug("T200 curve %.2f V: dropped %d non-monotone samples", voltage, self.dropped)

    # -- construction from the shipped data -------------------------------------------------------
    @staticmethod
    def voltage_range(path: str | os.PathLike[str] = DEFAULT_CURVE) -> tuple[float, float]:
        """Lowest and highest published voltage of the data behind ``path``."""
        tab = _read_table(str(resolve(path)))
        return float(tab.voltages[0]), float(tab.voltages[-1])

    @classmethod
    def load(cls, voltage: float, path: str | os.PathLike[str] = DEFAULT_CURVE) -> "T200Curve":
        """The curve at ``voltage``, linear in voltage between the two nearest published ones."""
        tab = _read_table(str(resolve(path)))
        v = float(voltage)
        vmin, vmax = float(tab.voltages[0]), float(tab.voltages[-1])
        if not vmin <= v <= vmax:
            raise ConfigError(f"{tab.file}: voltage {voltage!r} V: must be a number in "
                              f"[{vmin:g}, {vmax:g}] (the published range)")
        k = int(np.searchsorted(tab.voltages, v))

        def at_v(rows: np.ndarray) -> np.ndarray:
            if tab.voltages[k] == v:
                return rows[k]
            v0, v1 = tab.voltages[k - 1], tab.voltages[k]
            w = (v - v0) / (v1 - v0)
            return (1.0 - w) * rows[k - 1] + w * rows[k]

        amps = None if tab.current_a is None else at_v(tab.current_a)
        return cls(tab.pwm, at_v(tab.force_kgf) * KGF, voltage=v, neutral=tab.neutral,
                   source=tab.file, current_a=amps)

    # -- the map and its inverse ----------------------------------------------------------------
    def thrust(self, pwm: Any) -> Any:
        """Thrust in N (negative = reverse) for pulse width(s) ``pwm`` in us, clamped to the range."""
        out = np.interp(pwm, self._knot_p, self._knot_t)   # clamps to the end knots
        if not np.isfinite(out).all():
            raise ValueError(f"T200Curve.thrust: non-finite PWM {pwm!r}")
        return float(out) if out.ndim == 0 else out

    def pwm(self, thrust: Any) -> Any:
        """Pulse width(s) in us for thrust(s) in N: the inverse of :meth:`thrust` (float us)."""
        out = np.interp(thrust, self._inv_t, self._inv_p)   # clamps to pwm_min / pwm_max
        if not np.isfinite(out).all():
            raise ValueError(f"T200Curve.pwm: non-finite thrust {thrust!r}")
        return float(out) if out.ndim == 0 else out

    def current(self, pwm: Any) -> Any:
        """Current in A one thruster draws at pulse width(s) ``pwm`` (us), linear between the
        published samples, PWM clamped to the range; 0 at neutral. ValueError when the curve was
        built without current data (:attr:`has_current`)."""
        if self._cur_p is None or self._cur_a is None:
            raise ValueError(f"T200Curve {self.source or ''}: no current data (column current_a)")
        out = np.interp(pwm, self._cur_p, self._cur_a)
        if not np.isfinite(out).all():
            raise ValueError(f"T200Curve.current: non-finite PWM {pwm!r}")
        return float(out) if out.ndim == 0 else out

    @property
    def has_current(self) -> bool:
        """Whether :meth:`current` has data."""
        return self._cur_a is not None

    @property
    def max_forward(self) -> float:
        """Largest forward thrust, N (at pwm_max)."""
        return float(self._knot_t[-1])

    @property
    def max_reverse(self) -> float:
        """Largest reverse thrust as a positive number, N (at pwm_min)."""
        return float(-self._knot_t[0])

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(pwm, thrust) knots of :meth:`thrust`: ``np.interp(pwm, *knots)`` (read-only arrays)."""
        return self._knot_p, self._knot_t

    def inverse_knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(thrust, pwm) knots of :meth:`pwm`: ``np.interp(thrust, *inverse_knots)`` (read-only)."""
        return self._inv_t, self._inv_p

    def __repr__(self) -> str:
        return (f"T200Curve({self.voltage:g} V: +{self.max_forward:.1f} N / -{self.max_reverse:.1f} N,"
                f" zero band {self.deadband[0]:g}-{self.deadband[1]:g} us)")


def allocation_matrix(cfg: ThrusterConfig) -> np.ndarray:
    """The 6 x n thrust configuration matrix B = [d_i; r_i x d_i] (Fossen 2021, sec. 11.2).

    Column i is the wrench of 1 N of thrust along thruster i's direction. Failed thrusters keep
    their column (geometry); the allocator and :func:`pwm_to_wrench` give them zero thrust.
    """
    d = cfg.directions
    return np.vstack([d.T, np.cross(cfg.positions, d).T])
