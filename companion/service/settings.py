"""The service configuration (``config/companion.yaml``) as validated dataclasses."""

from __future__ import annotations

import dataclasses
import ipaddress
import os
from dataclasses import dataclass, field

import numpy as np

from companion.config import ConfigError, Section, read_yaml, resolve
from companion.vehicle.ardusub import HOLDS_NO_HORIZONTAL_TARGET, MODES
from companion.vehicle.link import LinkError, parse_endpoint
from companion.safety.topside import TOPSIDE_MODES
from companion.mission.autopilot import (AutopilotSettings, FlightLimits, parse_mission,
                                         parse_settings, plan_reference)
from companion.mission.items import VehicleMission
from companion.mission.reference import (Approach, HoldAfter, Reference, load_trajectory,
                                 parse_waypoints)
from companion.mission.survey import LawnmowerSettings, lawnmower_mission, parse_lawnmower

__all__ = ["CompanionConfig", "load_companion_config", "with_settings", "build_reference",
           "TRAJECTORIES", "OUTPUTS", "PRESETS", "WEB_SETTINGS"]

@dataclass(frozen=True)
class CompanionConfig:
    file: str
    vehicle: str
    connect: str
    source_system: int
    source_component: int
    target_system: int
    target_component: int
    heartbeat_timeout: float
    reconnect_period: float
    attitude_hz: float
    position_hz: float
    servo_hz: float
    stale_after: float
    fix_stale_after: float
    rate_hz: float
    output: str
    neutral_ticks: int
    param_timeout: float
    engage_mode: int
    release_mode: int
    max_depth: float
    min_depth: float
    max_radius: float
    max_tilt: float
    trajectory: str
    placement: str
    duration: float
    mission: Section = field(repr=False, compare=False, default=None)  # type: ignore[assignment]
    controller_file: str = "controller.yaml"
    controller_preset: str = "tracking"
    use_l1: bool = True
    max_failed_solves: int = 3
    signing_key: str | None = None       # MAVLink 2 signing key file (companion.vehicle.signing); None = off
    mission_margin: float = 0.5          # m kept from the limits by the pre-engage check (mission_check)
    wrench_fraction: float = 0.8         # of each axis' thruster wrench the mission's feed-forward may use
    mission_fit: str = "refuse"          # a mission outside the depth envelope: refuse | shift (relative)
    topside: str = "required"            # link.topside: engage only with the topside GCS heard (companion.safety.topside)
    max_override_time: float = 1.0       # s: preflight refuses a longer RC_OVERRIDE_TIME
    stall_after: float = 0.25            # s between two ticks while ACTIVE = the companion stalled
    output_latency: float = 0.25         # s: command -> vehicle -> report, for the output check
    max_rtt: float = 0.4                 # s: link round trip (TIMESYNC) above which the companion releases
    max_delay: float = 0.175             # s one way (half the round trip from the vehicle's stamps and
                                         # its reports of our overrides, companion.estimation.linkdelay) above
                                         # which the companion releases (link latency) and refuses to engage
    delay_window: float = 0.25           # s of samples whose median is the sample way
    thruster_check_s: float = 3.0        # engage.thruster_check_s: the engage check's length (0: none)
    thruster_check_n: float = 10.0       # engage.thruster_check_n: its amplitude per thruster, N
    state_filter: str = "kalman"         # estimator.filter: none (the gated samples) | kalman (companion.estimation.kalman)
    compensate_delay: bool = True        # estimator.compensate_delay: predict over the telemetry -> actuation delay
    velocity_check: bool = False         # estimator.velocity_check: displacement against the velocity's integral
    kalman: object = field(repr=False, compare=False, default=None)   # estimator.kalman tuning (KalmanTuning)
    web_enabled: bool = True             # web.enabled: the companion's own page (companion.web)
    web_host: str = "127.0.0.1"          # web.host: the address it listens on (0.0.0.0 in the BlueOS extension)
    web_port: int = 8420                 # web.port (0: any free port, for tests)
    web_token: str | None = field(default=None, repr=False)   # web.token: needed to change the mission or a setting
    autopilot: AutopilotSettings = AutopilotSettings()   # mission.autopilot (companion.mission.autopilot)
    lawnmower: LawnmowerSettings = LawnmowerSettings()   # mission.lawnmower (companion.mission.survey)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


