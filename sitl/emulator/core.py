"""The emulated BlueROV2 Heavy: truth plant + ArduSub behaviour + MAVLink endpoints, one thread.

One physics step (``1 / physics.rate_hz`` simulated seconds)::

    ArduSub.update(t) -> 16 servo PWMs -> thrusters 1..8 (their wired outputs)
        -> companion.allocation.pwm_to_wrench (T200 curve at the battery's voltage, the motors'
           physical directions) -> [optional first-order thruster lag] -> Plant.step(tau)
           (companion.model, disturbances)
        -> battery drained by the thrusters' current (sitl.world.battery)
        -> due telemetry on every link (HEARTBEAT, ATTITUDE, SYS_STATUS, BATTERY_STATUS, ...),
           statustexts

Between steps the thread serves the sockets (:class:`sitl.emulator.server.Server`). Time runs

- in real time (``speed`` = 1) or ``speed`` x faster, paced on the wall clock, or
- in lockstep: the simulation stands still until :meth:`Emulator.advance` (in-process) or a
  ``COMMAND_LONG MAV_CMD_USER_1`` (31010, param1 = seconds, over MAVLink; acknowledged once the
  time is reached) asks for more. Commands, parameters and overrides are answered while it
  stands still; telemetry streams only as simulated time passes.

The world has a water surface (``environment.surface_z``): above it the hull loses buoyancy
(:mod:`sitl.world.plant`), a thruster out of the water gives no thrust, and the depth telemetry
(LOCAL_POSITION_NED z, GLOBAL_POSITION_INT / VFR_HUD altitude, SCALED_PRESSURE2) reads the
surface, as a pressure sensor does. Position exists only once the EKF has an origin
(``sensors.ekf_origin_delay_s`` after boot; real ArduSub SITL: ~40 s): before it no
LOCAL_POSITION_NED, GLOBAL_POSITION_INT with lat = lon = alt = 0, no home (GET_HOME_POSITION
FAILED), AHRS not healthy in SYS_STATUS, and GUIDED / POSHOLD / AUTO / CIRCLE refused. When the
origin is set, home is set there (HOME_POSITION sent); arming moves home to the vehicle.

Physical motor directions are the ``MOT_n_DIRECTION`` values at construction (the calibrated
vehicle, or ``physical_directions``); a later PARAM_SET of MOT_n_DIRECTION changes what
ArduSub's mixer does, not the motors.


The class is split by role: this module holds the configuration, the wiring (``__init__``), the
clock and the physics step (:meth:`Emulator._step`), lockstep and pacing, and in-process
access; :mod:`sitl.emulator.streams` (:class:`~sitl.emulator.streams.StreamsMixin`) the
telemetry it sends and the stream rates; :mod:`sitl.emulator.commands`
(:class:`~sitl.emulator.commands.CommandsMixin`) the handlers of the messages and commands it
receives.

Usage in-process (tests)::

    with Emulator(listen=["tcp:127.0.0.1:0"], lockstep=True) as emu:
        port = emu.ports[0]          # connect a pymavlink client to tcp:127.0.0.1:<port>
        emu.advance(1.0)             # one simulated second
        emu.snapshot().x             # the true state
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from companion.thrust.allocation import pwm_to_wrench
from companion.config import ConfigError, read_yaml
from companion.vehicle.signing import SigningKey, load_key
from companion.model import load_vehicle
from companion.thrust.thrusters import ThrusterConfig, load_thrusters
from sitl.emulator.ardusub import MODES, N_RC, ArduSub, RcInputConfig, StandinGains
from sitl.emulator.commands import MAV_CMD_LOCKSTEP_ADVANCE, CommandsMixin
from sitl.world.disturbances import Condition, load_condition
from sitl.emulator.missions import MissionProtocol, origin_message
from sitl.emulator.params import ParamStore, load_profile
from sitl.world.battery import Battery, BatteryModel
from sitl.world.plant import Plant, wet_thrusters
from sitl.world.sensors import Origin, depth_m, earth_velocity
from sitl.emulator.server import NetConfig, Peer, RealTimePacer, Server, mavlink2, parse_endpoint
from sitl.emulator.streams import MSG_IDS, STREAM_GROUPS, StreamsMixin

__all__ = ["SitlConfig", "load_sitl_config", "Emulator", "Snapshot", "MSG_IDS", "parse_fail_thruster",
           "thruster_failures", "FAIL_MODES",
           "SensorProfile", "sensor_profile", "PositionFixes", "DelayLine",
           "MAV_CMD_LOCKSTEP_ADVANCE", "STREAM_GROUPS"]

log = logging.getLogger("sitl.emulator")



# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorProfile:
    """A named sensor and actuator model (``sensors.profiles.NAME`` of config/sitl.yaml).

    It adds to the base model of the ``physics:`` / ``sensors:`` keys (state age, white noise,
    ``physics.thruster_lag_s``); every field 0 (the ``ideal`` profile) adds nothing, so that the
    telemetry is bit-identical to a run without profiles. See config/sitl.yaml for each field.
    """

    name: str = "ideal"
    position_rate_hz: float = 0.0        # DVL-like fixes per second; 0 = every message is fresh
    position_noise_m: float = 0.0        # white noise of each horizontal fix (std, m, per axis)
    position_drift_m_sqrt_s: float = 0.0  # random walk of the horizontal fixes (m / sqrt(s))
    velocity_noise_m_s: float = 0.0      # white noise of each velocity fix (std, m/s, per axis)
    dropout_per_s: float = 0.0           # dropouts start at this rate while the DVL tracks (1/s)
    dropout_mean_s: float = 0.0          # mean dropout length (s, exponential)
    dropout_silent: bool = False         # True: no LOCAL_POSITION_NED in a dropout; False: held
    attitude_noise_rad: float = 0.0      # ATTITUDE roll, pitch, yaw white noise (std)
    rate_noise_rad_s: float = 0.0        # ATTITUDE body rates white noise (std)
    depth_noise_m: float = 0.0           # pressure-sensor depth noise (std, m): z and SCALED_PRESSURE2
    telemetry_latency_s: float = 0.0     # one-way delay of streamed telemetry (s)
    command_latency_s: float = 0.0       # one-way delay of RC_CHANNELS_OVERRIDE / MANUAL_CONTROL (s)
    jitter_s: float = 0.0                # extra delay, uniform in [0, jitter_s], per message (s)
    thruster_time_constant_s: float = 0.0   # > 0: replaces physics.thruster_lag_s

    @property
    def position_model(self) -> bool:
        """The horizontal position and velocity come from DVL-like fixes."""
        return self.position_rate_hz > 0

    @property
    def link_model(self) -> bool:
        return self.telemetry_latency_s > 0 or self.command_latency_s > 0 or self.jitter_s > 0


#: sensors.profiles.NAME keys -> (SensorProfile field, low, high)
_PROFILE_NUMBERS: dict[str, dict[str, tuple[str, float, float]]] = {
    "position": {"rate_hz": ("position_rate_hz", 0.0, 400.0),
                 "noise_m": ("position_noise_m", 0.0, 10.0),
                 "drift_m_sqrt_s": ("position_drift_m_sqrt_s", 0.0, 1.0),
                 "velocity_noise_m_s": ("velocity_noise_m_s", 0.0, 10.0),
                 "dropout_per_s": ("dropout_per_s", 0.0, 10.0),
                 "dropout_mean_s": ("dropout_mean_s", 0.0, 600.0)},
    "attitude": {"angle_noise_rad": ("attitude_noise_rad", 0.0, 1.0),
                 "rate_noise_rad_s": ("rate_noise_rad_s", 0.0, 10.0)},
    "depth": {"noise_m": ("depth_noise_m", 0.0, 10.0)},
    "link": {"telemetry_latency_s": ("telemetry_latency_s", 0.0, 5.0),
             "command_latency_s": ("command_latency_s", 0.0, 5.0),
             "jitter_s": ("jitter_s", 0.0, 5.0)},
    "thrusters": {"time_constant_s": ("thruster_time_constant_s", 0.0, 5.0)},
}


def _load_profile(sec: Any, name: str) -> SensorProfile:
    """One ``sensors.profiles.NAME`` section, validated (one-line ConfigErrors)."""
    sec.only(list(_PROFILE_NUMBERS))
    values: dict[str, Any] = {"name": name}
    for group, keys in _PROFILE_NUMBERS.items():
        g = sec.section(group, {})
        g.only(list(keys) + (["dropout"] if group == "position" else []))
        for key, (fld, lo, hi) in keys.items():
            values[fld] = g.number(key, lo, hi, 0.0)
        if group == "position":
            values["dropout_silent"] = g.choice("dropout", ["hold", "silent"], "hold") == "silent"
            if values["dropout_per_s"] > 0 and not (values["position_rate_hz"] > 0
                                                     and values["dropout_mean_s"] > 0):
                raise g.fail("dropout_per_s", "needs rate_hz > 0 and dropout_mean_s > 0")
    return SensorProfile(**values)


FAIL_MODES = ("zero", "stuck")   #: how a failed thruster fails: no thrust, or held at its last pulse


def parse_fail_thruster(text: str) -> tuple[int, float, str]:
    """``MOTOR@T[:MODE]`` (e.g. ``5@20``, ``1@12.5:stuck``) -> (motor 1..8, t >= 0 s, mode).

    Mode ``zero`` (default): the thruster gives no thrust from simulated time T on; ``stuck``:
    it keeps the pulse it received at T. Bad text raises a one-line ConfigError."""
    head, _, mode = str(text).partition(":")
    motor_s, at, t_s = head.partition("@")
    mode = mode.strip() or "zero"
    try:
        motor, t = int(motor_s), float(t_s)
    except ValueError:
        motor, t = 0, math.nan
    if not at or not 1 <= motor <= 8 or not (math.isfinite(t) and t >= 0.0):
        raise ConfigError(f"--fail-thruster {text!r}: must be MOTOR@T[:zero|stuck], motor 1..8, "
                          f"T >= 0 s of simulated time, e.g. 5@20 or 1@12.5:stuck")
    if mode not in FAIL_MODES:
        raise ConfigError(f"--fail-thruster {text!r}: mode {mode!r} is not one of {', '.join(FAIL_MODES)}")
    return motor, t, mode


def thruster_failures(items: Sequence[Any] | None) -> tuple[tuple[int, float, str], ...]:
    """Validated failures from ``(motor, t[, mode])`` tuples or ``MOTOR@T[:MODE]`` strings (one
    per motor; one-line ConfigError otherwise), sorted by time."""
    out: list[tuple[int, float, str]] = []
    for it in items or ():
        if isinstance(it, str):
            out.append(parse_fail_thruster(it))
            continue
        vals = tuple(it) if isinstance(it, (tuple, list)) else ()
        if len(vals) == 2:
            vals = (*vals, "zero")
        if len(vals) != 3 or isinstance(vals[0], bool):
            raise ConfigError(f"fail_thruster {it!r}: must be (motor, t, mode) or 'MOTOR@T[:MODE]'")
        out.append(parse_fail_thruster(f"{vals[0]}@{vals[1]}:{vals[2]}"))
    motors = [m for m, _, _ in out]
    twice = sorted({m for m in motors if motors.count(m) > 1})
    if twice:
        raise ConfigError(f"--fail-thruster: motor {twice[0]} named twice (one failure per motor)")
    return tuple(sorted(out, key=lambda f: f[1]))


def sensor_profile(cfg: "SitlConfig", name: str | None = None) -> SensorProfile:
    """The profile ``name`` of ``cfg`` (None: ``sensors.profile``); unknown: one-line ConfigError."""
    name = cfg.sensor_profile if name is None else name
    profiles = dict(cfg.sensor_profiles)
    if name not in profiles:
        raise ConfigError(f"--sensors {name!r}: unknown sensor profile (known: "
                          f"{', '.join(profiles)}; sensors.profiles of {cfg.source or 'sitl.yaml'})")
    return profiles[name]


@dataclass(frozen=True)
class SitlConfig:
    """config/sitl.yaml, validated (see the file for what each field means)."""

    vehicle: str = "vehicle/bluerov2_heavy.yaml"
    conditions: str = "scenarios/conditions.yaml"
    rate_hz: float = 400.0
    thruster_lag_s: float = 0.0
    thruster_outputs: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    x0: tuple[float, ...] = (0.0, 0.0, 1.0) + (0.0,) * 9
    density: float = 997.0
    gravity: float = 9.80665
    atmosphere_pa: float = 101325.0
    surface_z: float = 0.0
    hull_height_m: float = 0.254
    water_temperature_c: float = 15.0
    origin: Origin = Origin(-35.363261, 149.165230, 0.0)
    rc: RcInputConfig = RcInputConfig()
    pilot_failsafe: bool = True
    latency_s: float = 0.0
    ekf_origin_delay_s: float = 0.0
    noise: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    sensor_profile: str = "ideal"                 # the default of Emulator(sensors=None)
    sensor_profiles: tuple[tuple[str, SensorProfile], ...] = (("ideal", SensorProfile()),)
    streams: tuple[tuple[str, str], ...] = ()
    heartbeat_hz: float = 1.0
    reboot_s: float = 2.0
    vehicle_setup: tuple[tuple[str, float], ...] = ()   # parameters the README's vehicle setup changes
    max_message_rate_hz: float = 400.0
    listen: tuple[str, ...] = ("tcp:127.0.0.1:5760",)
    net: NetConfig = NetConfig()
    max_lag_s: float = 0.25
    standin: StandinGains = StandinGains()
    battery: BatteryModel = BatteryModel()
    source: str = ""


def load_sitl_config(path: str | os.PathLike[str] = "sitl.yaml") -> SitlConfig:
    """Read and validate config/sitl.yaml; errors are one-line ConfigErrors."""
    root = read_yaml(path)
    root.only(["vehicle", "conditions", "physics", "start", "environment", "origin", "rc_input",
               "failsafe", "sensors", "streams", "heartbeat_hz", "max_message_rate_hz",
               "network", "standin", "vehicle_setup", "battery", "reboot_s"])
    setup = root.section("vehicle_setup", {})
    vehicle_setup = tuple((k, setup.number(k, -1e6, 1e6)) for k in setup.keys())
    ph = root.section("physics")
    ph.only(["rate_hz", "thruster_lag_s", "thruster_outputs"])
    outs = ph.vector("thruster_outputs", 8, 1, 16)
    if any(o != int(o) for o in outs):
        raise ph.fail("thruster_outputs", f"= {outs!r}: must be 8 servo output numbers in [1, 16]")
    st = root.section("start")
    st.only(["eta", "nu"])
    eta = st.vector("eta", 6, -1e4, 1e4)
    nu = st.vector("nu", 6, -10.0, 10.0)
    env = root.section("environment")
    env.only(["water", "density_fresh", "density_sea", "gravity", "atmosphere_pa", "surface_z",
              "hull_height_m", "water_temperature_c"])
    water = env.choice("water", ["fresh", "sea"])
    density = env.number(f"density_{water}", 900.0, 1100.0)
    org = root.section("origin")
    org.only(["lat_deg", "lon_deg", "alt_m"])
    rc = root.section("rc_input")
    rc.only(["radio_pwm", "after_override"])
    radio = rc.vector("radio_pwm", N_RC, 0, 2200)
    after = rc.choice("after_override", ["radio", "hold"])
    fs = root.section("failsafe")
    fs.only(["pilot_input"])
    sen = root.section("sensors")
    sen.only(["latency_s", "ekf_origin_delay_s", "noise", "profile", "profiles"])
    noise = sen.section("noise")
    noise_keys = ["attitude_rad", "rate_rad_s", "position_m", "velocity_m_s", "pressure_pa"]
    noise.only(noise_keys)
    prof = sen.section("profiles", {})
    profiles = {"ideal": SensorProfile()}
    for pname in prof.keys():
        profiles[pname] = _load_profile(prof.section(pname, {}), pname)
    default_profile = sen.choice("profile", list(profiles), "ideal")
    streams = root.section("streams")
    pairs = []
    for name in streams.keys():
        if name not in MSG_IDS or name == "HEARTBEAT":
            raise streams.fail(name, f"not a streamed message (allowed: "
                                     f"{', '.join(n for n in MSG_IDS if n != 'HEARTBEAT')})")
        pairs.append((name, streams.choice(name, list(STREAM_GROUPS))))
    net = root.section("network")
    net.only(["listen", "max_clients", "rx_bytes_per_poll", "tx_buffer_bytes", "params_per_step",
              "udp_peer_timeout_s", "max_lag_s"])
    listen = net.items("listen")
    for i, ep in enumerate(listen):
        if not isinstance(ep, str):
            raise net.fail(f"listen[{i}]", f"= {ep!r}: must be tcp:HOST:PORT or udp:HOST:PORT")
        try:
            parse_endpoint(ep)
        except ConfigError as exc:
            raise net.fail(f"listen[{i}]", str(exc)) from None
    sg = root.section("standin")
    fields = list(StandinGains.__dataclass_fields__)
    sg.only(fields)
    gains = StandinGains(**{k: sg.number(k, 0.0, 100.0, getattr(StandinGains(), k)) for k in fields})
    bat = root.section("battery")
    bat.only(["full_v", "empty_v", "capacity_ah", "internal_resistance_ohm", "hotel_current_a",
              "charge"])
    full_v = bat.number("full_v", 5.0, 60.0)
    battery = BatteryModel(full_v=full_v, empty_v=bat.number("empty_v", 1.0, full_v - 0.1),
                           capacity_ah=bat.number("capacity_ah", 0.001, 1000.0),
                           internal_resistance_ohm=bat.number("internal_resistance_ohm", 0.0, 10.0),
                           hotel_current_a=bat.number("hotel_current_a", 0.0, 100.0),
                           charge=bat.number("charge", 0.0, 1.0))
    return SitlConfig(
        vehicle=str(root.path("vehicle")), conditions=str(root.path("conditions")),
        rate_hz=ph.number("rate_hz", 10.0, 2000.0),
        thruster_lag_s=ph.number("thruster_lag_s", 0.0, 5.0),
        thruster_outputs=tuple(int(o) for o in outs),
        x0=tuple(eta + nu),
        density=density, gravity=env.number("gravity", 9.7, 9.9),
        atmosphere_pa=env.number("atmosphere_pa", 5e4, 1.5e5),
        surface_z=env.number("surface_z", -1e4, 1e4),
        hull_height_m=env.number("hull_height_m", 0.0, 10.0, 0.254),
        water_temperature_c=env.number("water_temperature_c", -5.0, 50.0),
        origin=Origin(org.number("lat_deg", -89.0, 89.0), org.number("lon_deg", -180.0, 180.0),
                      org.number("alt_m", -500.0, 9000.0)),
        rc=RcInputConfig(tuple(int(v) for v in radio), after == "hold"),
        pilot_failsafe=fs.choice("pilot_input", ["vehicle", "sitl"]) == "vehicle",
        latency_s=sen.number("latency_s", 0.0, 2.0),
        ekf_origin_delay_s=sen.number("ekf_origin_delay_s", 0.0, 600.0),
        noise=tuple(noise.number(k, 0.0, 1e4, 0.0) for k in noise_keys),  # type: ignore[arg-type]
        sensor_profile=default_profile, sensor_profiles=tuple(profiles.items()),
        streams=tuple(pairs),
        heartbeat_hz=root.number("heartbeat_hz", 0.1, 50.0),
        reboot_s=root.number("reboot_s", 0.0, 120.0, SitlConfig.reboot_s),
        vehicle_setup=vehicle_setup,
        max_message_rate_hz=root.number("max_message_rate_hz", 1.0, 2000.0),
        listen=tuple(str(e) for e in listen),
        net=NetConfig(net.integer("max_clients", 1, 256),
                      net.integer("rx_bytes_per_poll", 256, 1 << 20),
                      net.integer("tx_buffer_bytes", 1 << 12, 1 << 28),
                      net.integer("params_per_step", 1, 1000),
                      net.number("udp_peer_timeout_s", 0.5, 3600.0)),
        max_lag_s=net.number("max_lag_s", 0.01, 10.0),
        standin=gains, battery=battery, source=root.file,
    )


@dataclass(frozen=True)
class Snapshot:
    """A consistent copy of the emulator's state at simulated time ``t``."""

    t: float
    steps: int
    x: np.ndarray                 # true 12-state [eta, nu]
    servo: np.ndarray             # the 16 servo outputs, us (0 = no pulse)
    thruster_pwm: np.ndarray      # what each of the 8 thrusters receives, us
    tau: np.ndarray               # body wrench applied in the last step
    armed: bool
    mode: int
    mode_name: str
    failsafe_pilot: bool
    failsafe_gcs: bool
    clients: int
    rc_in: tuple[int, ...] = field(default=())
    battery_v: float = math.nan   # the pack's terminal voltage (what SYS_STATUS reports), V

    @property
    def depth(self) -> float:
        return float(self.x[2])


