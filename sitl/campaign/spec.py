"""The campaign file (``config/campaigns/*.yaml``) and the run each index stands for.

A campaign is a grid of cells (the product of the ``grid:`` axes, in :data:`AXES` order) x
``seeds`` random draws x ``presets`` x ``controllers``. Run ``index`` is, from slowest to fastest:
cell, seed, preset, controller. Its random axes are drawn from
``numpy.random.default_rng([master_seed, cell, seed])``, so every controller and preset of a
(cell, seed) meets the same sea, the same model error and the same sensor noise, and a run's
inputs depend on nothing but the file and the index (:func:`run_spec`), never on which worker
or in which order it runs.

Each axis is written in one of four forms::

    heading_deg: 30                      # fixed
    sensors: {grid: [ideal, realistic]}  # one cell per value
    current_speed_m_s: {uniform: [0, 1]} # drawn per run, uniform in [lo, hi] (numeric axes)
    failed_thruster: {choice: [none, 1, 8]}  # drawn per run, each value equally likely

Three axes say how the companion is flown rather than what it meets; their defaults are what
config/companion.yaml says (:func:`companion_defaults`):

- ``estimator``: ``none`` (the latest gated samples as they are), ``kalman`` (the Kalman filter
  of companion/estimation/kalman.py and the NMPC started over the telemetry -> actuation delay:
  ``estimator.filter: kalman`` + ``compensate_delay: true``) or ``kalman_no_lookahead`` (the
  filter without the look-ahead: ``compensate_delay: false``);
- ``rate_hz``: the companion's control rate (``loop.rate_hz``); each preset's ``nmpc.dt`` must be
  a whole number of its periods and the period a whole number of :data:`TIME_STEP_S` (fixed or
  grid / choice values only);
- ``battery_v``: the battery voltage the T200 curve is taken at, for the allocation's thrust
  bounds and the thrusters' real ones (default the vehicle file's ``battery.voltage``, the file
  companion.yaml names; within the curve's published range).

What counts as a failed run (the ``failed`` column, :func:`sitl.campaign.sim.fly`): the plant
diverged (non-finite state), or the run was *released*, for the first of these reasons to happen
at or after ``transient_s`` (``release_reason``, at ``release_t_s``; the start from the
trajectory's offset pose ``eta0`` is flown but not judged: on the vehicle a relative mission
starts where the vehicle is):

- ``controller failure`` (:attr:`Cause.CONTROLLER_FAILURE`): more than ``max_failed_solves``
  failed solves in a row, or a failed solve with no previous plan to fly (the companion's own
  rule, ``controller.max_failed_solves``); also a Kalman filter whose prediction diverged (the
  service's tick error: neutral and release; the row's ``estimator_diverged``);
- ``stale telemetry`` (:attr:`Cause.STALE_TELEMETRY`): the newest ATTITUDE or
  LOCAL_POSITION_NED read is older than companion.yaml's ``telemetry.stale_after`` (a long
  ``delay_s``);
- ``limit`` (:attr:`Cause.LIMIT`): roll or pitch beyond ``max_tilt_rad`` (the companion's
  ``limits.max_tilt``; the only limit the campaign checks);
- ``pilot stick input`` (:attr:`Cause.PILOT_STICK_INPUT`): a position error beyond
  ``release_error_m``, where the pilot takes over (the companion itself has no such rule, it is
  the campaign's criterion).

The values are the companion's :class:`~companion.safety.causes.Cause` values, in the order its
supervisor picks the first of them at one instant (:data:`RELEASE_REASONS`); the pilot, who
needs time to react, comes last.

Errors are one-line :class:`~companion.config.ConfigError` s naming the file and the field.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from companion.config import ConfigError, Section, read_yaml
from companion.safety.causes import Cause

#: the campaign's judging defaults (``transient_s``, ``release_error_m``): the start transient
#: not judged (s), and the position error beyond which the pilot takes over (m); the benches
#: that judge as the campaign does (latency, agreement, figures) take them from here
TRANSIENT_S = 5.0
RELEASE_ERROR_M = 1.0

__all__ = ["AXES", "CONTROLLERS", "Axis", "Campaign", "RunSpec", "load_campaign", "run_spec",
           "parse_only", "MODEL_PARAMETERS", "MAX_FAILED_SOLVES", "MAX_TILT_RAD", "ESTIMATORS",
           "TIME_STEP_S", "companion_defaults", "RELEASE_REASONS"]

#: the controllers a campaign compares (use_l1 False / True)
CONTROLLERS = ("nmpc", "l1_nmpc")
#: vehicle parameters the model error perturbs, each by its own factor (1 + U(-e, e))
MODEL_PARAMETERS = ("m", "Ix", "Iy", "Iz") + tuple(f"added_mass{i}" for i in range(6)) + \
    tuple(f"linear_damping{i}" for i in range(6)) + tuple(f"quadratic_damping{i}" for i in range(6))
#: defaults of the release rules the companion applies itself (config/companion.yaml
#: controller.max_failed_solves and limits.max_tilt; tests/sitl/bench/test_campaign.py checks they agree)
MAX_FAILED_SOLVES = 3
MAX_TILT_RAD = 1.0
#: how the companion's state reaches the NMPC (module doc)
ESTIMATORS = ("none", "kalman", "kalman_no_lookahead")
#: the campaign's time grid off the plain path (s): latencies, telemetry streams, thruster lag
TIME_STEP_S = 0.005
#: release reasons (the row's ``release_reason``), in the order the first at one instant is
#: named: the companion supervisor's order (tests check it), then the pilot (module doc)
RELEASE_REASONS = (Cause.STALE_TELEMETRY.value, Cause.CONTROLLER_FAILURE.value, Cause.LIMIT.value,
                   Cause.PILOT_STICK_INPUT.value)


@functools.lru_cache(maxsize=None)
def companion_defaults() -> dict[str, Any]:
    """The ``estimator``, ``rate_hz`` and ``battery_v`` a campaign flies unless it says
    otherwise: config/companion.yaml's ``estimator.filter`` + ``estimator.compensate_delay``,
    ``loop.rate_hz`` and the battery voltage of the vehicle file it names."""
    from companion.service.settings import load_companion_config
    from companion.thrust.thrusters import load_thrusters
    cfg = load_companion_config()
    est = "none" if cfg.state_filter != "kalman" else (
        "kalman" if cfg.compensate_delay else "kalman_no_lookahead")
    return {"estimator": est, "rate_hz": float(cfg.rate_hz),
            "battery_v": float(load_thrusters(cfg.vehicle).voltage)}


@dataclass(frozen=True)
class AxisDef:
    kind: str                 # "name" (string from a list), "thruster" (none / 1..8), "number"
    lo: float = 0.0
    hi: float = 0.0
    default: Any = None
    help: str = ""


#: every axis a campaign may set, in draw order (a run's random values are drawn in this order)
AXES: dict[str, AxisDef] = {
    "trajectory": AxisDef("name", default="sine", help="reference of config/scenarios/trajectories.yaml"),
    "sensors": AxisDef("name", default="ideal", help="sensor profile of config/sitl.yaml sensors.profiles"),
    "failed_thruster": AxisDef("thruster", default="none", help="motor giving no thrust (found as the companion finds it)"),
    "delay_s": AxisDef("number", 0.0, 1.0, 0.0, "extra one-way link delay, added to the profile's (s)"),
    "current_speed_m_s": AxisDef("number", 0.0, 2.0, 0.0, "horizontal water current speed (m/s)"),
    "current_direction_deg": AxisDef("number", -360.0, 360.0, 0.0, "direction the current flows to, from north (deg)"),
    "model_error": AxisDef("number", 0.0, 0.9, 0.0, "bound e: each truth parameter x (1 + U(-e, e)), controller nominal"),
    "heading_deg": AxisDef("number", -180.0, 180.0, None, "starting heading (deg); default the trajectory's"),
    # last: they draw nothing, so adding them left every earlier campaign's draws as they were
    "estimator": AxisDef("name", default="companion", help="none | kalman | kalman_no_lookahead (module doc); "
                                                          "default config/companion.yaml's"),
    "rate_hz": AxisDef("number", 1.0, 200.0, "companion", "control rate (Hz); default companion.yaml loop.rate_hz"),
    "failure_t_s": AxisDef("number", 0.0, 3600.0, 0.0, "when the failed thruster stops (s from the "
                                                       "start; 0: dead from the start)"),
    # the range is the T200 curve's published one, checked in load_campaign (_check_voltage)
    "battery_v": AxisDef("number", 0.0, math.inf, "companion", "battery voltage (V) of the thrust "
                                                               "bounds; default the vehicle file's"),
}


@dataclass(frozen=True)
class Axis:
    name: str
    form: str                         # fixed | grid | uniform | choice
    values: tuple[Any, ...]           # fixed: (v,); grid / choice: the values; uniform: (lo, hi)


@dataclass(frozen=True)
class Campaign:
    """A validated campaign file. ``digest`` identifies its content (resume checks it)."""

    name: str
    master_seed: int
    duration_s: float
    seeds: int
    controllers: tuple[str, ...]
    presets: tuple[str, ...]
    axes: tuple[Axis, ...]
    release_error_m: float            # error after the transient beyond which the pilot takes over
    transient_s: float
    max_failed_solves: int            # the companion's controller.max_failed_solves
    max_tilt_rad: float               # the companion's limits.max_tilt
    source: str = ""

    @property
    def grid(self) -> list[Axis]:
        return [a for a in self.axes if a.form == "grid"]

    @property
    def cells(self) -> list[tuple[Any, ...]]:
        """Grid cells in order: the product of the grid axes' values (one empty cell if none)."""
        return list(itertools.product(*(a.values for a in self.grid)))

    @property
    def runs_per_cell(self) -> int:
        return self.seeds * len(self.presets) * len(self.controllers)

    @property
    def runs(self) -> int:
        return len(self.cells) * self.runs_per_cell

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        d["axes"] = {a.name: {"form": a.form, "values": list(a.values)} for a in self.axes}
        return d

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """Everything one run needs (picklable, sent to a worker)."""

    index: int
    cell: int
    seed: int                         # the draw within the cell (0 .. seeds-1)
    preset: str
    controller: str
    trajectory: str
    sensors: str
    failed_thruster: int              # 0 = none, else motor number
    delay_s: float
    current_speed_m_s: float
    current_direction_deg: float
    model_error: float
    heading_deg: float                # nan: the trajectory's own
    estimator: str                    # one of ESTIMATORS
    rate_hz: float                    # the companion's control rate
    battery_v: float                  # the T200 curve's voltage (thrust bounds)
    failure_t_s: float                # when failed_thruster stops giving thrust (s)
    model_factors: tuple[float, ...]  # one per MODEL_PARAMETERS
    noise_seed: int
    duration_s: float
    release_error_m: float
    transient_s: float
    max_failed_solves: int
    max_tilt_rad: float

    def inputs(self) -> dict:
        """The run's inputs as flat columns (no model_factors)."""
        d = asdict(self)
        d.pop("model_factors")
        return d