#: mission.trajectory values: the entries of config/scenarios/trajectories.yaml, the waypoints,
#: the mission uploaded to the vehicle (autopilot) and the lawnmower survey
TRAJECTORIES = ("sine", "helix", "hold", "waypoints", "autopilot", "lawnmower")
#: trajectories planned by companion.mission.autopilot (from the engage pose, not placed)
PLANNED = ("autopilot", "lawnmower")
#: output.mode values
OUTPUTS = ("passthrough", "script", "mixer")
#: estimator.filter values
FILTERS = ("none", "kalman")
#: mission.fit values (companion.mission.check)
FITS = ("refuse", "shift")
#: the presets of config/controller.yaml (the file itself is the authority: see _check_preset)
PRESETS = ("paper", "tracking", "realtime", "thrusters")


def _connect(sec: Section, key: str) -> str:
    connect = sec.string(key, "tcp:127.0.0.1:5777")
    try:
        parse_endpoint(connect)
    except LinkError as exc:
        raise sec.fail(key, str(exc)) from None
    return connect


def _signing_key(sec: Section, key: str) -> str | os.PathLike[str] | None:
    value = sec.data.get(key)
    if value is None or isinstance(value, os.PathLike):
        return value
    return str(sec.path(key))         # relative to companion.yaml's folder (cwd for --signing-key)


def _web_host(sec: Section, key: str) -> str:
    host = sec.string(key, "127.0.0.1")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise sec.fail(key, f"= {host!r}: must be an IP address (127.0.0.1: this machine only; "
                            f"0.0.0.0: every interface)") from None
    return host


def _web_token(sec: Section, key: str) -> str | None:
    value = sec.data.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or len(value) < 16 or not value.isascii() or not value.isprintable() \
            or " " in value:
        raise sec.fail(key, "= ...: must be null (no changes from the page) or a string of at least 16 "
                            "printable ASCII characters without spaces")
    return value


def _mode(default: str, allowed: frozenset[int] | None = None) -> object:
    """An ArduSub mode by name; ``allowed``: the only modes this key may name."""
    names = sorted(n for n, m in MODES.items() if allowed is None or m in allowed)
    return lambda s, k: MODES[s.choice(k, names, default)]


