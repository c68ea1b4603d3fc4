"""The vehicle session: the link and everything the companion learns over it.

One :class:`VehicleSession` per service. It opens (and re-opens) the link, asks for the stream
rates and checks that they arrive, feeds every message to its owner (the telemetry gates and the
Kalman filter, the arming watch, the output and stick watch, the safe-mode request), remembers the
vehicle's STATUSTEXTs (so a disarm can be explained), watches the parameters the flight depends
on, and runs preflight: the vehicle's parameters read and checked, SERVO functions left in
passthrough by a crash given back. It decides nothing about thrust: that is the supervisor's.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Callable

from companion.estimation.crosscheck import PositionCrossCheck
from companion.estimation.gates import TelemetryGates
from companion.estimation.kalman import KalmanEstimator, TickBatch
from companion.estimation.vclock import unwrap_us
from companion.model import Vehicle
from companion.safety.causes import Cause
from companion.safety.handback import SafeModeRequest, handback_safe
from companion.safety.identity import VehicleIdentityWatch
from companion.safety.takeover import TakeoverWatch
from companion.safety.topside import TopsideWatch
from companion.service.settings import CompanionConfig
from companion.vehicle.ardusub import SCRIPT_PARAMS, is_passthrough, mode_name, passthrough_motor
from companion.vehicle.armed import ArmedWatch
from companion.vehicle.battery import (BatteryJudge, battery_status_volts, load_battery_monitor,
                                       sys_status_volts)
from companion.vehicle.link import Link
from companion.vehicle.mission_download import MissionWatch
from companion.vehicle.preflight import (DEPTH_PARAMS, FAILSAFE_PARAMS, GCS_SYSID_NAMES, GUARD_PARAMS,
                                         PARAMS_TO_READ, PreflightError,
                                         PreflightIncomplete, VehicleSetup, check_vehicle,
                                         failsafe_conflict)

__all__ = ["VehicleSession", "disarm_cause", "WATCHED_PARAMS"]

log = logging.getLogger("companion.service")

#: parameters the flight depends on: an unsolicited change is read back and judged
WATCHED_PARAMS = frozenset([f"SERVO{s}_FUNCTION" for s in range(1, 9)]
                           + [f"MOT_{m}_DIRECTION" for m in range(1, 9)])

#: what ArduSub says before it disarms or changes mode by itself (ArduSub/failsafe.cpp), as the
#: pilot would name it
_FAILSAFE_TEXTS = (("lost manual control", "pilot input failsafe"),
                   ("heartbeat lost", "GCS failsafe"),
                   ("leak", "leak failsafe"),
                   ("ekf", "EKF failsafe"),
                   ("battery", "battery failsafe"),
                   ("internal error", "internal error"),
                   ("crash", "crash check"))
_TEXT_WINDOW = 3.0   # s: a statustext this recent explains a disarm
PRESSURE_HZ = 10.0   #: SCALED_PRESSURE2 rate asked for


def disarm_cause(texts: list[tuple[float, int, str]], now: float) -> str:
    """Who disarmed the vehicle, from the STATUSTEXTs it sent in the last few seconds.

    ``texts``: (time, severity, text). "vehicle disarmed by ArduSub: pilot input failsafe
    ("Lost manual control")" when a failsafe text explains it, else a plain "vehicle disarmed".
    """
    for t, _sev, text in reversed(texts):
        if now - t > _TEXT_WINDOW:
            break
        low = text.lower()
        for key, name in _FAILSAFE_TEXTS:
            if key in low:
                return f'vehicle disarmed by ArduSub: {name} ("{text}")'
    return "vehicle disarmed (by the pilot, or by ArduSub without saying why)"


class VehicleSession:
    """The link to ArduSub and what arrives on it (see the module docstring)."""

    def __init__(self, cfg: CompanionConfig, vehicle: Vehicle, *, clock: Callable[[], float]) -> None:
        self.cfg = cfg
        self.clock = clock
        self.link = Link(cfg.connect, source_system=cfg.source_system,
                         source_component=cfg.source_component, target_system=cfg.target_system,
                         target_component=cfg.target_component, clock=clock,
                         signing_key=cfg.signing_key)
        self.gates = TelemetryGates()
        #: the tick reads the socket itself (the service); False: only what was read before it
        #: (a lockstep harness reads after every simulated step: Link.poll's ``read``)
        self.read_in_tick = True
        # the Kalman filter behind the gates (estimator.filter: kalman), companion.estimation.kalman
        self.kalman: KalmanEstimator | None = (KalmanEstimator(vehicle, cfg.kalman)
                                               if cfg.state_filter == "kalman" else None)
        self.kalman_batch = TickBatch()    # the samples of this tick the filter fuses
        self.armed_watch = ArmedWatch()
        self.topside = TopsideWatch(cfg.source_system, cfg.source_component,
                                    required=cfg.topside == "required")
        # what reaches the thrusters, checked against what was sent (companion.safety.takeover):
        # outputs in SERVO_OUTPUT_RAW, every override (ours, another GCS's, the joystick's) in RC_CHANNELS
        self.takeover = TakeoverWatch(telemetry_hz=max(cfg.servo_hz, 1.0), latency=cfg.output_latency)
        self.safe_mode = SafeModeRequest(self.link, cfg.release_mode)
        # one vehicle on the link (companion.safety.identity), judged at the fastest heartbeat
        # rate the service asks for
        self.identity = VehicleIdentityWatch()
        self.identity.heartbeat_hz = max(cfg.rate_hz, 1.0)
        # the position against the pressure sensor and its own velocity (companion.estimation.crosscheck)
        self.crosscheck = PositionCrossCheck(velocity_check=cfg.velocity_check)
        # the pack voltage the thrust bounds follow (companion.vehicle.battery; the flight applies it)
        self.battery = BatteryJudge(load_battery_monitor(cfg.vehicle))
        self.setup: VehicleSetup | None = None
        # the mission uploaded to the vehicle (mission.trajectory: autopilot), downloaded and watched
        self.mission: MissionWatch | None = (MissionWatch(self.link) if cfg.trajectory == "autopilot"
                                             else None)
        self.active = False                # the supervisor is ACTIVE (set by the service each tick)
        self.param_fault: Cause | None = None   # a vehicle parameter changed under the companion
        self.params_announced = 0          # unsolicited PARAM_VALUEs of a preflight parameter (set by a GCS)
        self.reconnects = 0
        self.disarm_reason: str | None = None   # why the vehicle last disarmed, when it says
        self.handle: Callable[[Any, float], None] = self._handle   # replaceable (tests wire it)
        self._texts: list[tuple[float, int, str]] = []   # recent STATUSTEXT (time, severity, text)
        self._was_armed = False
        self._last_open_try = -math.inf
        self._intervals_requested = False
        self._rates_checked = -math.inf
        self._rates_low_since: float | None = None
        self._rates_low_episodes = 0
        self._rates_requested = -math.inf
        self._fast_heartbeat = False
        self._pressure2_seen = False       # SCALED_PRESSURE2 (the Bar30) is preferred when present
        self.link.on_unsolicited = self._on_unsolicited_param
        self.link.on_param = self._on_param_answer
        # the vehicle's clock from TIMESYNC: telemetry ages by the vehicle's own time stamps
        self.link.on_timesync = lambda now, vehicle_s, rtt: self.gates.on_timesync(
            now, int(vehicle_s * 1e9), rtt)

    # -- status from the heartbeat ----------------------------------------------------------
    @property
    def armed(self) -> bool:
        """Armed by the heartbeat and no disarm heard since (:mod:`companion.vehicle.armed`)."""
        return self.armed_watch.armed

    @property
    def vehicle_mode(self) -> int | None:
        return self.link.vehicle_mode

    def link_alive(self, now: float) -> bool:
        """The link is open and the vehicle's heartbeat younger than ``link.heartbeat_timeout``,
        engaged or not: a disarm is heard at once from its STATUSTEXT (companion.vehicle.armed) and
        a dead link from stale telemetry (a shorter limit while engaged released about once a
        minute on a 10 % lossy link)."""
        return self.link.is_open and self.link.heartbeat_age(now) < self.cfg.heartbeat_timeout

    # -- the link ---------------------------------------------------------------------------
    def ensure_link(self, now: float) -> bool:
        """Open the link if it is closed (at most every ``reconnect_period``); True when a new
        link was opened this call (everything learned on the old one is forgotten)."""
        if self.link.is_open or now - self._last_open_try < self.cfg.reconnect_period:
            return False
        self._last_open_try = now
        try:
            self.link.open()
        except Exception as exc:  # LinkError or socket errors: retry later
            log.warning("link: %s (retrying every %.1f s)", exc, self.cfg.reconnect_period)
            return False
        self.reconnects += 1
        self.forget()
        return True

    def forget(self) -> None:
        """A new link (or a lost one): nothing learned on the old one holds."""
        self.gates.reset()
        if self.kalman is not None:
            self.kalman.reset()
        self.armed_watch.reset()
        self.identity.reset()
        self.crosscheck.reset()
        self.battery.forget()
        self._intervals_requested = False
        self._rates_checked = -math.inf
        self._rates_low_since = None
        self._rates_low_episodes = 0       # WARNING for the first on a link, INFO after
        self._fast_heartbeat = False
        self.setup = None
        self.link.params.clear()
        if self.mission is not None:
            self.mission.forget()

    def keep_rates(self, now: float) -> None:
        """Ask for the stream rates on a live link, then check that they arrive."""
        if not self.link_alive(now):
            return
        if not self._intervals_requested:
            self._request_rates()
        else:
            self._check_rates(now)
        if self.mission is not None:          # paced: at most one request a tick
            self.mission.engaged = self.active
            self.mission.step(now)

    def _request_rates(self) -> None:
        self.link.set_message_interval("ATTITUDE", self.cfg.attitude_hz)
        self.link.set_message_interval("LOCAL_POSITION_NED", self.cfg.position_hz)
        if self.cfg.servo_hz > 0:
            self.link.set_message_interval("SERVO_OUTPUT_RAW", self.cfg.servo_hz)
        # the pressure sensor, to check the depth against (companion.estimation.crosscheck)
        self.link.set_message_interval("SCALED_PRESSURE2", PRESSURE_HZ)
        # the pilot's sticks (MANUAL_CONTROL becomes overrides of channels 1-6) at the loop rate,
        # so that a deflection is seen within one control period
        self.link.set_message_interval("RC_CHANNELS", self.cfg.rate_hz)
        # the pack voltage (SYS_STATUS streams by default; BATTERY_STATUS is in EXTRA3)
        if self.battery.cfg.request_hz > 0:
            self.link.set_message_interval("BATTERY_STATUS", self.battery.cfg.request_hz)
        self._intervals_requested = True
        self._rates_requested = self.clock()

    def heartbeat_rate(self, fast: bool) -> None:
        """The vehicle's HEARTBEAT at the loop rate while the companion flies or releases (its
        mode is then known within a tick: a pilot's mode change, and the mode the motors come
        back in), at ArduSub's 1 Hz otherwise. Asked once per change."""
        if fast == self._fast_heartbeat or not self.link.is_open:
            return
        self._fast_heartbeat = fast
        self.link.set_message_interval("HEARTBEAT", self.cfg.rate_hz if fast else 1.0)

    def rates_ok(self, now: float) -> bool:
        """Telemetry arrives at >= 80 % of the requested rates (position only once it exists)."""
        att = self.gates.att.rate(now) >= 0.8 * self.cfg.attitude_hz
        pos = (not self.gates.has_position
               or self.gates.pos.rate(now) >= 0.8 * self.cfg.position_hz)
        return att and pos

    def _check_rates(self, now: float) -> None:
        """A lost SET_MESSAGE_INTERVAL, or a GCS (QGroundControl, MAVProxy) that set its own
        stream rates, leaves a source slower than requested: ask again, twice a second, and say
        so once per episode (at WARNING), not at every request."""
        if now - self._rates_checked < 0.5 or now - self._rates_requested < 1.5:
            return      # the 1 s rate window must first fill at the rates last asked for
        self._rates_checked = now
        if self.rates_ok(now):
            if self._rates_low_since is not None:
                log.info("telemetry back at the requested rates after %.1f s", now - self._rates_low_since)
                self._rates_low_since = None
            return
        if self._rates_low_since is None:
            self._rates_low_since = now
            self._rates_low_episodes += 1
            log.log(logging.WARNING if self._rates_low_episodes == 1 else logging.INFO,"telemetry below the requested rates (ATTITUDE %.0f of %.0f Hz, LOCAL_POSITION_NED "
                        "%.0f of %.0f Hz; another GCS may have changed the stream rates): requesting them "
                        "again", self.gates.att.rate(now), self.cfg.attitude_hz,
                        self.gates.pos.rate(now), self.cfg.position_hz)
        self._request_rates()

    # -- messages ---------------------------------------------------------------------------
    def poll(self, now: float, *, between: float | None = None) -> None:
        """Handle the target's messages waiting now, at ``now``. ``between`` (s, just before a
        tick: :meth:`~companion.service.companion.Companion.between_ticks`): only the frames
        the loop's sleep already read, decoded and judged one by one within that budget (the
        rest wait for the tick's poll), with no minimum of frames, and a failed read left for
        the tick's poll to close the link (as it did before frames were handled early)."""
        if between is not None:       # each message judged as decoded, all within the budget
            self.link.poll(between, read=False, min_frames=0, close=False,
                           handle=lambda msg: self.handle(msg, now))
            return
        for msg in self.link.poll(read=self.read_in_tick):
            self.handle(msg, now)

    def _report_time(self, vehicle_s: float) -> float | None:
        """When the vehicle measured an output report, on the companion's clock (None: no
        offset yet or no ATTITUDE stamp to unwrap against). The output check clamps it to the
        arrival, so a forged stamp can only make a report count as older."""
        if not math.isfinite(vehicle_s) or self.gates.att.last_boot_ms < 0:
            return None
        at = self.gates.clock.to_local(vehicle_s)
        return at if math.isfinite(at) else None

    def _handle(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        from_autopilot = msg.get_srcComponent() == self.cfg.target_component
        if from_autopilot:
            self.identity.on_frame(now, msg.get_seq())
            if t == "HEARTBEAT":
                self.identity.on_heartbeat(now, msg.base_mode, msg.custom_mode)
        if t == "ATTITUDE":
            vals = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if self.gates.on_attitude(now, int(msg.time_boot_ms), *vals) and self.kalman is not None:
                self.kalman_batch.attitude(self.gates.clock.to_local(msg.time_boot_ms / 1e3), vals)
        elif t == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if self.gates.on_position(now, int(msg.time_boot_ms), *vals):
                t_fix = msg.time_boot_ms / 1e3
                self.crosscheck.on_position(now, t_fix, msg.x, msg.y, msg.z, msg.vx, msg.vy)
                if self.kalman is not None:     # its depth from the pressure sensor (crosscheck doc)
                    vals = (msg.x, msg.y, self.crosscheck.depth_for_fix(t_fix, msg.z, msg.vz),
                            msg.vx, msg.vy, msg.vz)
                    self.kalman_batch.position(self.gates.clock.to_local(t_fix), vals)
        elif t == "SCALED_PRESSURE2" or (t == "SCALED_PRESSURE" and not self._pressure2_seen):
            self._pressure2_seen = self._pressure2_seen or t == "SCALED_PRESSURE2"
            self.crosscheck.on_pressure(now, msg.press_abs, msg.time_boot_ms / 1e3)
        elif t == "SERVO_OUTPUT_RAW":
            at = self._report_time(unwrap_us(int(msg.time_usec), self.gates.att.last_boot_ms / 1e3))
            self.takeover.on_servo_output(now, [int(getattr(msg, f"servo{i}_raw", 0) or 0)
                                                for i in range(1, 17)], at)
        elif t == "RC_CHANNELS":
            self.takeover.on_rc_channels(now, [int(getattr(msg, f"chan{i}_raw", 0) or 0)
                                               for i in range(1, 19)],
                                         self._report_time(int(msg.time_boot_ms) / 1e3))
        elif t == "HEARTBEAT" and from_autopilot:
            self.armed_watch.on_heartbeat(now, msg.base_mode)
        elif t == "BATTERY_STATUS" and from_autopilot:
            if getattr(msg, "id", None) == 0:      # battery 0: the pack SYS_STATUS reports too
                self.battery.sample(now, battery_status_volts(msg), t)
        elif t == "SYS_STATUS" and from_autopilot:
            self.battery.sample(now, sys_status_volts(msg), t)
        elif t == "COMMAND_ACK":
            self.safe_mode.on_message(msg)
        elif self.mission is not None and (t.startswith("MISSION_") or t in ("GPS_GLOBAL_ORIGIN",
                                                                               "HOME_POSITION")):
            self.mission.on_message(msg, now)
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            text = "".join(ch if ch.isprintable() else "?" for ch in text.rstrip("\x00"))[:50]
            sev = int(msg.severity)
            self._texts = [e for e in self._texts if now - e[0] <= _TEXT_WINDOW][-15:]
            self._texts.append((now, sev, text))
            self.armed_watch.on_text(now, text)
            log.log(logging.WARNING if sev <= 4 else logging.INFO, "vehicle says: %s", text)

    def _on_unsolicited_param(self, now: float, name: str, value: float) -> None:
        """A PARAM_VALUE nobody here asked for (ArduPilot sends one to every link when anyone sets
        a parameter; or a forgery): never adopted, but a parameter the companion depends on is
        read back at once, and the answer decides (:meth:`_on_param_answer`)."""
        if name in PARAMS_TO_READ or name in GCS_SYSID_NAMES:   # a held refusal retries on it
            self.params_announced += 1
        if name in WATCHED_PARAMS:
            log.warning("vehicle announced %s = %g (not asked for): reading it back", name, value)
            self.link.request_param(name)

    def _on_param_answer(self, now: float, name: str, value: float) -> None:
        """A PARAM_VALUE the link adopted as an answer to our own request (``Link.on_param``):
        check the parameters that the flight depends on against what preflight found and engage
        set."""
        if name not in WATCHED_PARAMS:
            return
        if name.startswith("SERVO"):
            self.takeover.on_servo_function(now, int(name[5:-9]), int(round(value)))
        elif self.setup is not None and self.active:
            motor = int(name[4:-10])
            if int(value) != self.setup.motor_directions[motor - 1]:
                self.param_fault = Cause.PARAM_CHANGED
                log.warning("%s is now %g, was %d at preflight: the allocation no longer matches the "
                            "vehicle", name, value, self.setup.motor_directions[motor - 1])

    def watch_arming(self, now: float) -> None:
        """Say why the vehicle disarmed (a failsafe of ArduSub's, or the pilot)."""
        armed = self.armed
        if self._was_armed and not armed:
            self.disarm_reason = disarm_cause(self._texts, now)
            log.warning("%s", self.disarm_reason)
        elif armed and not self._was_armed:
            self.disarm_reason = None
            log.info("vehicle armed")
        self._was_armed = armed

    # -- preflight ---------------------------------------------------------------------------
    def preflight(self) -> VehicleSetup:
        """Read and check the vehicle's parameters and give back SERVO functions that a crash
        left in passthrough (blocking, outside ACTIVE only). Sets and returns :attr:`setup`."""
        extra = [f"SERVO{s}_FUNCTION" for s in range(9, 17)] + list(GUARD_PARAMS) + list(SCRIPT_PARAMS)
        got = self.link.read_params(list(PARAMS_TO_READ), timeout=3.0, any_of=GCS_SYSID_NAMES,
                                    on_message=lambda m: self.handle(m, self.clock()))
        got.update(self.link.read_params(extra, timeout=0.6, retries=1))   # best effort
        missing = [n for n in PARAMS_TO_READ if n not in got]
        if missing:
            raise PreflightIncomplete(f"preflight: the vehicle did not answer for parameter {missing[0]}")
        try:
            setup = check_vehicle(got, source_system=self.cfg.source_system, output=self.cfg.output,
                                  max_override_timeout=self.cfg.max_override_time,
                                  source_component=self.cfg.source_component, engage_mode=self.cfg.engage_mode)
        except PreflightIncomplete:
            raise
        except PreflightError as exc:
            left = [s for s in range(1, 9) if is_passthrough(int(got.get(f"SERVO{s}_FUNCTION", 0)))]
            if not left:
                raise
            # Never exit with the outputs in passthrough: hold here (ArduSub drops the outputs to
            # 0 us after RC_OVERRIDE_TIME) and read everything again, so that one wrong answer
            # cannot end the service; restore-vehicle can hand them back meanwhile.
            for n in list(PARAMS_TO_READ) + list(GCS_SYSID_NAMES):
                self.link.params.pop(n, None)
            raise PreflightIncomplete(f"{exc} (SERVO outputs {left} are in passthrough: not exiting, "
                                      f"reading the parameters again)") from None
        got.update(self.link.read_params(list(FAILSAFE_PARAMS) + list(DEPTH_PARAMS), timeout=0.6,
                                         retries=1))   # best effort
        spec_grav = got.get("BARO_SPEC_GRAV")
        if spec_grav is not None and 0.9 <= spec_grav <= 1.1:
            self.crosscheck.density = 1000.0 * float(spec_grav)
        fs_gcs = got.get("FS_GCS_TIMEOUT")
        if fs_gcs is not None and 0.5 <= fs_gcs <= 120.0:
            self.topside.timeout = float(fs_gcs)
        conflict = failsafe_conflict(got)
        if conflict and conflict not in setup.warnings:
            setup = dataclasses.replace(setup, warnings=setup.warnings + (conflict,))
        for w in setup.warnings:
            log.warning("preflight: %s", w)
        if self.cfg.output == "passthrough":
            for sv in range(9, 17):
                fn = got.get(f"SERVO{sv}_FUNCTION")
                if fn is not None and is_passthrough(int(fn)):
                    log.info("preflight: SERVO%d_FUNCTION = %d (RCIN%d): that output will follow "
                             "thruster %d's PWM while engaged", sv, int(fn), passthrough_motor(int(fn)) + 8,
                             passthrough_motor(int(fn)))
        needs_restore = {f"SERVO{s}_FUNCTION": float(fn) for s, fn in setup.original_functions.items()
                         if got.get(f"SERVO{s}_FUNCTION") != float(fn)}
        if needs_restore and not handback_safe(self.link.vehicle_armed, self.vehicle_mode,
                                               self.cfg.release_mode):
            # left in passthrough (a crash) while armed in a mode that flies by itself: the motors
            # go back only once the vehicle is in MANUAL or disarmed; until then they get nothing
            # from us and ArduSub drops them to 0 us after RC_OVERRIDE_TIME
            self.safe_mode.step(self.clock(), self.link.vehicle_armed, self.vehicle_mode)
            raise PreflightIncomplete(
                f"preflight: SERVO functions were left in passthrough and the vehicle is armed in "
                f"{mode_name(self.vehicle_mode or 0)}: asking for {mode_name(self.cfg.release_mode)} "
                f"before ArduSub gets its motors back")
        if needs_restore:
            log.warning("preflight: restoring SERVO functions left in passthrough: %s", needs_restore)
            if not self.link.write_params(needs_restore, timeout=self.cfg.param_timeout * 2):
                raise PreflightIncomplete("preflight: the SERVO functions left in passthrough "
                                          "were not confirmed restored")
        self.setup = setup
        return setup