def _known(what: str) -> list[str]:
    if what == "estimator":
        return list(ESTIMATORS)
    if what == "trajectory":
        from companion.ui.cliargs import reference_names
        return reference_names()
    from sitl.emulator.core import load_sitl_config
    return [n for n, _ in load_sitl_config().sensor_profiles]


def _value(sec: Section, name: str, raw: Any, where: str) -> Any:
    d = AXES[name]
    bad = lambda msg: ConfigError(f"{sec.file}: {sec.where(name)}{where}: = {raw!r}: {msg}")  # noqa: E731
    if d.kind == "name":
        known = _known(name)
        if raw not in known:
            raise bad(f"must be one of {', '.join(known)}")
        return str(raw)
    if d.kind == "thruster":
        if raw in ("none", None, 0):
            return 0
        if isinstance(raw, bool) or not isinstance(raw, int) or not 1 <= raw <= 8:
            raise bad("must be none or a motor number 1-8")
        return int(raw)
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw) \
            or not d.lo <= raw <= d.hi:
        raise bad(f"must be a number in [{d.lo:g}, {d.hi:g}]")
    return float(raw)


def _axis(sec: Section, name: str) -> Axis:
    raw = sec.data[name]
    if not isinstance(raw, dict):
        return Axis(name, "fixed", (_value(sec, name, raw, ""),))
    if len(raw) != 1 or next(iter(raw)) not in ("grid", "uniform", "choice"):
        raise sec.fail(name, f"= {raw!r}: must be a value or one of {{grid: [...]}}, "
                             f"{{uniform: [lo, hi]}}, {{choice: [...]}}")
    form, vals = next(iter(raw.items()))
    if not isinstance(vals, list) or not vals:
        raise sec.fail(f"{name}.{form}", f"= {vals!r}: must be a non-empty list")
    values = tuple(_value(sec, name, v, f".{form}[{i}]") for i, v in enumerate(vals))
    if form == "uniform":
        if AXES[name].kind != "number":
            raise sec.fail(name, "uniform needs a numeric axis (use choice for names)")
        if len(values) != 2 or not values[0] <= values[1]:
            raise sec.fail(f"{name}.uniform", f"= {vals!r}: must be [lo, hi] with lo <= hi")
    if form == "grid" and len(set(values)) != len(values):
        raise sec.fail(f"{name}.grid", f"= {vals!r}: values repeat")
    return Axis(name, form, values)