#: CompanionConfig field -> (section of companion.yaml, key there, reader). Overrides (command-line
#: options, test fixtures) go through the same reader as the file, so they are checked the same.
_FIELDS: dict[str, tuple[str, str, object]] = {
    # paths: relative to companion.yaml's folder, or the built-in default in the config folder
    "vehicle": ("", "vehicle", lambda s, k: str(s.path(k, "vehicle/bluerov2_heavy.yaml"))),
    "connect": ("link", "connect", _connect),
    "source_system": ("link", "source_system", lambda s, k: s.integer(k, 1, 255, 255)),
    "source_component": ("link", "source_component", lambda s, k: s.integer(k, 0, 255, 191)),
    "target_system": ("link", "target_system", lambda s, k: s.integer(k, 1, 255, 1)),
    # 0 (MAV_COMP_ID_ALL) would let any component of the vehicle's system speak for it
    "target_component": ("link", "target_component", lambda s, k: s.integer(k, 1, 255, 1)),
    "heartbeat_timeout": ("link", "heartbeat_timeout", lambda s, k: s.number(k, 0.5, 10.0, 3.5)),
    "reconnect_period": ("link", "reconnect_period", lambda s, k: s.number(k, 0.1, 60.0, 2.0)),
    "signing_key": ("link", "signing_key", _signing_key),
    "topside": ("link", "topside", lambda s, k: s.choice(k, TOPSIDE_MODES, "required")),
    "max_rtt": ("link", "max_rtt", lambda s, k: s.number(k, 0.01, 5.0, 0.4)),
    "max_delay": ("link", "max_delay", lambda s, k: s.number(k, 0.005, 2.5, 0.175)),
    "delay_window": ("link", "delay_window", lambda s, k: s.number(k, 0.05, 2.0, 0.25)),
    "attitude_hz": ("telemetry", "attitude_hz", lambda s, k: s.number(k, 1.0, 100.0, 50.0)),
    "position_hz": ("telemetry", "position_hz", lambda s, k: s.number(k, 1.0, 100.0, 50.0)),
    "servo_hz": ("telemetry", "servo_hz", lambda s, k: s.number(k, 0.0, 50.0, 10.0)),
    "output_latency": ("telemetry", "output_latency", lambda s, k: s.number(k, 0.01, 2.0, 0.25)),
    "stale_after": ("telemetry", "stale_after", lambda s, k: s.number(k, 0.02, 2.0, 0.3)),
    "fix_stale_after": ("telemetry", "fix_stale_after", lambda s, k: s.number(k, 0.1, 60.0, 10.0)),
    "rate_hz": ("loop", "rate_hz", lambda s, k: s.number(k, 1.0, 200.0, 20.0)),
    "stall_after": ("loop", "stall_after", lambda s, k: s.number(k, 0.02, 5.0, 0.25)),
    "output": ("output", "mode", lambda s, k: s.choice(k, OUTPUTS, "passthrough")),
    "neutral_ticks": ("output", "neutral_ticks", lambda s, k: s.integer(k, 1, 100, 3)),
    "param_timeout": ("output", "param_timeout", lambda s, k: s.number(k, 0.2, 30.0, 2.0)),
    # a handback gives ArduSub's mode the motors: only a mode that holds no horizontal target of
    # its own (GUIDED, AUTO, POSHOLD, CIRCLE would fly the vehicle to theirs)
    "release_mode": ("output", "release_mode", _mode("MANUAL", HOLDS_NO_HORIZONTAL_TARGET)),
    "max_override_time": ("output", "max_override_time", lambda s, k: s.number(k, 0.1, 10.0, 1.0)),
    "engage_mode": ("engage", "mode", _mode("GUIDED")),
    "thruster_check_s": ("engage", "thruster_check_s", lambda s, k: s.number(k, 0.0, 60.0, 3.0)),
    "thruster_check_n": ("engage", "thruster_check_n",
                         lambda s, k: s.number(k, 0.0, 50.0, 10.0, lo_open=True)),
    "max_depth": ("limits", "max_depth", lambda s, k: s.number(k, 0.0, 300.0, 100.0)),
    "min_depth": ("limits", "min_depth", lambda s, k: s.number(k, -10.0, 300.0, -0.5)),
    "max_radius": ("limits", "max_radius", lambda s, k: s.number(k, 0.1, 10000.0, 200.0)),
    "max_tilt": ("limits", "max_tilt", lambda s, k: s.number(k, 0.05, 1.5, 1.0)),
    "mission_margin": ("limits", "margin", lambda s, k: s.number(k, 0.0, 50.0, 0.5)),
    "wrench_fraction": ("limits", "wrench_fraction",
                        lambda s, k: s.number(k, 0.0, 1.0, 0.8, lo_open=True)),
    "trajectory": ("mission", "trajectory", lambda s, k: s.choice(k, TRAJECTORIES, "sine")),
    "placement": ("mission", "placement", lambda s, k: s.choice(k, ["relative", "absolute"], "relative")),
    "duration": ("mission", "duration", lambda s, k: s.number(k, 0.0, 1e6, 100.0)),
    "mission_fit": ("mission", "fit", lambda s, k: s.choice(k, FITS, "refuse")),
    "autopilot": ("mission", "autopilot", lambda s, k: parse_settings(s.section(k, {}))),
    "lawnmower": ("mission", "lawnmower", lambda s, k: parse_lawnmower(s.section(k, {}))),
    "controller_file": ("controller", "file", lambda s, k: str(s.path(k, "controller.yaml"))),
    "controller_preset": ("controller", "preset", lambda s, k: s.string(k, "thrusters")),
    "use_l1": ("controller", "l1", lambda s, k: s.boolean(k, True)),
    "max_failed_solves": ("controller", "max_failed_solves", lambda s, k: s.integer(k, 0, 20, 3)),
    "state_filter": ("estimator", "filter", lambda s, k: s.choice(k, FILTERS, "kalman")),
    "compensate_delay": ("estimator", "compensate_delay", lambda s, k: s.boolean(k, True)),
    "velocity_check": ("estimator", "velocity_check", lambda s, k: s.boolean(k, False)),
    "web_enabled": ("web", "enabled", lambda s, k: s.boolean(k, True)),
    "web_host": ("web", "host", _web_host),
    "web_port": ("web", "port", lambda s, k: s.integer(k, 0, 65535, 8420)),
    "web_token": ("web", "token", _web_token),
}