# ---------------------------------------------------------------------------------------------
# Sensor and link models of a SensorProfile (seeded; simulated time only)
# ---------------------------------------------------------------------------------------------
class PositionFixes:
    """DVL-like horizontal position and velocity fixes, as the telemetry reports them.

    A fix is taken every ``1 / position_rate_hz`` s (from ``t0``): position = truth (N, E) +
    drift + white noise, velocity = truth (N, E, D) + white noise; the drift is a random walk
    (std ``position_drift_m_sqrt_s * sqrt(period)`` per fix, per axis) that moves only with fixes.
    Between fixes the last fix is held (a zero-order hold at the stream rate: ArduSub's EKF
    would predict between DVL updates with the IMU; holding is the harsher choice). Dropouts
    start as a Poisson process of rate ``dropout_per_s`` while tracking and last an exponential
    time of mean ``dropout_mean_s``; no fix is taken in one (the last is held, or, with
    ``dropout_silent``, :attr:`valid` is False). The random draws are the same for the same
    ``rng`` and the same sequence of :meth:`update` times, whatever the truth.
    """

    def __init__(self, prof: SensorProfile, rng: np.random.Generator, t0: float = 0.0) -> None:
        self.prof = prof
        self.rng = rng
        self.period = 1.0 / prof.position_rate_hz
        self.t0 = float(t0)
        self._k = 0                        # fixes due so far
        self.drift = np.zeros(2)
        self.pos: np.ndarray | None = None   # the held fix: N, E (m)
        self.vel: np.ndarray | None = None   # the held fix: vN, vE, vD (m/s)
        self.fixes = 0
        self.missed = 0
        self.dropouts: deque[tuple[float, float]] = deque(maxlen=1000)  # (start, end) of recent ones
        self._dropout_end = -math.inf
        self._dropped = False              # the last fix due was missed
        self._next_dropout = self._gap(self.t0)

    def _gap(self, t: float) -> float:
        rate = self.prof.dropout_per_s
        return t + float(self.rng.exponential(1.0 / rate)) if rate > 0 else math.inf

    def in_dropout(self, t: float) -> bool:
        return t < self._dropout_end

    @property
    def valid(self) -> bool:
        """There is a position to report (False only in a silent dropout, or before any fix)."""
        return self.pos is not None and not (self.prof.dropout_silent and self._dropped)

    def update(self, t: float, x: np.ndarray) -> bool:
        """Take the fix due at ``t`` (if any) of the 12-state ``x``: returns whether one was taken."""
        if t + 1e-9 < self.t0 + self._k * self.period:
            return False
        self._k = math.floor((t + 1e-9 - self.t0) / self.period) + 1
        while t >= self._next_dropout:         # dropouts that have started by now
            start = self._next_dropout
            self._dropout_end = start + float(self.rng.exponential(self.prof.dropout_mean_s))
            self.dropouts.append((start, self._dropout_end))
            self._next_dropout = self._gap(self._dropout_end)
        if self.in_dropout(t):
            self.missed += 1
            self._dropped = True
            return False
        p = self.prof
        self.drift = self.drift + self.rng.normal(0.0, p.position_drift_m_sqrt_s
                                                  * math.sqrt(self.period), 2)
        x = np.asarray(x, dtype=float)
        self.pos = x[0:2] + self.drift + self.rng.normal(0.0, p.position_noise_m, 2)
        self.vel = earth_velocity(x) + self.rng.normal(0.0, p.velocity_noise_m_s, 3)
        self.fixes += 1
        self._dropped = False
        return True