def load_campaign(path: str | os.PathLike[str]) -> Campaign:
    """Read and validate a campaign file (relative paths: inside the config folder, e.g.
    ``campaigns/quick.yaml``); every error is one ConfigError line."""
    from companion.control.controller import preset_names

    root = read_yaml(path)
    root.only(["name", "master_seed", "duration_s", "seeds", "controllers", "presets", "axes",
               "release_error_m", "transient_s", "max_failed_solves", "max_tilt_rad"])
    controllers = tuple(root.items("controllers"))
    for i, c in enumerate(controllers):
        if c not in CONTROLLERS:
            raise root.fail(f"controllers[{i}]", f"= {c!r}: must be one of {', '.join(CONTROLLERS)}")
    if len(set(controllers)) != len(controllers):
        raise root.fail("controllers", "values repeat")
    presets = tuple(root.items("presets"))
    known = preset_names()
    for i, p in enumerate(presets):
        if p not in known:
            raise root.fail(f"presets[{i}]", f"= {p!r}: unknown preset (known: {', '.join(known)})")
    if len(set(presets)) != len(presets):
        raise root.fail("presets", "values repeat")
    axes_sec = root.section("axes", {})
    axes_sec.only(list(AXES))
    axes = []
    for name, d in AXES.items():
        if axes_sec.has(name):
            axes.append(_axis(axes_sec, name))
        else:
            default = companion_defaults()[name] if d.default == "companion" else d.default
            axes.append(Axis(name, "fixed", (_value(axes_sec, name, default, "")
                                             if default is not None else math.nan,)))
    _check_rates(axes_sec, axes[list(AXES).index("rate_hz")], presets)
    _check_voltage(axes_sec, axes[list(AXES).index("battery_v")])
    duration = root.number("duration_s", 0.0, 3600.0, lo_open=True)
    transient = root.number("transient_s", 0.0, 3600.0, TRANSIENT_S)
    camp = Campaign(
        name=root.string("name", os.path.splitext(os.path.basename(root.file))[0]),
        master_seed=root.integer("master_seed", 0, 2 ** 63 - 1),
        duration_s=duration, seeds=root.integer("seeds", 1, 1_000_000),
        controllers=controllers, presets=presets, axes=tuple(axes),
        release_error_m=root.number("release_error_m", 0.0, 100.0, RELEASE_ERROR_M, lo_open=True),
        transient_s=transient,
        max_failed_solves=root.integer("max_failed_solves", 0, 20, MAX_FAILED_SOLVES),
        max_tilt_rad=root.number("max_tilt_rad", 0.05, 1.5, MAX_TILT_RAD), source=root.file)
    if camp.runs > 10_000_000:
        raise root.fail("seeds", f"{camp.runs} runs: at most 10,000,000")
    return camp