#: what the web page may change (with web.token), by its companion.yaml name -> CompanionConfig
#: field; applied at the next engage, never while engaged (companion.web)
WEB_SETTINGS = {"mission.trajectory": "trajectory", "mission.placement": "placement",
                "mission.duration": "duration", "mission.fit": "mission_fit"}

#: how an override names itself in an error (it is not in the file)
OVERRIDE = "override"


def _check_preset(cfg: dict[str, object], where: Section, key: str) -> None:
    """controller.preset must be a preset of the controller file (one line otherwise)."""
    controller = read_yaml(str(cfg["controller_file"]))
    known = controller.keys()
    if cfg["controller_preset"] not in known:
        raise where.fail(key, f"= {cfg['controller_preset']!r}: unknown preset of {controller.file} "
                              f"(known: {', '.join(known)})")


def _read_override(cfg: dict[str, object], mis: Section, name: str, value: object,
                   where: str = OVERRIDE) -> object:
    """One field's new value, read and checked like the file's (a ConfigError line otherwise)."""
    if name not in _FIELDS:
        raise ConfigError(f"{where}: unknown field {name} (known: {', '.join(_FIELDS)})")
    sec, key, read = _FIELDS[name]
    one = Section({key: value}, where, sec, base=os.getcwd())   # paths as typed: cwd
    new = read(one, key)  # type: ignore[operator]
    if name == "trajectory" and new == "waypoints":
        parse_waypoints(mis)
    if name in ("controller_preset", "controller_file"):
        probe = {**cfg, name: new}
        _check_preset(probe, Section({"preset": probe["controller_preset"]}, where, "controller"), "preset")
    return new


def with_settings(cfg: CompanionConfig, changes: dict[str, object], where: str = "web") -> CompanionConfig:
    """``cfg`` with ``changes`` ({companion.yaml name, e.g. "mission.duration": value}) of the
    :data:`WEB_SETTINGS`, each read and checked as the file's value is; a bad one is one
    ConfigError line naming it and nothing changes."""
    fields: dict[str, object] = {}
    current = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    for name, value in changes.items():
        if name not in WEB_SETTINGS:
            raise ConfigError(f"{where}: {name} cannot be changed here (only {', '.join(WEB_SETTINGS)})")
        fields[WEB_SETTINGS[name]] = _read_override(current, cfg.mission, WEB_SETTINGS[name], value, where)
    return dataclasses.replace(cfg, **fields)


def load_companion_config(path: str | os.PathLike[str] = "companion.yaml", **overrides: object
                          ) -> CompanionConfig:
    """Read and validate the service config; ``overrides`` replace fields (command-line options)
    and are validated like the file's values: a bad one is one ConfigError line naming it."""
    root = read_yaml(path)
    root.only(["vehicle", "link", "telemetry", "loop", "output", "engage", "limits", "mission",
               "controller", "estimator", "web"])
    sections = {"": root}
    for name in ("link", "telemetry", "loop", "output", "engage", "limits", "mission", "controller",
                 "estimator", "web"):
        sections[name] = root.section(name, {})
    allowed = {"link": ["connect", "source_system", "source_component", "target_system",
                        "target_component", "signing_key", "heartbeat_timeout", "reconnect_period",
                        "topside", "max_rtt", "max_delay", "delay_window"],
               "telemetry": ["attitude_hz", "position_hz", "servo_hz", "stale_after", "fix_stale_after",
                             "output_latency"],
               "loop": ["rate_hz", "stall_after"],
               "output": ["mode", "neutral_ticks", "param_timeout", "release_mode", "max_override_time"],
               "engage": ["mode", "thruster_check_s", "thruster_check_n"], "limits": ["max_depth", "min_depth", "max_radius", "max_tilt",
                                              "margin", "wrench_fraction"],
               "mission": ["trajectory", "placement", "duration", "fit", "waypoints", "approach",
                           "autopilot", "lawnmower"],
               "controller": ["file", "preset", "l1", "max_failed_solves"],
               "estimator": ["filter", "compensate_delay", "velocity_check", "kalman"],
               "web": ["enabled", "host", "port", "token"]}
    for name, keys in allowed.items():
        sections[name].only(keys)
    mis = sections["mission"]
    cfg: dict[str, object] = {name: read(sections[sec], key)  # type: ignore[operator]
                              for name, (sec, key, read) in _FIELDS.items()}
    if cfg["trajectory"] == "waypoints":
        parse_waypoints(mis)      # validate now, not at engage time
    _check_preset(cfg, sections["controller"], "preset")
    for name, value in overrides.items():
        if value is not None:
            cfg[name] = _read_override(cfg, mis, name, value)
    if cfg["state_filter"] == "kalman" or "kalman" in sections["estimator"].data:
        from companion.estimation.kalman import parse_tuning      # CasADi: only when the filter is used

        cfg["kalman"] = parse_tuning(sections["estimator"].section("kalman", {}))
    lim = sections["limits"]
    if cfg["min_depth"] >= cfg["max_depth"]:
        raise lim.fail("min_depth", f"= {cfg['min_depth']}: must be below limits.max_depth")
    vehicle_path = resolve(str(cfg["vehicle"]))
    if not vehicle_path.exists():
        raise root.fail("vehicle", f"= {cfg['vehicle']!r}: file not found")
    cfg["vehicle"] = str(vehicle_path)
    return CompanionConfig(file=root.file, mission=mis, **cfg)  # type: ignore[arg-type]