class DelayLine:
    """FIFO delivery after a delay of ``latency_s + U(0, jitter_s)``, in whole physics steps.

    :meth:`push` returns the step at which the item is due: never before one pushed earlier
    (a serial or TCP link keeps the order), so jitter shows as bunching, not reordering.
    """

    def __init__(self, latency_s: float, jitter_s: float, dt: float, rng: np.random.Generator) -> None:
        self.latency_s = float(latency_s)
        self.jitter_s = float(jitter_s)
        self.dt = float(dt)
        self.rng = rng
        self.items: deque[tuple[int, Any]] = deque()
        self._last = 0

    def delay_steps(self) -> int:
        d = self.latency_s + (float(self.rng.uniform(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0)
        return math.ceil(d / self.dt - 1e-9)

    def push(self, step: int, item: Any) -> int:
        due = max(step + self.delay_steps(), self._last)
        self._last = due
        self.items.append((due, item))
        return due

    def pop_due(self, step: int) -> list[Any]:
        """Everything due at or before ``step``, in the order pushed."""
        out = []
        while self.items and self.items[0][0] <= step:
            out.append(self.items.popleft()[1])
        return out


# ---------------------------------------------------------------------------------------------
# The emulator
# ---------------------------------------------------------------------------------------------
#: rate of the truth log (``Emulator(truth_log=)``, ``rov-sitl --truth``)
TRUTH_LOG_HZ = 50.0


class Emulator(StreamsMixin, CommandsMixin):
    """An emulated ArduSub BlueROV2 Heavy on MAVLink endpoints (see the module docstring).

    ``listen``: endpoints (default: config ``network.listen``, i.e. tcp:127.0.0.1:5760; port 0 =
    ephemeral, see :attr:`ports`). ``gcs``: a UDP GCS to send to. ``scenario``: a disturbance
    condition name, or a :class:`~sitl.world.disturbances.Condition` itself (e.g. a current of
    any speed and direction, as a campaign run has). ``params``: parameter overrides (canonical or profile names), applied after
    the ``params_file``. ``physical_directions``: the motors' real directions (default: the
    MOT_n_DIRECTION values at construction). ``failed_thrusters``: motors that give no thrust.
    ``fail_thruster``: failures during the run, ``(motor, t, mode)`` or ``"MOTOR@T[:MODE]"``
    (:func:`parse_fail_thruster`): from simulated time ``t`` the motor gives no thrust
    (``zero``) or keeps the pulse it had then (``stuck``), whatever ArduSub outputs; the
    snapshot's ``thruster_pwm`` stays what the thruster is sent.
    ``sensors``: a sensor profile of ``sensors.profiles`` (default ``sensors.profile``, ideal:
    perfect telemetry; realistic: DVL-like position, noise, link latency, thruster lag; see
    :class:`SensorProfile`). ``link_latency_s``: the one-way link delay (s, simulated time, in
    [0, 5]) of streamed telemetry and of commands, replacing the profile's ``telemetry_latency_s``
    and ``command_latency_s`` (its jitter stays; None: the profile's). All randomness is drawn
    from ``seed``.
    """

    def __init__(self, *, config: SitlConfig | str | os.PathLike[str] | None = None,
                 listen: Sequence[str] | None = None, gcs: str | None = None,
                 scenario: "str | Condition" = "none", speed: float = 1.0, lockstep: bool = False,
                 params_file: str | os.PathLike[str] | None = None, profile: str = "4.5",
                 seed: int = 0, params: Mapping[str, float] | None = None,
                 physical_directions: Sequence[int] | None = None,
                 failed_thrusters: Sequence[int] | None = None,
                 x0: Sequence[float] | None = None, sensors: str | None = None,
                 signing_key: "SigningKey | str | os.PathLike[str] | None" = None,
                 link_latency_s: float | None = None,
                 fail_thruster: Sequence[Any] | None = None,
                 truth_log: str | os.PathLike[str] | None = None) -> None:
        cfg = config if isinstance(config, SitlConfig) else load_sitl_config(config or "sitl.yaml")
        self.cfg = cfg
        if not (math.isfinite(speed) and 0.01 <= speed <= 1000.0):
            raise ConfigError(f"--speed {speed!r}: must be a number in [0.01, 1000]")
        self.speed = float(speed)
        self.lockstep = bool(lockstep)
        self.dt = 1.0 / cfg.rate_hz
        self.scenario = scenario.name if isinstance(scenario, Condition) else scenario
        # vehicle, thrusters, parameters
        self.vehicle = load_vehicle(cfg.vehicle)
        thr = load_thrusters(cfg.vehicle)
        if failed_thrusters is not None:
            thr = thr.with_failed(failed_thrusters)
        self.profile = load_profile(profile)
        vehicle_params = {**dict(cfg.vehicle_setup),
                          **{f"MOT_{i + 1}_DIRECTION": float(d) for i, d in enumerate(thr.motor_directions)},
                          # the emulated operator set the water's specific gravity right: its depth (z)
                          # and its SCALED_PRESSURE2 agree as ArduSub's do
                          "BARO_SPEC_GRAV": cfg.density / 1000.0}
        self.params = ParamStore(self.profile, params_file, params, base=vehicle_params)
        if physical_directions is None:
            physical_directions = [1 if self.params.get(f"MOT_{i + 1}_DIRECTION") >= 0 else -1
                                   for i in range(thr.n)]
        self.thrusters: ThrusterConfig = thr
        self.fail_thruster = thruster_failures(fail_thruster)
        # the true state for a bench that flies through rov-sitl's sensors (rov-demo --sensors):
        # CSV "t,x,y,z,roll,pitch,yaw" (vehicle s, NED m, rad) at TRUTH_LOG_HZ, line-buffered
        self._truth_every = max(1, round(cfg.rate_hz / TRUTH_LOG_HZ))
        self._truth = None
        if truth_log is not None:
            try:
                self._truth = open(truth_log, "w", buffering=1, encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"--truth {truth_log}: cannot write ({exc.strerror})") from None
            self._truth.write("t,x,y,z,roll,pitch,yaw\n")
        self._stuck: dict[int, float] = {}      # motor -> the pulse it is stuck at (or 1500)
        self.physical_directions = tuple(int(d) for d in physical_directions)
        pwm_to_wrench(np.full(thr.n, 1500.0), thr, self.physical_directions)   # validates
        self.sub = ArduSub(self.params, cfg.rc, pilot_failsafe=cfg.pilot_failsafe,
                           standin=cfg.standin)
        # the world
        condition = scenario if isinstance(scenario, Condition) \
            else load_condition(scenario, cfg.conditions)
        x_init = np.asarray(cfg.x0 if x0 is None else x0, dtype=float)
        if x_init.shape != (12,) or not np.all(np.isfinite(x_init)):
            raise ConfigError(f"x0 = {list(x0 or [])!r}: must be 12 finite numbers [eta, nu]")
        self.plant = Plant(self.vehicle, condition, physics_dt=self.dt, seed=seed, x0=x_init,
                           surface_z=cfg.surface_z, hull_height=cfg.hull_height_m)
        # the pack: its voltage drives the thrusters and is what SYS_STATUS / BATTERY_STATUS say
        self.battery = Battery(cfg.battery, thr.curve_path)
        # the EKF origin (position estimate) and home
        self._origin_at = cfg.ekf_origin_delay_s
        self.boot_t = 0.0                         # plant time of the last boot (reboot)
        self._booting_until = -math.inf
        self._boot_params: list[str] = []         # PARAM_VALUE to send once the boot is over
        self.home: np.ndarray | None = None       # home in the local frame (NED, m)
        self.sub.position_ok = False
        self._rng = np.random.default_rng(seed + 7919)
        self.sensors = sensor_profile(cfg, sensors)
        if link_latency_s is not None:
            if not (isinstance(link_latency_s, (int, float)) and math.isfinite(link_latency_s)
                    and 0.0 <= link_latency_s <= 5.0):
                raise ConfigError(f"link_latency_s = {link_latency_s!r}: must be a number in [0, 5] s")
            self.sensors = replace(self.sensors, telemetry_latency_s=float(link_latency_s),
                                   command_latency_s=float(link_latency_s))
        lag = self.sensors.thruster_time_constant_s or cfg.thruster_lag_s
        self._lag_alpha = 1.0 if lag <= 0 else self.dt / (lag + self.dt)
        self.tau = np.zeros(6)
        self._tau_cmd = np.zeros(6)
        self._wrench_key: tuple[float, ...] | None = None
        self.thruster_pwm = np.full(8, 1500.0)
        # a thruster can be out of the water only while the origin is this close to the surface
        self._thruster_reach = float(np.max(np.linalg.norm(thr.positions, axis=1)))
        n_lat = int(round(cfg.latency_s / self.dt))
        self._history: deque[np.ndarray] = deque(maxlen=n_lat + 1)
        self._history.append(self.plant.x.copy())
        # network
        eps = [parse_endpoint(e) for e in (listen if listen is not None else cfg.listen)]
        gcs_ep = parse_endpoint(gcs, out=True, option="--gcs") if gcs else None
        if len(eps) + (gcs_ep is not None) > 4:
            raise ConfigError("rov-sitl: at most 4 endpoints (stream-rate parameters SR0..SR3)")
        self._group_of = dict(cfg.streams)
        self.server = Server(eps, gcs_ep, cfg.net, self.sub.sysid, self._make_scheduler)
        self.server.on_connect = self._greet
        # the sensor profile's models, each with its own random stream from the seed
        sp = self.sensors
        r_fix, r_att, r_depth, r_tx, r_rx = (
            np.random.default_rng(q) for q in np.random.SeedSequence([int(seed) % (1 << 64), 14]).spawn(5))
        self._att_rng, self._depth_rng = r_att, r_depth
        self._depth_sample: tuple[int, float] = (-1, 0.0)
        self._fixes: PositionFixes | None = None
        if sp.position_model:
            self._fixes = PositionFixes(sp, r_fix, self.plant.t)
            self._fixes.update(self.plant.t, self.plant.x)
        self._tx_delay: list[DelayLine] | None = None
        if sp.telemetry_latency_s > 0 or sp.jitter_s > 0:
            self._tx_delay = [DelayLine(sp.telemetry_latency_s, sp.jitter_s, self.dt, r_tx)
                              for _ in self.server.links]
        self._rx_delay: DelayLine | None = None
        if sp.command_latency_s > 0 or sp.jitter_s > 0:
            self._rx_delay = DelayLine(sp.command_latency_s, sp.jitter_s, self.dt, r_rx)
        if signing_key is not None:     # MAVLink 2 signing: unsigned / wrongly signed input refused
            self.server.signing_key = signing_key if isinstance(signing_key, SigningKey) \
                else load_key(signing_key)
        # threading
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._target_steps = 0
        self._lockstep_acks: list[tuple[Peer, int, int, int]] = []
        self.pacer: RealTimePacer | None = None
        self._busy = 0.0
        self._busy_t0 = time.monotonic()
        self.load = 0.0
        self._handlers: dict[str, Callable[[Peer, Any], None]] = self._command_handlers()
        # the mission protocol (sitl/emulator/missions.py): this class only routes its answers
        self.missions = MissionProtocol()
        self._handlers.update({name: self._on_mission for name in self.missions.handled})
        self._update_origin()

    # -- EKF origin and home -----------------------------------------------------------------------
    @property
    def origin_set(self) -> bool:
        """The EKF has an origin: position telemetry, home and the position modes exist."""
        return self.sub.position_ok

    def _update_origin(self) -> None:
        """Set the origin once ``sensors.ekf_origin_delay_s`` has passed since boot; home with it."""
        if self.sub.position_ok or self.plant.t < self._origin_at:
            return
        self.sub.position_ok = True
        if self._origin_at > 0:
            self.sub.texts.append((6, "EKF3 IMU0 origin set"))
        self._broadcast(self._origin())
        self._set_home()

    def _set_home(self) -> None:
        """Home = the vehicle's position now (depth clamped at the surface); HOME_POSITION to all."""
        x = self.plant.x
        self.home = np.array([float(x[0]), float(x[1]), max(float(x[2]), self.cfg.surface_z)])
        home = self._home_position()
        self.missions.set_home(home.latitude, home.longitude, home.altitude / 1000.0)
        self._broadcast(home)

    def _origin(self) -> Any:
        o = self.cfg.origin
        return origin_message(o.lat_deg, o.lon_deg, o.alt_m, self.plant.t)

    def _on_mission(self, peer: Peer, msg: Any) -> None:
        self._send_mission(self.missions.handle(peer, msg, self.time))

    def _send_mission(self, out: list[tuple[Any, Any]]) -> None:
        """Answers of the mission protocol: to one client, or a text for every link."""
        for to, m in out:
            if isinstance(m, tuple):          # a STATUSTEXT (severity, text)
                if to is None:
                    self.sub.texts.append(m)
                    continue
                m = mavlink2.MAVLink_statustext_message(m[0], m[1].encode()[:50])
            to.send(m)

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulated seconds since the emulator started (the plant's clock)."""
        return self.plant.t

    @property
    def boot_time(self) -> float:
        """Seconds since the autopilot's last boot: its time_boot_ms (a reboot restarts it)."""
        return self.plant.t - self.boot_t

    @property
    def booting(self) -> bool:
        """Within ``reboot_s`` of a reboot: nothing sent, nothing heard, the thrusters stopped."""
        return self.plant.t < self._booting_until

    def reboot(self, now: float) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: ArduSub's state as at boot (:meth:`ArduSub.reboot`),
        the mission upload and the EKF origin lost, the new system id, and ``reboot_s`` of
        silence; the new boot's clock starts at the command, its stream rates are the
        parameters' again (ArduPilot forgets SET_MESSAGE_INTERVAL)."""
        self.sub.reboot(now)
        self.missions.reboot()
        if self.cfg.ekf_origin_delay_s > 0:       # the EKF starts again: no origin for a while
            self.sub.position_ok = False
            self.home = None
            self._origin_at = now + self.cfg.ekf_origin_delay_s
        self.server.srcsys = self.sub.sysid
        for peer in self.server.peers():
            peer.tx.srcSystem = self.sub.sysid
            peer.param_queue.clear()            # a parameter download in progress ends
        self.boot_t = now
        self._booting_until = now + self.cfg.reboot_s
        if self._rx_delay is not None:          # commands still on their way die with the boot
            self._rx_delay.items.clear()
        for link in self.server.links:
            link.scheduler = self._make_scheduler(link.index)
        # the guard saves what it restored: ArduPilot then sends PARAM_VALUE to every link
        self._boot_params = [f"SERVO{s}_FUNCTION" for s in self.sub.guard_restored]

    @property
    def ports(self) -> list[int]:
        """Bound local ports of the endpoints (after :meth:`start`), in ``listen`` order."""
        return [link.bound[1] if link.bound else link.endpoint.port for link in self.server.links]

    @property
    def urls(self) -> list[str]:
        return [link.url for link in self.server.links]

    @property
    def signing_refused(self) -> dict[str, int]:
        """Frames refused by MAVLink 2 signing: {"unsigned": n, "bad_signature": n}."""
        with self._lock:
            return dict(self.server.refused)

    def start(self) -> "Emulator":
        """Open the endpoints and start the simulation thread (ConfigError if a port is taken)."""
        if self._thread is not None:
            raise RuntimeError("Emulator already started")
        self.server.open()
        self.pacer = RealTimePacer(self.dt, self.speed, self.cfg.max_lag_s)
        self._thread = threading.Thread(target=self._run, name="rov-sitl", daemon=True)
        self._thread.start()
        log.info("ArduSub %s profile, scenario %s, %s, physics %g Hz, sensors %s",
                 self.profile.version, self.scenario,
                 "lockstep" if self.lockstep else f"{self.speed:g} x real time",
                 self.cfg.rate_hz, self.sensors.name)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and close every socket (idempotent)."""
        self._stop.set()
        self.server.wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("simulation thread did not stop within %.1f s", timeout)
        else:
            self.server.close()

    def __enter__(self) -> "Emulator":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def error(self) -> BaseException | None:
        return self._error

    # -- lockstep ----------------------------------------------------------------------------------
    def advance(self, seconds: float, timeout: float | None = None) -> float:
        """Lockstep: run ``seconds`` of simulated time (whole physics steps) and return the time.

        Blocks until done; telemetry due in that interval has been written to the sockets.
        """
        if not self.lockstep:
            raise RuntimeError("advance() needs Emulator(lockstep=True)")
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"advance({seconds!r}): must be >= 0 s")
        if self._thread is None:
            raise RuntimeError("advance() before start()")
        n = int(round(seconds / self.dt))
        limit = timeout if timeout is not None else 60.0 + 20.0 * seconds
        deadline = time.monotonic() + limit
        with self._cv:
            target = max(self._target_steps, self.plant.steps + n)
            self._target_steps = target
        self.server.wake()
        with self._cv:
            while self.plant.steps < target:
                if self._error is not None:
                    raise RuntimeError(f"rov-sitl thread failed: {self._error!r}")
                if not self.running:
                    raise RuntimeError("rov-sitl thread is not running")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"advance({seconds}) did not finish within {limit:.1f} s")
                self._cv.wait(min(remaining, 0.5))
            return self.plant.t

    def step_until(self, t: float, timeout: float | None = None) -> float:
        """Lockstep: advance to simulated time ``t`` (no-op if already there)."""
        return self.advance(max(0.0, t - self.time), timeout)

    # -- in-process access -------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(self.plant.t, self.plant.steps, self.plant.x.copy(),
                            self.sub.outputs.copy(), self.thruster_pwm.copy(), self.tau.copy(),
                            self.sub.armed, self.sub.mode, self.sub.mode_name, self.sub.fs_pilot,
                            self.sub.fs_gcs, len(self.server.peers()), tuple(self.sub.rc.radio_in),
                            self.battery.voltage)

    def get_param(self, name: str) -> float:
        with self._lock:
            return self.params.get(name)

    def set_param(self, name: str, value: float) -> float | None:
        """Set a parameter as a PARAM_SET would (announced to all clients)."""
        with self._lock:
            return self._set_param(name, value)

    def call(self, fn: Callable[["Emulator"], Any]) -> Any:
        """Run ``fn(self)`` in step with the simulation thread (holding its lock)."""
        with self._lock:
            return fn(self)

    def status_line(self) -> str:
        s = self.snapshot()
        x = s.x
        rtf = ""
        if not self.lockstep and self.pacer is not None:
            rtf = f"  slips {self.pacer.slips}"
        fs = ("  FAILSAFE " + "+".join(n for n, on in (("pilot", s.failsafe_pilot),
                                                       ("gcs", s.failsafe_gcs)) if on)
              if s.failsafe_pilot or s.failsafe_gcs else "")
        return (f"t={s.t:8.2f} s  {s.mode_name:<9} {'ARMED   ' if s.armed else 'disarmed'}"
                f"  pos N {x[0]:6.2f} E {x[1]:6.2f} D {x[2]:6.2f} m  yaw {math.degrees(x[5]):6.1f} deg"
                f"  thr {' '.join(str(int(p)) for p in s.thruster_pwm)}  clients {s.clients}"
                f"  load {self.load:4.0%}{rtf}{fs}")

    # -- the thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.lockstep:
                    if self.plant.steps < self._target_steps:
                        self._poll(0.0)
                        self._step()
                    else:
                        self._poll(0.002 if self._params_pending() else 0.05)
                else:
                    assert self.pacer is not None
                    w = self.pacer.wait(self.plant.steps)
                    if w > 0:
                        self._poll(min(w, 0.05))
                        continue
                    self._poll(0.0)
                    self._step()
        except BaseException as exc:   # report, never die silently
            self._error = exc
            log.exception("simulation thread failed")
        finally:
            with self._cv:
                self._cv.notify_all()
            self.server.close()
            if self._truth is not None:
                self._truth.close()

    def _params_pending(self) -> bool:
        return any(p.param_queue for p in self.server.peers())

    def _poll(self, timeout: float) -> None:
        self.server.poll(timeout, self._on_message)
        with self._lock:      # output buffers are only touched under the lock
            if not self.booting:
                self._send_param_queues()
                self._send_texts()
            self.server.flush()

    def _step(self) -> None:
        t0 = time.perf_counter()
        with self._cv:
            if self._rx_delay is not None:       # commands whose link delay is over
                for apply in self._rx_delay.pop_due(self.plant.steps):
                    try:
                        apply()
                    except Exception as exc:   # as _on_message: a bad field must not stop us
                        log.warning("delayed pilot command not handled: %s", exc)
            now = self.plant.t
            x = self.plant.x
            depth = depth_m(x[2], self.cfg.surface_z)
            needs_v = self.sub.armed and self.sub.mode != MODES["MANUAL"]
            servo = self.sub.update(now, x, depth, earth_velocity(x) if needs_v else None)
            booting = self.booting
            if booting:                  # no autopilot: no pulse, the ESCs stop
                pwm = np.full(len(self.cfg.thruster_outputs), 1500.0)
            else:
                pwm = np.array([servo[o - 1] for o in self.cfg.thruster_outputs], dtype=float)
            self.thruster_pwm = pwm
            if x[2] < self.cfg.surface_z + self._thruster_reach:   # near the surface
                wet = wet_thrusters(x, self.thrusters.positions, self.cfg.surface_z)
                pwm = np.where(wet, pwm, 1500.0)    # out of the water: no thrust (1500 = 0 N)
            for motor, t_fail, mode in self.fail_thruster:
                if now < t_fail:
                    break
                if motor not in self._stuck:
                    self._stuck[motor] = float(pwm[motor - 1]) if mode == "stuck" else 1500.0
                    log.warning("thruster %d failed at t = %.2f s (%s%s)", motor, now, mode,
                                f" at {self._stuck[motor]:.0f} us" if mode == "stuck" else "")
                if pwm is self.thruster_pwm:
                    pwm = pwm.copy()
                pwm[motor - 1] = self._stuck[motor]
            curve = self.battery.curve()          # the T200 at the pack's voltage now
            key = (*pwm, curve.voltage)
            if key != self._wrench_key:
                self._tau_cmd = pwm_to_wrench(pwm, self.thrusters, self.physical_directions, curve)
                self._wrench_key = key
            # failed thrusters draw nothing; a 0 us pulse neither (the ESC stops)
            self.battery.step(self.dt, np.where(self.thrusters.active, pwm, 1500.0))
            self.tau = self.tau + self._lag_alpha * (self._tau_cmd - self.tau)
            self.plant.step(self.tau)
            self._history.append(self.plant.x.copy())
            if self._truth is not None and self.plant.steps % self._truth_every == 0:
                xt = self.plant.x
                self._truth.write(f"{self.plant.t:.4f},{xt[0]:.5f},{xt[1]:.5f},{xt[2]:.5f},"
                                  f"{xt[3]:.5f},{xt[4]:.5f},{xt[5]:.5f}\n")
            if self._fixes is not None:
                self._fixes.update(self.plant.t, self._history[0])
            if not booting:               # silent while it boots: texts wait in their queue
                self._update_origin()
                self._send_mission(self.missions.update(self.plant.t))
                self._stream()
                for name in self._boot_params:
                    self._broadcast(self._param_value(name))
                self._boot_params = []
                self._send_texts()
                self._send_param_queues()
            self._check_lockstep_acks()
            self.server.flush()
            if self.plant.steps >= self._target_steps:
                self._cv.notify_all()
        self._busy += time.perf_counter() - t0
        wall = time.monotonic()
        if wall - self._busy_t0 >= 1.0:
            self.load = self._busy / (wall - self._busy_t0)
            self._busy, self._busy_t0 = 0.0, wall