def _check_rates(sec: Section, axis: Axis, presets: tuple[str, ...]) -> None:
    """Every rate must fit each preset's NMPC interval and the time grid (module doc)."""
    from companion.control.controller import load_controller_config

    if axis.form == "uniform":
        raise sec.fail("rate_hz", "a control rate is a fixed value, a grid or a choice, not uniform")
    for rate in axis.values:
        period = 1.0 / rate
        ticks = period / TIME_STEP_S
        if abs(ticks - round(ticks)) > 1e-6:
            raise sec.fail("rate_hz", f"= {rate:g}: the period {period:g} s must be a whole "
                                      f"multiple of {TIME_STEP_S:g} s")
        for p in presets:
            dt = load_controller_config(preset=p).nmpc.dt
            every = round(dt / period)
            if every < 1 or abs(every * period - dt) > 1e-9:
                raise sec.fail("rate_hz", f"= {rate:g}: preset {p}'s nmpc.dt = {dt:g} s must be a "
                                          f"whole multiple of the period {period:g} s")


def _check_voltage(sec: Section, axis: Axis) -> None:
    """Every battery voltage must lie in the vehicle's T200 curve's published range."""
    from companion.service.settings import load_companion_config
    from companion.thrust.thrusters import T200Curve, load_thrusters

    lo, hi = T200Curve.voltage_range(load_thrusters(load_companion_config().vehicle).curve_path)
    for v in axis.values:
        if not lo <= v <= hi:
            raise sec.fail("battery_v", f"= {v:g}: must be a number in [{lo:g}, {hi:g}] (the "
                                        f"T200 curve's published range)")


