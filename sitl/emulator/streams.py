"""The emulator's outgoing MAVLink: telemetry streams, their rates, and the other messages it sends.

Each link (endpoint) has a :class:`sitl.emulator.server.StreamScheduler`; its default intervals
come from the stream-rate parameters ``SRn_<group>`` (``streams:`` of config/sitl.yaml maps each
streamed message to its group) and HEARTBEAT's ``heartbeat_hz``; SET_MESSAGE_INTERVAL
(:mod:`sitl.emulator.commands`) sets one message's interval on a link. Every physics step,
:meth:`StreamsMixin._stream` builds the messages due (once per step, shared by the links) from
the sensed state: the truth delayed by ``sensors.latency_s``, with the sensor profile's noise and
DVL-like position fixes, sent now or through the link's telemetry delay line.

:class:`StreamsMixin` is a part of :class:`sitl.emulator.core.Emulator` and works on its state
(the plant, ArduSub, parameters, server, sensor models); it is not used alone.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl.emulator.ardusub import N_RC, sys_status_flags
from sitl.emulator.server import Peer, StreamScheduler, mavlink2
from sitl.world.sensors import depth_m, earth_velocity, heading_cdeg, lat_lon, pressure_pa, wrap_pi

if TYPE_CHECKING:
    from collections import deque

    from companion.thrust.thrusters import ThrusterConfig
    from sitl.emulator.ardusub import ArduSub
    from sitl.emulator.core import DelayLine, PositionFixes, SensorProfile, SitlConfig
    from sitl.emulator.params import ParamStore
    from sitl.emulator.server import Server
    from sitl.world.battery import Battery
    from sitl.world.plant import Plant

__all__ = ["MSG_IDS", "MSG_NAMES", "STREAM_GROUPS", "StreamsMixin"]

log = logging.getLogger("sitl.emulator")

#: streamed message name -> MAVLink message id
MSG_IDS: dict[str, int] = {
    "HEARTBEAT": 0, "SYS_STATUS": 1, "ATTITUDE": 30, "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33, "SERVO_OUTPUT_RAW": 36, "RC_CHANNELS": 65, "VFR_HUD": 74,
    "SCALED_PRESSURE2": 137, "MISSION_CURRENT": 42, "BATTERY_STATUS": 147,
}
#: MAVLink message id -> streamed message name
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}
#: stream groups (SRn_<group>) and their MAV_DATA_STREAM ids for REQUEST_DATA_STREAM
STREAM_GROUPS: dict[str, int] = {"RAW_SENS": 1, "EXT_STAT": 2, "RC_CHAN": 3, "RAW_CTRL": 4,
                                 "POSITION": 6, "EXTRA1": 10, "EXTRA2": 11, "EXTRA3": 12}


class StreamsMixin:
    """Telemetry streams and outgoing messages of the :class:`~sitl.emulator.core.Emulator`."""

    if TYPE_CHECKING:   # the Emulator's state these methods use
        cfg: SitlConfig
        sub: ArduSub
        params: ParamStore
        plant: Plant
        server: Server
        thrusters: ThrusterConfig
        battery: Battery
        sensors: SensorProfile
        home: np.ndarray | None
        load: float
        _history: deque[np.ndarray]
        _rng: np.random.Generator
        _att_rng: np.random.Generator
        _depth_rng: np.random.Generator
        _depth_sample: tuple[int, float]
        _fixes: PositionFixes | None
        _tx_delay: list[DelayLine] | None
        _lock: Any

        @property
        def time(self) -> float: ...
        @property
        def boot_time(self) -> float: ...

    # -- stream rates -------------------------------------------------------------------------------
    def _group_interval(self, link_index: int, group: str) -> float | None:
        rate = self.params.get(f"SR{link_index}_{group}")
        return 1.0 / rate if rate > 0 else None

    def _make_scheduler(self, link_index: int) -> StreamScheduler:
        defaults: dict[int, float | None] = {MSG_IDS["HEARTBEAT"]: 1.0 / self.cfg.heartbeat_hz}
        for name, group in self.cfg.streams:
            defaults[MSG_IDS[name]] = self._group_interval(link_index, group)
        return StreamScheduler(defaults, 1.0 / self.cfg.max_message_rate_hz)

    def _apply_group_rate(self, link_index: int, group: str) -> None:
        if link_index >= len(self.server.links):
            return
        sched = self.server.links[link_index].scheduler
        for name, g in self.cfg.streams:
            if g == group:
                sched.set_default(MSG_IDS[name], self._group_interval(link_index, group), self.time)

    # -- streamed telemetry -------------------------------------------------------------------------
    def _stream(self) -> None:
        now = self.plant.t
        built: dict[int, Any] = {}
        for link in self.server.links:
            if not link.peers:
                continue
            for msg_id in link.scheduler.due(now):
                if msg_id not in built:
                    built[msg_id] = self._build(msg_id)
                m = built[msg_id]
                if m is not None:
                    if self._tx_delay is None:
                        link.send(m)
                    else:                # sent later, on the simulated clock
                        self._tx_delay[link.index].push(self.plant.steps, m)
        if self._tx_delay is not None:
            for link, line in zip(self.server.links, self._tx_delay):
                for m in line.pop_due(self.plant.steps):
                    link.send(m)

    def _sensed(self) -> np.ndarray:
        """The state telemetry reports: delayed by ``sensors.latency_s``, with noise if set."""
        x = self._history[0].copy()
        sa, sr, sp, sv, _ = self.cfg.noise
        if sa or sr or sp or sv:
            x[0:3] += self._rng.normal(0.0, sp, 3) if sp else 0.0
            x[3:6] += self._rng.normal(0.0, sa, 3) if sa else 0.0
            x[6:9] += self._rng.normal(0.0, sv, 3) if sv else 0.0
            x[9:12] += self._rng.normal(0.0, sr, 3) if sr else 0.0
        return x

    def _depth_noise(self) -> float:
        """The pressure sensor's depth noise (m): one sample per physics step, shared by every
        message built in it (LOCAL_POSITION_NED z, GLOBAL_POSITION_INT, VFR_HUD, SCALED_PRESSURE2)."""
        step, n = self._depth_sample
        if step != self.plant.steps:
            n = float(self._depth_rng.normal(0.0, self.sensors.depth_noise_m))
            self._depth_sample = (self.plant.steps, n)
        return n

    def _build(self, msg_id: int) -> Any:
        """Build one telemetry message for the current time (None: nothing to send yet)."""
        now = self.boot_time            # the autopilot's clock: from its last boot
        ms = int(now * 1000.0) & 0xFFFFFFFF
        name = MSG_NAMES[msg_id]
        if name == "HEARTBEAT":
            base, custom, status = self.sub.heartbeat()
            return mavlink2.MAVLink_heartbeat_message(12, 3, base, custom, status, 3)
        if name == "SERVO_OUTPUT_RAW":
            o = [int(v) for v in self.sub.outputs]
            return mavlink2.MAVLink_servo_output_raw_message(int(now * 1e6) & 0xFFFFFFFF, 0, *o)
        if name == "RC_CHANNELS":
            # GCS_MAVLINK::send_rc_channels: every channel's radio_in, which holds the active
            # override (ours, another GCS's, MANUAL_CONTROL's); chancount is the receiver's
            # (RC_Channels::get_valid_channel_count: 0 without one); rssi 255 = unknown
            rc = [int(v) for v in self.sub.rc.radio_in] + [0, 0]
            count = 0 if self.sub.rc.cfg.hold_without_receiver else N_RC
            return mavlink2.MAVLink_rc_channels_message(ms, count, *rc, 255)
        if name == "MISSION_CURRENT":
            return self.missions.current()
        if name == "SYS_STATUS":
            present, enabled, health = sys_status_flags(self.sub.mode, self.sub.armed,
                                                        self.sub.position_ok)
            mv, ca, pct = self._battery_fields()
            return mavlink2.MAVLink_sys_status_message(
                present, enabled, health, int(min(self.load, 1.0) * 1000), mv, ca, pct,
                0, 0, 0, 0, 0, 0)
        if name == "BATTERY_STATUS":
            # GCS_MAVLINK::send_battery_status of a pack-only monitor: the pack voltage in cell 0,
            # the other cells UINT16_MAX; temperature unknown (INT16_MAX)
            mv, ca, pct = self._battery_fields()
            cells = [mv] + [_UINT16_MAX] * 9
            return mavlink2.MAVLink_battery_status_message(
                0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LION, _INT16_MAX,
                cells, ca, int(round(self.battery.consumed_ah * 1000.0)), -1, pct)
        x = self._sensed()
        sp = self.sensors
        if name == "ATTITUDE":
            if sp.attitude_noise_rad or sp.rate_noise_rad_s:     # the profile's IMU / AHRS noise
                x[3:6] += self._att_rng.normal(0.0, sp.attitude_noise_rad, 3)
                x[9:12] += self._att_rng.normal(0.0, sp.rate_noise_rad_s, 3)
            return mavlink2.MAVLink_attitude_message(ms, float(x[3]), float(x[4]),
                                                     wrap_pi(x[5]), float(x[9]), float(x[10]),
                                                     float(x[11]))
        v = earth_velocity(x)
        if self._fixes is not None:       # the profile's DVL-like fixes (held between them)
            if name == "LOCAL_POSITION_NED" and not self._fixes.valid:
                return None               # a silent dropout
            assert self._fixes.pos is not None and self._fixes.vel is not None
            x[0:2] = self._fixes.pos
            v = self._fixes.vel.copy()
        if sp.depth_noise_m:
            x[2] += self._depth_noise()
        # the height comes from the pressure sensor: it reads the surface above it
        z = float(x[2])
        if z < self.cfg.surface_z:
            z, v[2] = self.cfg.surface_z, 0.0
        if name == "LOCAL_POSITION_NED":
            if not self.sub.position_ok:
                return None           # no EKF origin yet (ArduSub SITL: ~40 s after boot)
            return mavlink2.MAVLink_local_position_ned_message(
                ms, float(x[0]), float(x[1]), z, float(v[0]), float(v[1]), float(v[2]))
        depth = depth_m(x[2], self.cfg.surface_z)
        if name == "GLOBAL_POSITION_INT":
            if not self.sub.position_ok:
                # ArduSub 4.7 SITL before the origin: no location (0, 0, 0), no velocity;
                # relative_alt from the depth sensor
                return mavlink2.MAVLink_global_position_int_message(
                    ms, 0, 0, 0, int(round(-z * 1000.0)), 0, 0, 0, heading_cdeg(x[5]))
            lat, lon = lat_lon(self.cfg.origin, float(x[0]), float(x[1]))
            alt_mm = int(round((self.cfg.origin.alt_m - z) * 1000.0))
            return mavlink2.MAVLink_global_position_int_message(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), alt_mm,
                int(round(-z * 1000.0)), _i16(v[0] * 100), _i16(v[1] * 100),
                _i16(v[2] * 100), heading_cdeg(x[5]))
        if name == "SCALED_PRESSURE2":
            p = pressure_pa(depth, self.cfg.density, self.cfg.gravity, self.cfg.atmosphere_pa)
            sp = self.cfg.noise[4]
            if sp:
                p += float(self._rng.normal(0.0, sp))
            return mavlink2.MAVLink_scaled_pressure2_message(
                ms, p / 100.0, 0.0, int(round(self.cfg.water_temperature_c * 100)), 0)
        if name == "VFR_HUD":
            return mavlink2.MAVLink_vfr_hud_message(
                float(math.hypot(v[0], v[1])), float(math.hypot(v[0], v[1])),
                heading_cdeg(x[5]) // 100, self.sub.throttle_percent(),
                self.cfg.origin.alt_m - z, -float(v[2]))
        return None

    def _battery_fields(self) -> tuple[int, int, int]:
        """(voltage mV, current cA, remaining %) of the pack now, as SYS_STATUS and BATTERY_STATUS
        carry them."""
        b = self.battery
        mv = int(min(max(round(b.voltage * 1000.0), 1), _UINT16_MAX - 1))
        ca = int(min(max(round(b.current * 100.0), 0), 32767))
        return mv, ca, int(round(b.charge * 100.0))

    # -- other outgoing messages --------------------------------------------------------------------
    def _broadcast(self, msg: Any) -> None:
        for link in self.server.links:
            link.send(msg)

    def _send_texts(self) -> None:
        while self.sub.texts:
            sev, text = self.sub.texts.pop(0)
            self._broadcast(mavlink2.MAVLink_statustext_message(sev, text.encode()[:50]))

    def _greet(self, peer: Peer) -> None:
        """A new client gets a HEARTBEAT at once (lockstep may stand still for a while)."""
        with self._lock:
            base, custom, status = self.sub.heartbeat()
            peer.send(mavlink2.MAVLink_heartbeat_message(12, 3, base, custom, status, 3))
            peer.flush()

    def _param_value(self, name: str) -> Any:
        spec = self.params.specs[name]
        wire = self.params.wire(name)
        return mavlink2.MAVLink_param_value_message(
            wire.encode(), float(self.params.get(name)), spec.mav_type, len(self.params),
            self.params.index(name))

    def _send_param_queues(self) -> None:
        k = self.cfg.net.params_per_step
        for p in self.server.peers():
            for _ in range(min(k, len(p.param_queue))):
                p.send(self._param_value(self.params.order[p.param_queue.popleft()]))

    def _home_position(self) -> Any:
        assert self.home is not None
        n, e, d = (float(v) for v in self.home)
        lat, lon = lat_lon(self.cfg.origin, n, e)
        nan = float("nan")
        return mavlink2.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((self.cfg.origin.alt_m - d) * 1000.0)), n, e, d, [nan] * 4, 0.0, 0.0, 0.0,
            int(self.boot_time * 1e6))


_UINT16_MAX = 0xFFFF   # MAVLink's "no value" of a uint16 field (a cell that does not exist)
_INT16_MAX = 0x7FFF    # BATTERY_STATUS.temperature: unknown


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(float(v)))))

