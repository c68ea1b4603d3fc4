"""The companion: one tick of MAVLink in -> state -> supervisor -> NMPC (+ L1) -> PWM -> MAVLink out.

:class:`Companion` owns the stateful pieces (link, state estimator, supervisor, output,
controller) and wires them with plain function calls; :meth:`Companion.tick` is what the
fixed-rate loop calls, and what lockstep tests call directly with their own clock.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from companion.allocation import Allocator, thrusts_to_pwm
from companion.armed import ArmedWatch
from companion.build import ControllerBuild
from companion.console import StatusLine
from companion.handback import SafeModeRequest, handback_safe
from companion.mission_check import MissionPlan, plan_mission
from companion.control import (ControlResult, ControllerConfig, TrackingController,
                               load_controller_config)
from companion.config import ConfigError
from companion.link import Link
from companion.model import load_vehicle
from companion.mixer import ChannelMapper
from companion.output import NEUTRAL8, MixerOutput, PassthroughOutput
from companion.release import Release
from companion.preflight import (GCS_SYSID_NAMES, PARAMS_TO_READ, RCIN_FUNCTION_BASE, PreflightError,
                                 PreflightIncomplete, VehicleSetup, check_vehicle)
from companion.settings import CompanionConfig, build_reference, mode_name
from companion.estimator import KalmanEstimator, TickBatch, command_delay, delay_estimate
from companion.state import StateEstimator, StateLimits
from companion.supervisor import Inputs, Mode, Supervisor
from companion.thrusters import load_thrusters
from companion.thruster_health import ThrusterHealth, replan_allocator
from companion.topside import TopsideWatch
from companion.vclock import unwrap_us
from companion.verify import NOT_REPORTED, PILOT, OutputMonitor

__all__ = ["Companion", "TickReport", "disarm_cause"]

#: parameters the flight depends on: an unsolicited change is read back and judged
_WATCHED_PARAMS = frozenset([f"SERVO{s}_FUNCTION" for s in range(1, 9)]
                            + [f"MOT_{m}_DIRECTION" for m in range(1, 9)])

log = logging.getLogger(__name__)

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


@dataclass
class TickReport:
    now: float
    mode: Mode
    pwm: np.ndarray | None = None          # eight motor PWMs sent this tick (None: nothing sent)
    result: ControlResult | None = None
    x: np.ndarray | None = None
    x_ref: np.ndarray | None = None        # the reference at the time x is for (now + lookahead_s)
    p_ref_now: np.ndarray | None = None    # the reference position at the tick's own time
    lookahead_s: float = 0.0               # delay compensation: x and x_ref are this far ahead
    tick_ms: float = 0.0
    latency_ms: float | None = None        # telemetry read (tick start) -> override handed to the socket
    rtt_ms: float | None = None            # link round trip (TIMESYNC, median of the last few)
    telemetry_age_ms: float | None = None  # age of the older source, by the vehicle's clock


class MissionRefused(RuntimeError):
    """The mission does not fit the water, the limits or the thrusters from this pose."""


@dataclass
class Counters:
    ticks: int = 0
    solver_failures: int = 0
    nonfinite: int = 0
    reconnects: int = 0
    tick_errors: int = 0
    releases: dict[str, int] = field(default_factory=dict)


def at_rate(ctrl: ControllerConfig, period: float) -> ControllerConfig:
    """The controller preset run at the companion's tick ``period`` (L1 at the tick).

    The NMPC interval ``nmpc.dt`` must be a whole number of ticks.
    """
    every = round(ctrl.nmpc.dt / period)
    if every < 1 or abs(every * period - ctrl.nmpc.dt) > 1e-9:
        raise ConfigError(f"{ctrl.source}: {ctrl.preset}.nmpc.dt = {ctrl.nmpc.dt:g} s must be a whole "
                          f"multiple of the companion loop period {period:g} s (loop.rate_hz)")
    return dataclasses.replace(ctrl, control_dt=period, nmpc_every=every)


class Companion:
    """The vehicle-side autopilot service."""

    def __init__(self, cfg: CompanionConfig, *, engage_now: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 telemetry: Any = None) -> None:
        self.cfg = cfg
        self.clock = clock
        self.engage_now = engage_now
        self.telemetry = telemetry
        self.vehicle = load_vehicle(cfg.vehicle)
        self.thrusters = load_thrusters(cfg.vehicle)
        self.controller_cfg = at_rate(load_controller_config(cfg.controller_file, cfg.controller_preset),
                                      cfg.period)
        self.link = Link(cfg.connect, source_system=cfg.source_system,
                         source_component=cfg.source_component, target_system=cfg.target_system,
                         target_component=cfg.target_component, clock=clock,
                         signing_key=cfg.signing_key)
        self.estimator = StateEstimator()
        self.supervisor = Supervisor()
        self.counters = Counters()
        self.setup: VehicleSetup | None = None
        self.output: PassthroughOutput | MixerOutput | None = None
        self.allocator: Allocator | None = None
        self.controller: TrackingController | None = None
        self.stop_requested = False
        self._last_open_try = -math.inf
        self._intervals_requested = False
        self._engage_latched = False       # --engage-now: one request per run
        self._engage_used = False
        self._engaged_mode: int | None = None
        self._t0 = 0.0
        self._origin = np.zeros(3)
        self._controller_ok = True
        self.reference: Any = None
        self._failed_solves = 0
        self._mission_started = False
        self._reboots_at_engage = 0
        self.safe_mode = SafeModeRequest(self.link, cfg.release_mode)
        self.release = Release(self.link, self.safe_mode, release_mode=cfg.release_mode,
                               engage_mode=cfg.engage_mode,
                               timeout=3 * cfg.param_timeout + cfg.neutral_ticks * cfg.period + 1.5)
        self._plan: MissionPlan | None = None
        self._plan_at = -math.inf
        self._rates_checked = -math.inf
        self._rates_low_since: float | None = None
        self._rates_low_episodes = 0
        self._rates_requested = -math.inf
        self._waiting_for, self._waiting_since, self._waiting_warned = "", 0.0, False
        self.blocking_work = False   # set by a tick that did blocking setup (preflight)
        self.build = ControllerBuild(self._make_controller)
        self._build_error_said = False
        self._was_armed = False
        self.disarm_reason: str | None = None   # why the vehicle last disarmed, when it says
        self._texts: list[tuple[float, int, str]] = []   # recent STATUSTEXT (time, severity, text)
        self.armed_watch = ArmedWatch()
        self._disarms_at_engage = 0
        self.topside = TopsideWatch(cfg.source_system, cfg.source_component,
                                    required=cfg.topside == "required")
        self._last_tick_at: float | None = None
        self._blocked_last_tick = False
        self._stalled = ""                 # why the last tick judged the companion stalled
        # what reaches the thrusters, checked against what was sent (companion.verify): outputs
        # in SERVO_OUTPUT_RAW, every override (ours, another GCS's, the joystick's) in RC_CHANNELS
        self.monitor = OutputMonitor(telemetry_hz=max(cfg.servo_hz, 1.0), latency=cfg.output_latency)
        self._monitor_sent = 0
        self._unreported_since: float | None = None
        self._param_fault = ""            # a vehicle parameter changed under the companion
        self._latency_said: float | None = None
        # the Kalman filter behind the gates (estimator.filter: kalman) and the look-ahead over the
        # telemetry -> actuation delay (estimator.compensate_delay), companion.estimator
        self.kf: KalmanEstimator | None = (KalmanEstimator(self.vehicle, cfg.kalman)
                                           if cfg.state_filter == "kalman" else None)
        self.kf_batch = TickBatch()        # the samples of this tick the filter fuses
        self._lookahead = 0.0              # s the state (and the reference) are taken ahead of now
        self._applied: np.ndarray | None = None   # the wrench delivered this tick (None: not ours)
        # a dead thruster, seen in the L1's estimate (companion.thruster_health); built at preflight
        self.health: ThrusterHealth | None = None
        self.link.on_unsolicited = self._on_unsolicited_param
        self.link.on_param = self._on_param_answer
        # the vehicle's clock from TIMESYNC: telemetry ages by the vehicle's own time stamps
        self.link.on_timesync = lambda now, vehicle_s, rtt: self.estimator.on_timesync(
            now, int(vehicle_s * 1e9), rtt)

    # -- the controller ---------------------------------------------------------------------
    def _make_controller(self) -> TrackingController:
        Allocator(self.thrusters)    # its compiled bounded solve, into the cache before any link opens
        if self.kf is not None:      # the filter's compiled model, likewise
            self.kf.compile()
        # the reference is placed at engage time; this one only sizes the controller
        return TrackingController(self.vehicle, self.controller_cfg,
                                  build_reference(self.cfg, np.zeros(3)), use_l1=self.cfg.use_l1,
                                  thrusters=self.thrusters)

    def prepare(self, status: StatusLine | None = None) -> None:
        """Build the controller now (compile its code on a first run, else load it from the
        cache), before any link is opened: a vehicle must never wait on a compile."""
        t = time.monotonic()
        self.controller = self.build.run(status)
        log.info("controller ready (%s%s) in %.1f s", self.controller_cfg.preset,
                 " + L1" if self.cfg.use_l1 else "", time.monotonic() - t)

    def _controller_ready(self) -> bool:
        """Adopt a background build once it is done; a failed build is a refusal to engage."""
        if self.controller is not None:
            return True
        if self.build.ready:
            self.controller = self.build.result
            log.info("controller ready after %.1f s of building", self.build.seconds)
            return True
        if self.build.failed and not self._build_error_said:
            self._build_error_said = True
            log.error("the controller could not be built: %s", self.build.error)
        return False

    # -- vehicle status from the heartbeat --------------------------------------------------
    @property
    def armed(self) -> bool:
        """Armed by the heartbeat and no disarm heard since (:mod:`companion.armed`): engage and
        release judge by this. Handing the motors back judges by the heartbeat alone
        (:attr:`Link.vehicle_armed`): a forged "Disarming motors" must not make it look safe."""
        return self.armed_watch.armed

    @property
    def vehicle_mode(self) -> int | None:
        return self.link.vehicle_mode

    # -- link management --------------------------------------------------------------------
    def _ensure_link(self, now: float) -> None:
        if self.link.is_open:
            return
        if now - self._last_open_try < self.cfg.reconnect_period:
            return
        self._last_open_try = now
        try:
            self.link.open()
        except Exception as exc:  # LinkError or socket errors: retry later
            log.warning("link: %s (retrying every %.1f s)", exc, self.cfg.reconnect_period)
            return
        self.counters.reconnects += 1
        self._on_new_link()

    def _on_new_link(self) -> None:
        self.estimator.reset()
        if self.kf is not None:
            self.kf.reset()
        self.armed_watch.reset()
        self._intervals_requested = False
        self._rates_checked = -math.inf
        self._rates_low_since = None
        self._rates_low_episodes = 0       # WARNING for the first on a link, INFO after
        self.setup = None
        self.link.params.clear()
        if self.output is not None:
            self.output.forget_link()

    def _request_rates(self) -> None:
        from pymavlink import mavutil

        m = mavutil.mavlink
        self.link.set_message_interval(m.MAVLINK_MSG_ID_ATTITUDE, self.cfg.attitude_hz)
        self.link.set_message_interval(m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.position_hz)
        if self.cfg.servo_hz > 0:
            self.link.set_message_interval(m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, self.cfg.servo_hz)
        # the pilot's sticks (MANUAL_CONTROL becomes overrides of channels 1-6) at the loop rate,
        # so that a deflection is seen within one control period
        self.link.set_message_interval(m.MAVLINK_MSG_ID_RC_CHANNELS, self.cfg.rate_hz)
        self._intervals_requested = True
        self._rates_requested = self.clock()

    def rates_ok(self, now: float) -> bool:
        """Telemetry arrives at >= 80 % of the requested rates (position only once it exists)."""
        att = self.estimator.att.rate(now) >= 0.8 * self.cfg.attitude_hz
        pos = (not self.estimator.has_position
               or self.estimator.pos.rate(now) >= 0.8 * self.cfg.position_hz)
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
                        "again", self.estimator.att.rate(now), self.cfg.attitude_hz,
                        self.estimator.pos.rate(now), self.cfg.position_hz)
        self._request_rates()

    def _report_time(self, vehicle_s: float) -> float | None:
        """When the vehicle measured an output report, on the companion's clock (None: no
        offset yet or no ATTITUDE stamp to unwrap against). The output check clamps it to the
        arrival, so a forged stamp can only make a report count as older."""
        if not math.isfinite(vehicle_s) or self.estimator.att.last_boot_ms < 0:
            return None
        at = self.estimator.clock.to_local(vehicle_s)
        return at if math.isfinite(at) else None

    def _handle(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        if t == "ATTITUDE":
            vals = (msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if self.estimator.on_attitude(now, int(msg.time_boot_ms), *vals) and self.kf is not None:
                self.kf_batch.attitude(self.estimator.clock.to_local(msg.time_boot_ms / 1e3), vals)
        elif t == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if self.estimator.on_position(now, int(msg.time_boot_ms), *vals) and self.kf is not None:
                self.kf_batch.position(self.estimator.clock.to_local(msg.time_boot_ms / 1e3), vals)
        elif t == "SERVO_OUTPUT_RAW":
            at = self._report_time(unwrap_us(int(msg.time_usec), self.estimator.att.last_boot_ms / 1e3))
            self.monitor.on_servo_output(now, [int(getattr(msg, f"servo{i}_raw", 0) or 0)
                                               for i in range(1, 17)], at)
        elif t == "RC_CHANNELS":
            self.monitor.on_rc_channels(now, [int(getattr(msg, f"chan{i}_raw", 0) or 0)
                                              for i in range(1, 19)],
                                        self._report_time(int(msg.time_boot_ms) / 1e3))
        elif t == "HEARTBEAT" and msg.get_srcComponent() == self.cfg.target_component:
            self.armed_watch.on_heartbeat(now, msg.base_mode)
        elif t == "COMMAND_ACK":
            self.safe_mode.on_message(msg)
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
        if name in _WATCHED_PARAMS:
            log.warning("vehicle announced %s = %g (not asked for): reading it back", name, value)
            self.link.request_param(name)

    def _on_param_answer(self, now: float, name: str, value: float) -> None:
        """A PARAM_VALUE the link adopted as an answer to our own request (``Link.on_param``):
        check the parameters that the flight depends on against what preflight found and engage
        set."""
        if name not in _WATCHED_PARAMS:
            return
        if name.startswith("SERVO"):
            self.monitor.on_servo_function(now, int(name[5:-9]), int(round(value)))
        elif self.setup is not None and self.supervisor.mode is Mode.ACTIVE:
            motor = int(name[4:-10])
            if int(value) != self.setup.motor_directions[motor - 1]:
                self._param_fault = "vehicle parameter changed"
                log.warning("%s is now %g, was %d at preflight: the allocation no longer matches the "
                            "vehicle", name, value, self.setup.motor_directions[motor - 1])

    def _watch_arming(self, now: float) -> None:
        """Say why the vehicle disarmed (a failsafe of ArduSub's, or the pilot)."""
        armed = self.armed
        if self._was_armed and not armed:
            self.disarm_reason = disarm_cause(self._texts, now)
            log.warning("%s", self.disarm_reason)
        elif armed and not self._was_armed:
            self.disarm_reason = None
            log.info("vehicle armed")
        self._was_armed = armed

    def _poll(self, now: float) -> None:
        for msg in self.link.poll():
            self._handle(msg, now)

    # -- preflight ---------------------------------------------------------------------------
    def preflight(self) -> VehicleSetup:
        """Read and check the vehicle's parameters (blocking, outside ACTIVE only)."""
        extra = [f"SERVO{s}_FUNCTION" for s in range(9, 17)]
        got = self.link.read_params(list(PARAMS_TO_READ), timeout=3.0, any_of=GCS_SYSID_NAMES,
                                    on_message=lambda m: self._handle(m, self.clock()))
        got.update(self.link.read_params(extra, timeout=0.6, retries=1))   # best effort
        missing = [n for n in PARAMS_TO_READ if n not in got]
        if missing:
            raise PreflightIncomplete(f"preflight: the vehicle did not answer for parameter {missing[0]}")
        try:
            setup = check_vehicle(got, source_system=self.cfg.source_system, output=self.cfg.output,
                                  max_override_timeout=self.cfg.max_override_time)
        except PreflightIncomplete:
            raise
        except PreflightError as exc:
            left = [s for s in range(1, 9) if 59 <= int(got.get(f"SERVO{s}_FUNCTION", 0)) <= 66]
            if not left:
                raise
            # Never exit with the outputs in passthrough: hold here (ArduSub drops the outputs to
            # 0 us after RC_OVERRIDE_TIME) and read everything again, so that one wrong answer
            # cannot end the service; restore-vehicle can hand them back meanwhile.
            for n in list(PARAMS_TO_READ) + list(GCS_SYSID_NAMES):
                self.link.params.pop(n, None)
            raise PreflightIncomplete(f"{exc} (SERVO outputs {left} are in passthrough: not exiting, "
                                      f"reading the parameters again)") from None
        fs_gcs = self.link.read_params(["FS_GCS_TIMEOUT"], timeout=0.6, retries=1).get("FS_GCS_TIMEOUT")
        if fs_gcs is not None and 0.5 <= fs_gcs <= 120.0:
            self.topside.timeout = float(fs_gcs)
        for w in setup.warnings:
            log.warning("preflight: %s", w)
        if self.cfg.output == "passthrough":
            for sv in range(9, 17):
                fn = got.get(f"SERVO{sv}_FUNCTION")
                if fn is not None and 59 <= int(fn) <= 66:
                    log.info("preflight: SERVO%d_FUNCTION = %d (RCIN%d): that output will follow "
                                "thruster %d's PWM while engaged", sv, int(fn), int(fn) - 50, int(fn) - 58)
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
        dirs = setup.motor_directions
        self.allocator = Allocator(self.thrusters.with_directions(dirs))
        self.health = ThrusterHealth(self.allocator.B, self.cfg.period, declared=self.thrusters.failed)
        # telemetry gated against what this vehicle's thrusters can do (companion.state)
        self.estimator.limits = StateLimits.from_vehicle(self.vehicle, self.allocator.wrench_limits())
        if self.cfg.output == "passthrough":
            self.output = PassthroughOutput(self.link, setup, neutral_ticks=self.cfg.neutral_ticks,
                                            param_timeout=self.cfg.param_timeout)
        else:
            self.output = MixerOutput(self.link, ChannelMapper(self.thrusters.with_directions(dirs)),
                                      mode_timeout=self.cfg.param_timeout)
        if self.controller is None and not self.build.started:
            self.build.start()     # not prepared before the link opened: build beside the loop
        self.blocking_work = True
        # Everything built so far (CasADi functions, compiled code, config) lives as long as the
        # service: keep it out of the garbage collector's scans so that collections during
        # ACTIVE stay short.
        gc.collect()
        gc.freeze()
        log.info("preflight passed: MOT_n_DIRECTION %s, RC_OVERRIDE_TIME %.1f s, output %s",
                 list(dirs), setup.override_timeout, self.cfg.output)
        return setup

    # -- judgement ---------------------------------------------------------------------------
    def _engage_requested(self, mode: Mode, ready: bool) -> bool:
        vm = self.vehicle_mode
        if self.engage_now:
            if mode is Mode.STANDBY and not self._engage_used:
                if not self.armed:               # --engage-now asks once the vehicle is armed
                    self._engage_latched = False
                    return False
                if not ready and not self._engage_latched:
                    return False                 # ... and the companion could engage at once
                if self._engage_latched:
                    return True
                self._engage_latched = True     # absent this tick, present from the next
                return False
            active_modes = {self._engaged_mode}
        else:
            if mode is not Mode.ACTIVE:
                return vm == self.cfg.engage_mode
            active_modes = {self.cfg.engage_mode}
        if isinstance(self.output, MixerOutput):
            active_modes.add(MixerOutput.MANUAL)   # the companion itself switched to MANUAL
        return self._engage_used and mode is Mode.ACTIVE and vm in active_modes

    def _engage_requested_raw(self) -> bool:
        """The pilot is in the engage mode (or --engage-now waits): a mission check is due."""
        return self.engage_now or self.vehicle_mode == self.cfg.engage_mode

    def _mission_plan(self, now: float, x: np.ndarray) -> MissionPlan:
        """The mission placed at ``x``, checked against the water, the limits and the thrusters
        (:mod:`companion.mission_check`); re-planned at most once a second while waiting."""
        if self._plan is None or now - self._plan_at >= 1.0:
            assert self.allocator is not None
            self._plan = plan_mission(self.cfg, x, self.vehicle, self.allocator.wrench_limits())
            self._plan_at = now
            self.blocking_work = True     # tens of ms outside ACTIVE: setup, not a late tick
        return self._plan

    def _limits(self, x: np.ndarray, active: bool) -> tuple[bool, str]:
        z = x[2]
        if z > self.cfg.max_depth:
            return False, f"depth {z:.1f} m > max_depth {self.cfg.max_depth:.1f} m"
        if z < self.cfg.min_depth:
            return False, f"depth {z:.1f} m < min_depth {self.cfg.min_depth:.1f} m"
        tilt = max(abs(x[3]), abs(x[4]))
        if tilt > self.cfg.max_tilt:
            return False, f"tilt {tilt:.2f} rad > max_tilt {self.cfg.max_tilt:.2f} rad"
        if active:
            r = float(np.linalg.norm(x[:2] - self._origin[:2]))
            if r > self.cfg.max_radius:
                return False, f"{r:.1f} m from the engage point > max_radius {self.cfg.max_radius:.1f} m"
        return True, ""

    def _link_alive(self, now: float) -> bool:
        """The link is open and the vehicle's heartbeat younger than ``link.heartbeat_timeout``,
        engaged or not: a disarm is heard at once from its STATUSTEXT (companion.armed) and a dead
        link from stale telemetry (a shorter limit while engaged released about once a minute on
        a 10 % lossy link)."""
        return self.link.is_open and self.link.heartbeat_age(now) < self.cfg.heartbeat_timeout

    def _inputs(self, now: float, x: np.ndarray) -> Inputs:
        mode = self.supervisor.mode
        att_age, pos_age = self.estimator.ages(now)
        limits_ok, why = self._limits(x, mode is Mode.ACTIVE)
        if mode is Mode.ACTIVE and self.estimator.reboots != self._reboots_at_engage:
            limits_ok, why = False, "autopilot rebooted (time_boot_ms restarted)"
        if self.kf is not None:            # the filter's own last fused samples must be fresh too
            kf_att, kf_pos = self.kf.ages(now)
            att_age, pos_age = max(att_age, kf_att), max(pos_age, kf_pos)
        fresh = att_age < self.cfg.stale_after and (
            pos_age < self.cfg.stale_after or not self.estimator.has_position)
        if mode is not Mode.ACTIVE and not self.rates_ok(now):
            fresh = False      # do not engage on telemetry slower than requested
        if mode is Mode.STANDBY and limits_ok and self.armed and self.allocator is not None \
                and self.estimator.has_position and self._engage_requested_raw():
            plan = self._mission_plan(now, x)
            if not plan.ok:
                limits_ok, why = False, f"mission: {plan.reason}"
        built = self._controller_ready()
        topside_ok = self.topside.may_engage(now)
        if mode is Mode.STANDBY and limits_ok and not topside_ok:
            limits_ok, why = False, (
                f"no topside GCS heard (a HEARTBEAT from system {self.cfg.source_system} other than this "
                f"companion, e.g. QGroundControl) within {self.topside.timeout:g} s: connect the topside, or "
                f"set link.topside: optional for a mission without one")
        armed = self.armed
        if mode is Mode.ACTIVE and self.armed_watch.disarms != self._disarms_at_engage:
            armed = False          # a disarm was heard while engaged, even if re-armed since
        rtt = self.link.rtt_median_s
        slow = rtt is not None and rtt > self.cfg.max_rtt
        if mode is Mode.STANDBY and limits_ok and slow:
            limits_ok, why = False, (f"link round trip {rtt * 1e3:.0f} ms > link.max_rtt "
                                     f"{self.cfg.max_rtt * 1e3:.0f} ms")
        fault = self._stalled or ("topside link lost" if mode is Mode.ACTIVE and self.topside.lost else "")
        if mode is Mode.ACTIVE and not fault and slow:
            fault = "link latency"
            if self._latency_said != rtt:
                self._latency_said = rtt
                log.warning("link round trip %.0f ms > link.max_rtt %.0f ms: the vehicle would act on "
                            "old commands", rtt * 1e3, self.cfg.max_rtt * 1e3)
        if mode is Mode.ACTIVE and not fault:
            fault = self._param_fault or self._output_fault(now)
        waiting = next((why_ for ok, why_ in (
            (built, "the controller is still being built"),
            (fresh, "fresh telemetry at the requested rates"),
            (self.estimator.has_position, "a position source (LOCAL_POSITION_NED)"),
            (limits_ok, why)) if not ok), "")
        ready = not waiting
        if self.engage_now and mode is Mode.STANDBY and self.armed and not self._engage_used:
            self._say_waiting(now, waiting)
        return Inputs(
            link_alive=self._link_alive(now),
            preflight_done=self.setup is not None,
            armed=armed,
            fault=fault,
            engage_requested=self._engage_requested(mode, ready),
            telemetry_fresh=fresh,
            position_available=self.estimator.has_position,
            controller_ok=self._controller_ok,
            controller_ready=built,
            limits_ok=limits_ok, limit_reason=why,
            stop_requested=self.stop_requested,
            vehicle_mode=self.vehicle_mode,
            companion_mode=self.cfg.release_mode if self.safe_mode.asked else None,
        )

    def _say_waiting(self, now: float, why: str) -> None:
        """--engage-now with the vehicle armed but the companion not ready: say for what, once
        (INFO), and again at WARNING if it lasts (a normal start waits a moment for telemetry)."""
        if why != self._waiting_for:
            self._waiting_for, self._waiting_since, self._waiting_warned = why, now, False
            if why:
                log.info("engage waits for %s", why)
        elif why and not self._waiting_warned and now - self._waiting_since > 3.0:
            self._waiting_warned = True
            log.warning("engage still waits for %s (%.0f s)", why, now - self._waiting_since)

    # -- the tick ----------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> TickReport:
        """One tick. A refusal (PreflightError) propagates; any other exception holds neutral."""
        now = self.clock() if now is None else now
        try:
            return self._tick(now)
        except PreflightError:
            raise
        except Exception as exc:  # a bug or a dead socket must not leave the last PWM standing
            log.exception("tick failed (%s): holding neutral, releasing", exc)
            self.counters.tick_errors += 1
            self._controller_ok = False
            pwm = None
            if self.output is not None and (self.output.in_passthrough or self.output.ready):
                try:
                    self.output.neutral()
                    pwm = NEUTRAL8.copy()
                except Exception:  # the link itself is broken: RC_OVERRIDE_TIME will drop it
                    log.exception("could not send neutral")
            return TickReport(now, self.supervisor.mode, pwm=pwm)

    def _tick(self, now: float) -> TickReport:
        t_start = time.perf_counter()
        self.counters.ticks += 1
        self._check_stall(now)
        self.blocking_work = False
        # while engaged nothing re-seeds a telemetry source that the gates refuse (it goes stale)
        self.estimator.active = self.supervisor.mode is Mode.ACTIVE
        self._ensure_link(now)
        self._poll(now)
        self.topside.update(now, self.link.gcs_heartbeats)
        self._watch_arming(now)
        # a lost topside: once released, say nothing as the GCS system, so that ArduSub's own
        # GCS failsafe sees the loss (companion.topside)
        self.link.muted = self.topside.quiet and self.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING)
        self.link.heartbeat_if_due(now)
        self.link.timesync_if_due(now)
        alive = self._link_alive(now)
        if alive and not self._intervals_requested:
            self._request_rates()
        elif alive:
            self._check_rates(now)
        x = self._state(now)
        sup = self.supervisor
        if sup.mode is Mode.PREFLIGHT and self.setup is None and alive:
            try:
                self.preflight()
            except PreflightIncomplete as exc:      # lost answers: stay in PREFLIGHT, ask again
                self.blocking_work = True
                log.warning("%s; retrying", exc)
        inputs = self._inputs(now, x)
        inputs.release_done = False
        prev = sup.mode
        mode = sup.update(inputs)
        report = TickReport(now, mode, x=x)
        if mode is Mode.ACTIVE:
            if prev is not Mode.ACTIVE:
                self._engage(now, x)
            report = self._active(now, x, report)
            if report.mode is not Mode.ACTIVE:
                mode = report.mode
        if mode is Mode.RELEASING:
            if not self.release.active:
                cause = sup.release_cause
                self.counters.releases[cause] = self.counters.releases.get(cause, 0) + 1
                self.release.begin(now, cause, self.output)
                self.monitor.disarm()
            step = self.release.step(now, self.output, self.armed)
            report.pwm = NEUTRAL8.copy() if self.output is not None and self.output.sent else None
            inputs.release_done, inputs.release_abandoned = step.done, step.abandoned
            if step.done or step.abandoned:
                mode = sup.update(inputs)
                report.mode = mode
        elif mode is not Mode.ACTIVE and self.output is not None:
            before = self.output.sent
            self.output.idle()
            if self.output.sent != before:
                report.pwm = NEUTRAL8.copy()
        if mode is Mode.WAIT_LINK and prev is not Mode.WAIT_LINK:
            self.link.close()
            self._on_new_link()
        if report.mode is not Mode.RELEASING:
            self.release.active = False
        report.tick_ms = (time.perf_counter() - t_start) * 1e3
        rtt = self.link.rtt_median_s
        report.rtt_ms = None if rtt is None else rtt * 1e3
        age = max(self.estimator.ages(now))
        report.telemetry_age_ms = age * 1e3 if math.isfinite(age) else None
        if self.output is not None and self.output.last_send >= t_start:
            report.latency_ms = (self.output.last_send - t_start) * 1e3
        self._record_command(now)
        self._feed_wrench(now, mode)
        if self.telemetry is not None:
            self.telemetry.log_tick(self, report)
        self._blocked_last_tick = self.blocking_work
        return report

    def _watch_thrusters(self, now: float, t: float, result: ControlResult) -> None:
        """A thruster that stopped giving thrust (companion.thruster_health): named once, and from
        then on the allocation (and a thrust-level NMPC) plans on the others."""
        if self.health is None or self.allocator is None or result.sigma_hat is None \
                or isinstance(self.output, MixerOutput):
            return
        f_cmd = result.f if result.f is not None else self.allocator.thrusts(result.tau)
        motor = self.health.update(t, result.sigma_hat, f_cmd, result.tau)
        if motor is None:
            return
        failure = self.health.failures[-1]
        log.warning("%s (%d left)", failure.message(), self.thrusters.n - len(self.health.failed))
        assert self.setup is not None
        self.allocator = replan_allocator(self.thrusters, self.setup.motor_directions, self.health.failed)
        set_failed = getattr(self.controller, "set_failed", None)
        if callable(set_failed):
            set_failed(sorted(self.health.failed))
        if self.telemetry is not None and hasattr(self.telemetry, "log_event"):
            self.telemetry.log_event(failure.message())

    def _state(self, now: float) -> np.ndarray:
        """The 12-state the tick works on: the gated samples, or the Kalman filter's estimate,
        predicted ``_lookahead`` s ahead with the applied wrenches when compensating the delay."""
        self._lookahead = 0.0
        if self.kf is not None:
            self.kf_batch.fuse_into(self.kf)
        if self.kf is None or not self.kf.ready:
            return self.estimator.state()
        self.kf.active = self.estimator.active
        if self.cfg.compensate_delay:
            self._lookahead = delay_estimate(self.link.rtt_median_s, self.cfg.period)
        return self.kf.state(now + self._lookahead)

    def _feed_wrench(self, now: float, mode: Mode) -> None:
        """The filter's input: the wrench delivered this tick, acting once the command lands;
        neutral is zero; outside the companion's control (STANDBY, the pilot flies) unknown."""
        if self.kf is None:
            return
        if mode is Mode.ACTIVE and self._applied is not None:
            tau = self._applied
        elif mode in (Mode.ACTIVE, Mode.RELEASING):
            tau = np.zeros(6)
        else:
            tau = None
        self.kf.on_wrench(now, tau, delay=command_delay(self.link.rtt_median_s))
        self._applied = None

    def _record_command(self, now: float) -> None:
        """Tell the output monitor what left this tick, as the link sent it (clamped)."""
        if self.link.overrides_sent == self._monitor_sent:
            return
        self._monitor_sent = self.link.overrides_sent
        self.monitor.commanded(now, self.link.last_override)

    def _output_fault(self, now: float) -> str:
        """A finding of the output monitor while engaged, as a release cause ("" = none).

        "outputs not reported" (no SERVO_OUTPUT_RAW / RC_CHANNELS while commanding) is a fault
        only when it lasts a second: without evidence the companion is not sure what the thrusters
        do."""
        if not self.monitor.armed:
            return ""
        f = self.monitor.verdict(now)
        if f is None or f.cause != NOT_REPORTED:
            self._unreported_since = None
        if f is None:
            return ""
        if f.cause == NOT_REPORTED:
            if self._unreported_since is None:
                self._unreported_since = now
            if now - self._unreported_since < 1.0:
                return ""
        log.warning("output check: %s: %s%s", f.cause, f.why, f" (source: {f.who})" if f.who else "")
        return f.cause

    def _check_stall(self, now: float) -> None:
        """A gap in the companion's own clock while engaged (the process was stopped, the machine
        froze): what is in the socket is old and the vehicle has been flying on the last command.
        Neutral goes out before anything else, and the gap is a fault (``loop.stall_after``).
        A tick that did announced blocking work (the first solve at engage) is not a stall."""
        last, self._last_tick_at = self._last_tick_at, now
        self._stalled = ""
        if last is None or self.supervisor.mode is not Mode.ACTIVE or self._blocked_last_tick:
            return
        gap = now - last
        if gap > self.cfg.stall_after:
            self._stalled = f"companion stalled ({gap:.2f} s between ticks)"
            log.warning("%s: neutral first", self._stalled)
            if self.output is not None and (self.output.ready or self.output.in_passthrough):
                self.output.neutral()

    def _engage(self, now: float, x: np.ndarray) -> None:
        """Engage: ask the output for control; the mission starts once the output is ready."""
        self._engaged_mode = self.vehicle_mode
        self._disarms_at_engage = self.armed_watch.disarms
        self._param_fault = ""
        if self.health is not None:
            self.health.reset()           # a fresh history (the failed set is kept)
        self.safe_mode.reset()
        self._engage_used = True
        self._reboots_at_engage = self.estimator.reboots
        self._origin = x[:3].copy()      # the radius limit is measured from here from the first tick
        self._controller_ok = True
        self._failed_solves = 0
        self._mission_started = False
        assert self.output is not None
        self.output.begin(now)

    def _start_mission(self, now: float, x: np.ndarray) -> None:
        """Place the reference at the current pose (relative missions) and reset the controller."""
        self._origin = x[:3].copy()
        self._t0 = now
        self._mission_started = True
        self.blocking_work = True    # the first solve is a cold start (converged SQP), not a tick
        plan = plan_mission(self.cfg, x, self.vehicle, self.allocator.wrench_limits())
        if not plan.ok:         # the vehicle moved while the output was confirmed
            raise MissionRefused(plan.reason)
        if plan.note:
            log.info("%s", plan.note)
        assert self.setup is not None
        passthrough = isinstance(self.output, PassthroughOutput)
        expected = ({s: RCIN_FUNCTION_BASE + 8 + m for m, s in self.setup.servo_of_motor.items()}
                    if passthrough else dict(self.setup.original_functions))
        if self.cfg.servo_hz > 0:
            self.monitor.arm(self.setup.servo_of_motor, expected,
                             "passthrough" if passthrough else "mixer", now)
        # a thrust-level preset plans with the vehicle's own MOT_n_DIRECTION and failed motors
        self.controller.set_thrusters(self.allocator.cfg)
        reference = plan.reference      # placed at the engage position and heading
        self.reference = reference
        assert self.controller is not None
        self.controller.trajectory = reference
        self.controller.reset(x)
        log.info("mission started at %s: %s trajectory (%s), controller %s%s", np.round(x[:3], 2),
                 self.cfg.trajectory, self.cfg.placement, self.cfg.controller_preset,
                 " + L1" if self.cfg.use_l1 else "")

    def _fail(self, now: float, x: np.ndarray, report: TickReport, why: str) -> TickReport:
        """Controller-side failure: neutral now and release at once."""
        self._controller_ok = False
        log.warning("controller failure: %s", why)
        assert self.output is not None
        inputs = self._inputs(now, x)
        report.mode = self.supervisor.update(inputs)
        report.pwm = NEUTRAL8.copy()
        return report

    def _active(self, now: float, x: np.ndarray, report: TickReport) -> TickReport:
        assert self.output is not None and self.controller is not None and self.allocator is not None
        ready = self.output.engage_step(now)
        if ready is None:
            report.pwm = NEUTRAL8.copy()
            return report
        if ready is False:
            return self._fail(now, x, report, "output not confirmed in time (SERVO functions / MANUAL mode)")
        if not self._mission_started:
            try:
                self._start_mission(now, x)
            except MissionRefused as exc:
                return self._fail(now, x, report, f"mission refused: {exc}")
        t = now - self._t0
        report.x_ref = self.reference.state(t + self._lookahead)[0]
        report.p_ref_now = self.reference.state(t)[0][:3] if self._lookahead else report.x_ref[:3]
        report.lookahead_s = self._lookahead
        try:
            result = self.controller.step(t + self._lookahead, x)
        except Exception as exc:  # any controller exception is a solver failure: fail safe
            self.counters.solver_failures += 1
            return self._fail(now, x, report, f"controller raised {type(exc).__name__}: {exc}")
        report.result = result
        if not result.ok:
            # a failed solve is never applied; the shifted previous plan may bridge a few solves
            if result.solved:
                self.counters.solver_failures += 1
                self._failed_solves += 1
            has_plan = self.controller.nmpc.fallback(t) is not None
            if not has_plan or self._failed_solves > self.cfg.max_failed_solves:
                return self._fail(now, x, report, f"solver status {result.status} "
                                  f"({self._failed_solves} in a row, plan {'left' if has_plan else 'none'})")
            log.warning("solver status %s: flying the shifted previous plan (%d in a row)",
                        result.status, self._failed_solves)
        elif result.solved:
            self._failed_solves = 0
        if not np.all(np.isfinite(result.tau)):
            self.counters.nonfinite += 1
            return self._fail(now, x, report, "non-finite wrench")
        self._watch_thrusters(now, t, result)
        if isinstance(self.output, MixerOutput):
            self.output.command_wrench(result.tau)
            self._applied = np.asarray(result.tau, dtype=float)
            report.pwm = None      # ArduSub's mixer turns the channels into PWM
            return report
        if result.f is not None:        # a thrust-level preset: PWM straight from its thrusts
            pwm, delivered = thrusts_to_pwm(result.f, self.controller.thrusters)
        else:
            pwm, delivered = self.allocator.wrench_to_pwm(result.tau)
        self._applied = np.asarray(delivered, dtype=float)
        if not np.all(np.isfinite(pwm)):
            self.counters.nonfinite += 1
            return self._fail(now, x, report, "non-finite PWM")
        self.output.command(pwm)
        report.pwm = np.asarray(pwm, dtype=int)
        return report

    # -- shutdown ----------------------------------------------------------------------------
    def shutdown(self, timeout: float = 3.0) -> None:
        """Release (neutral, restore the SERVO functions) before exiting; bounded in time."""
        self.stop_requested = True
        deadline = time.monotonic() + timeout      # wall clock: an injected clock may stand still
        period = self.cfg.period
        while time.monotonic() < deadline:
            try:
                rep = self.tick()
            except PreflightError:      # refused at preflight: nothing was ever handed over
                break
            if rep.mode not in (Mode.ACTIVE, Mode.RELEASING) and \
                    (self.output is None or not self.output.in_passthrough):
                break
            time.sleep(period)
        if self.output is not None and self.output.in_passthrough:
            log.error("shutdown: SERVO functions could not be restored: run rov-companion restore-vehicle")
        self.link.close()