def approach_limits(cfg: CompanionConfig) -> tuple[float, float]:
    """(speed m/s, yaw rate rad/s) of an absolute mission's approach (``mission.approach``)."""
    sec = cfg.mission.section("approach", {})
    sec.only(["speed", "yaw_rate"])
    return sec.number("speed", 0.01, 2.0, 0.25), sec.number("yaw_rate", 0.01, 2.0, 0.3)


def build_reference(cfg: CompanionConfig, origin: np.ndarray, yaw: float = 0.0, *,
                    mission: VehicleMission | None = None, limits: FlightLimits | None = None) -> Reference:
    """The mission reference for an engage pose: position ``origin``, heading ``yaw`` (rad).

    relative: the trajectory (or waypoint list, or hold) in the frame of the engage pose:
    rotated about the vertical by ``yaw`` around its t = 0 point, moved there, its yaw
    reference ``yaw`` + its own (:meth:`Trajectory.placed`). absolute: as written, preceded by
    a straight approach from the engage pose to its start (:class:`Approach`,
    ``mission.approach`` speed and yaw rate). Both then hold the last point after the end.

    autopilot (the vehicle's ``mission``, downloaded) and lawnmower: planned from the engage pose
    by :func:`companion.mission.autopilot.plan_reference` within ``limits`` (what the thrusters
    give: :func:`companion.mission.autopilot.flight_limits`; without them the config's speed and
    acceleration), capped by ``mission.autopilot``; a refusal is
    :class:`companion.mission.autopilot.MissionRefused`. Without a mission, autopilot is a hold
    at the engage pose (the controller is sized with it before any download).
    """
    o = np.asarray(origin, dtype=float)
    ref: Reference
    if cfg.trajectory in PLANNED:
        if cfg.trajectory == "lawnmower":
            mission = lawnmower_mission(cfg.lawnmower, o, yaw)
        if mission is None:
            return HoldAfter(load_trajectory("hold").placed(o, yaw), 0.0)
        ap = cfg.autopilot
        _, yaw_rate = approach_limits(cfg)
        lim = (limits or FlightLimits(ap.speed, ap.accel, yaw_rate)).capped(accel=ap.accel, yaw_rate=yaw_rate)
        parsed = parse_mission(mission, speed=ap.speed, radius=ap.radius, max_speed=lim.speed)
        return plan_reference(parsed, o, float(yaw), lim, name=cfg.trajectory)
    if cfg.trajectory == "waypoints":
        wp = parse_waypoints(cfg.mission)
        ref = wp.placed(o, yaw) if cfg.placement == "relative" else wp
    else:
        traj = load_trajectory(cfg.trajectory)
        if cfg.placement == "relative":
            traj = traj.placed(o, yaw)
        ref = HoldAfter(traj, cfg.duration)
    # absolute: approach the start; relative: only if the trajectory's own yaw starts elsewhere
    speed, yaw_rate = approach_limits(cfg)
    app = Approach.from_pose(ref, o, float(yaw), speed, yaw_rate)
    return app if app.t_approach > 1e-9 else ref