def run_spec(c: Campaign, index: int) -> RunSpec:
    """The run ``index`` (0 .. runs-1) of ``c``: a pure function of the campaign and the index."""
    if not 0 <= index < c.runs:
        raise ConfigError(f"run index {index}: campaign {c.name} has runs 0-{c.runs - 1}")
    n_ctrl, n_pre = len(c.controllers), len(c.presets)
    controller = c.controllers[index % n_ctrl]
    preset = c.presets[(index // n_ctrl) % n_pre]
    seed = (index // (n_ctrl * n_pre)) % c.seeds
    cell = index // c.runs_per_cell
    cell_values = dict(zip((a.name for a in c.grid), c.cells[cell]))
    rng = np.random.default_rng([c.master_seed, cell, seed])
    v: dict[str, Any] = {}
    for a in c.axes:                                 # AXES order: the draw order
        if a.form == "fixed":
            v[a.name] = a.values[0]
        elif a.form == "grid":
            v[a.name] = cell_values[a.name]
        elif a.form == "uniform":
            v[a.name] = float(rng.uniform(a.values[0], a.values[1]))
        else:
            v[a.name] = a.values[int(rng.integers(len(a.values)))]
    e = float(v["model_error"])
    factors = tuple(float(f) for f in 1.0 + rng.uniform(-e, e, len(MODEL_PARAMETERS)))
    noise_seed = int(rng.integers(2 ** 31 - 1))
    return RunSpec(index=index, cell=cell, seed=seed, preset=preset, controller=controller,
                   trajectory=v["trajectory"], sensors=v["sensors"],
                   failed_thruster=int(v["failed_thruster"]), delay_s=float(v["delay_s"]),
                   current_speed_m_s=float(v["current_speed_m_s"]),
                   current_direction_deg=float(v["current_direction_deg"]), model_error=e,
                   heading_deg=float(v["heading_deg"]), estimator=str(v["estimator"]),
                   rate_hz=float(v["rate_hz"]), battery_v=float(v["battery_v"]),
                   failure_t_s=float(v["failure_t_s"]),
                   model_factors=factors,
                   noise_seed=noise_seed, duration_s=c.duration_s,
                   release_error_m=c.release_error_m, transient_s=c.transient_s,
                   max_failed_solves=c.max_failed_solves, max_tilt_rad=c.max_tilt_rad)


def parse_only(text: str, runs: int) -> list[int]:
    """``"3"``, ``"0-9"``, ``"0-999/5"`` (every 5th), comma-separated: sorted unique indexes in
    0 .. runs-1; anything else is one ConfigError line."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            rng, _, step = part.partition("/")
            lo, _, hi = rng.partition("-")
            a, b = int(lo), int(hi) if hi else int(lo)
            s = int(step) if step else 1
        except ValueError:
            raise ConfigError(f"--only {text!r}: must be INDEX, FIRST-LAST or FIRST-LAST/STEP, "
                              f"comma-separated") from None
        if not (0 <= a <= b < runs and s >= 1):
            raise ConfigError(f"--only {part!r}: indexes must lie in 0-{runs - 1}")
        out.update(range(a, b + 1, s))
    return sorted(out)
