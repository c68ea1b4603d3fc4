"""The service configuration (``config/companion.yaml``) as validated dataclasses."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from companion.config import ConfigError, Section, read_yaml, resolve
from companion.link import LinkError, parse_endpoint
from companion.reference import HoldAfter, Reference, load_trajectory, parse_waypoints

__all__ = ["CompanionConfig", "load_companion_config", "ARDUSUB_MODES", "build_reference"]

#: ArduSub custom_mode numbers (ArduSub/mode.h, ardusub-facts section 5)
ARDUSUB_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
                 "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}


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
    signing_key: str | None = None       # MAVLink 2 signing key file (companion.signing); None = off

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def load_companion_config(path: str | os.PathLike[str] = "companion.yaml", **overrides: object
                          ) -> CompanionConfig:
    """Read and validate the service config; ``overrides`` replace fields (command-line options)."""
    root = read_yaml(path)
    root.only(["vehicle", "link", "telemetry", "loop", "output", "engage", "limits", "mission",
               "controller"])
    link, tel, loop = root.section("link", {}), root.section("telemetry", {}), root.section("loop", {})
    out, eng, lim = root.section("output", {}), root.section("engage", {}), root.section("limits", {})
    mis, ctl = root.section("mission", {}), root.section("controller", {})
    link.only(["connect", "source_system", "source_component", "target_system", "target_component",
               "signing_key",
               "heartbeat_timeout", "reconnect_period"])
    tel.only(["attitude_hz", "position_hz", "servo_hz", "stale_after"])
    loop.only(["rate_hz"])
    out.only(["mode", "neutral_ticks", "param_timeout", "release_mode"])
    eng.only(["mode"])
    lim.only(["max_depth", "min_depth", "max_radius", "max_tilt"])
    mis.only(["trajectory", "placement", "duration", "waypoints"])
    ctl.only(["file", "preset", "l1", "max_failed_solves"])
    connect = link.string("connect", "tcp:127.0.0.1:5777")
    try:
        parse_endpoint(connect)
    except LinkError as exc:
        raise link.fail("connect", str(exc)) from None
    mode_name = eng.choice("mode", sorted(ARDUSUB_MODES), "GUIDED")
    traj = mis.choice("trajectory", ["sine", "helix", "hold", "waypoints"], "sine")
    if traj == "waypoints":
        parse_waypoints(mis)      # validate now, not at engage time
    cfg = dict(
        file=root.file, vehicle=root.string("vehicle", "vehicle/bluerov2_heavy.yaml"), connect=connect,
        source_system=link.integer("source_system", 1, 255, 255),
        source_component=link.integer("source_component", 0, 255, 191),
        target_system=link.integer("target_system", 1, 255, 1),
        target_component=link.integer("target_component", 0, 255, 1),
        heartbeat_timeout=link.number("heartbeat_timeout", 0.5, 10.0, 3.5),
        reconnect_period=link.number("reconnect_period", 0.1, 60.0, 2.0),
        attitude_hz=tel.number("attitude_hz", 1.0, 100.0, 50.0),
        position_hz=tel.number("position_hz", 1.0, 100.0, 50.0),
        servo_hz=tel.number("servo_hz", 0.0, 50.0, 10.0),
        stale_after=tel.number("stale_after", 0.02, 2.0, 0.3),
        rate_hz=loop.number("rate_hz", 1.0, 200.0, 20.0),
        output=out.choice("mode", ["passthrough", "mixer"], "passthrough"),
        neutral_ticks=out.integer("neutral_ticks", 1, 100, 3),
        param_timeout=out.number("param_timeout", 0.2, 30.0, 2.0),
        release_mode=ARDUSUB_MODES[out.choice("release_mode", sorted(ARDUSUB_MODES), "MANUAL")],
        engage_mode=ARDUSUB_MODES[mode_name],
        max_depth=lim.number("max_depth", 0.0, 300.0, 100.0),
        min_depth=lim.number("min_depth", -10.0, 300.0, -0.5),
        max_radius=lim.number("max_radius", 0.1, 10000.0, 200.0),
        max_tilt=lim.number("max_tilt", 0.05, 1.5, 1.0),
        trajectory=traj, placement=mis.choice("placement", ["relative", "absolute"], "relative"),
        duration=mis.number("duration", 0.0, 1e6, 100.0), mission=mis,
        controller_file=ctl.string("file", "controller.yaml"),
        controller_preset=ctl.string("preset", "tracking"), use_l1=ctl.boolean("l1", True),
        max_failed_solves=ctl.integer("max_failed_solves", 0, 20, 3),
        signing_key=(None if link.data.get("signing_key") is None
                     else link.string("signing_key")),
    )
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in cfg:
            raise ConfigError(f"{root.file}: unknown override {key}")
        cfg[key] = value
    if cfg["min_depth"] >= cfg["max_depth"]:
        raise lim.fail("min_depth", f"= {cfg['min_depth']}: must be below limits.max_depth")
    vehicle_path = resolve(str(cfg["vehicle"]))
    if not vehicle_path.exists():
        raise root.fail("vehicle", f"= {cfg['vehicle']!r}: file not found")
    cfg["vehicle"] = str(vehicle_path)
    return CompanionConfig(**cfg)  # type: ignore[arg-type]


def build_reference(cfg: CompanionConfig, origin: np.ndarray) -> Reference:
    """The mission reference, placed at ``origin`` (the engage position) when relative."""
    o = np.asarray(origin, dtype=float)
    if cfg.trajectory == "waypoints":
        wp = parse_waypoints(cfg.mission)
        return wp.placed(o) if cfg.placement == "relative" else wp
    traj = load_trajectory(cfg.trajectory)
    if cfg.placement == "relative":
        traj = traj.placed(o)
    return HoldAfter(traj, cfg.duration)
