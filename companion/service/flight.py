"""The flight: engage, the mission's start, one engaged tick, and what the filter is told.

A :class:`Flight` holds what exists only once the vehicle passed preflight (the output, the
allocator, the thruster health) and what an engagement remembers (its origin and start time,
the reference, failed solves in a row, the heading and counters at engage). Each engaged tick:
thrust bounds at the battery voltage -> output confirmed -> mission placed (once) -> reference
-> controller step -> thruster watch -> allocation -> PWM out. A controller-side failure is
returned as a reason; the service tells the supervisor and sends neutral.

The battery voltage (judged by the session, :mod:`companion.vehicle.battery`) is applied at the
start of a tick, before anything uses the bounds: the allocator (its bounds and its thrust ->
PWM curve) is rebuilt at the new voltage and the controller re-bounded
(:meth:`TrackingController.set_voltage`), both or neither, so no tick mixes two voltages.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.control.controller import ControlResult, TrackingController
from companion.control.l1 import compensation_delay
from companion.estimation.kalman import command_delay, delay_estimate
from companion.estimation.linkdelay import LinkDelay
from companion.estimation.vclock import unwrap_us
from companion.mission.autopilot import MissionProgress
from companion.mission.check import plan_mission
from companion.model import Vehicle
from companion.safety.supervisor import Mode
from companion.service.session import VehicleSession
from companion.service.settings import CompanionConfig
from companion.thrust.allocation import Allocator, thrusts_to_pwm
from companion.thrust.check import CheckConfig, ThrusterCheck
from companion.thrust.health import FILTER_RESPONSE_S, ThrusterHealth, left_out, replan_allocator
from companion.thrust.thrusters import ThrusterConfig
from companion.vehicle.ardusub import (MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING, PWM_MAX, PWM_MIN,
                                       passthrough_function)
from companion.vehicle.output import NEUTRAL8, MixerOutput, PassthroughOutput, ScriptOutput

__all__ = ["Flight", "TickReport", "Counters", "MissionRefused"]

log = logging.getLogger("companion.service")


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
    mission_item: str | None = None        # autopilot / lawnmower: the item in progress
    phases_ms: dict[str, float] = field(default_factory=dict)   # the tick's split, TICK_PHASES
    between_ms: float = 0.0                # ms of frames handled just before this tick (between_ticks)


#: the parts of a tick (TickReport.phases_ms, ms): MAVLink in and the link's housekeeping; the
#: state (filter fuse, predict and its wrench input); the checks (gates, preflight, supervisor);
#: the controller (TrackingController.step); the output (the rest of an engaged step, a release
#: or idle: allocation, PWM, send); Rerun; the page's snapshot and the GCS values
TICK_PHASES = ("link", "state", "checks", "controller", "output", "rerun", "publish")


@dataclass
class Counters:
    ticks: int = 0
    solver_failures: int = 0
    nonfinite: int = 0
    reconnects: int = 0
    tick_errors: int = 0
    releases: dict[str, int] = field(default_factory=dict)


class MissionRefused(RuntimeError):
    """The mission does not fit the water, the limits or the thrusters from this pose."""


class Flight:
    """Engaged flight (see the module docstring)."""

    def __init__(self, cfg: CompanionConfig, vehicle: Vehicle, thrusters: ThrusterConfig,
                 session: VehicleSession, counters: Counters, telemetry: Any = None) -> None:
        self.cfg = cfg
        self.vehicle = vehicle
        self.thrusters = thrusters
        self.session = session
        self.counters = counters
        self.telemetry = telemetry
        self.output: PassthroughOutput | ScriptOutput | MixerOutput | None = None
        self.allocator: Allocator | None = None
        self.controller: TrackingController | None = None
        # a dead thruster, seen in the L1's estimate (companion.thrust.health); built at preflight
        self.health: ThrusterHealth | None = None
        self.check: ThrusterCheck | None = None   # the engage check (companion.thrust.check)
        self._f_told: np.ndarray | None = None   # thrusts through the filter's response lag
        self.reference: Any = None
        self.origin = np.zeros(3)
        self.controller_ok = True
        self.engage_used = False
        self.engaged_mode: int | None = None
        self.reboots_at_engage = 0
        self.disarms_at_engage = 0
        self.lookahead = 0.0               # s the state (and the reference) are taken ahead of now
        self.blocking_work = False         # the mission's start did blocking work (a cold solve)
        self._t0 = 0.0
        self._failed_solves = 0
        self._mission_started = False
        # the planned mission (trajectories autopilot, lawnmower): the pilot is told its progress
        self.progress: MissionProgress | None = None
        self.mission_changes = 0           # the vehicle's mission changes seen when engaged
        self.mission_complete = False      # flown to its end (released if mission.autopilot.at_end)
        self._item_said = ""
        self._applied: np.ndarray | None = None   # the wrench delivered this tick (None: not ours)
        self._takeover_sent = 0
        # the round trip within a few ticks, from the vehicle's stamps and output reports
        self.link_delay = LinkDelay(window=cfg.delay_window, period=cfg.period)
        self._delay_epoch = (0, 0)
        self._timesync_seen = -math.inf

    def adopt(self, output: PassthroughOutput | ScriptOutput | MixerOutput, allocator: Allocator) -> None:
        """Preflight passed: the output to fly through and the allocation of this vehicle."""
        self.output = output
        self.allocator = allocator
        self.health = ThrusterHealth(allocator.B, self.cfg.period, declared=self.thrusters.failed)
        self.check = None

    def start_check(self, t: float) -> None:
        """The engage check of the thrusters (companion.thrust.check) from mission time ``t``: on
        the allocation's columns, leaving out the motors already failed."""
        self.check = None
        if self.allocator is None or self.health is None or self.cfg.thruster_check_s <= 0:
            return
        cfg = CheckConfig(duration_s=self.cfg.thruster_check_s, amplitude_n=self.cfg.thruster_check_n)
        failed = set(self.health.failed) | set(self.allocator.cfg.failed)
        self.check = ThrusterCheck(self.allocator.B, self.cfg.period, cfg, failed=failed)
        self.check.start(t)

    def probed(self, t: float, result: ControlResult) -> ControlResult:
        """``result`` with the engage check's thrusts added to its thrusts ``f`` while the
        check runs (a thrust-level preset; ``B f`` unchanged), else ``result`` itself."""
        check = self.check
        if check is None or result.f is None or not check.active(t) or isinstance(self.output, MixerOutput):
            return result
        assert self.controller is not None         # result.f: the thrust-level controller's
        alloc = self.controller.allocator
        return dataclasses.replace(result, f=check.probe(t, result.f, alloc.lower, alloc.upper))

    # -- the link's delay ----------------------------------------------------------------------
    def follow_delay(self, now: float) -> float | None:
        """The stamped telemetry that arrived since the last tick into the delay estimate
        (:mod:`companion.estimation.linkdelay`); returns the round trip it gives (None: none)."""
        session, delay = self.session, self.link_delay
        epoch = (session.reconnects, session.gates.reboots)
        if epoch != self._delay_epoch:        # a new link or a rebooted vehicle: a new history
            self._delay_epoch = epoch
            delay.reset()
        for t, _, rtt in session.link.timesync_samples:     # the level of the pairs, calibrated
            if t > self._timesync_seen:
                self._timesync_seen = t
                delay.on_timesync(rtt)
        stamped = session.link.stamped
        ref = session.gates.att.last_boot_ms / 1e3
        setup = session.setup
        per_motor = setup is not None and isinstance(self.output, (PassthroughOutput, ScriptOutput))
        servos = setup.servo_of_motor if per_motor else {}
        while stamped:
            arrived, msg = stamped.popleft()
            kind = msg.get_type()
            if kind == "SERVO_OUTPUT_RAW":      # servo s(m) shows motor m's command ("channel" 8 + m)
                if servos:
                    delay.on_output(unwrap_us(int(msg.time_usec), ref),
                                    {8 + m: int(getattr(msg, f"servo{s}_raw", 0) or 0)
                                     for m, s in servos.items()})
            elif kind == "RC_CHANNELS":          # every override channel as received
                if isinstance(self.output, ScriptOutput):
                    continue                     # the script's commands are not RC channels
                delay.on_output(msg.time_boot_ms / 1e3,
                                {ch: int(getattr(msg, f"chan{ch}_raw", 0) or 0) for ch in range(1, 19)})
            else:
                ref = max(ref, msg.time_boot_ms / 1e3)
                delay.on_sample(arrived, msg.time_boot_ms / 1e3)
        return delay.update(now)

    @property
    def round_trip(self) -> float | None:
        """The round trip the delays are built on: the estimate from the vehicle's stamps, else
        the TIMESYNC median (None: neither yet)."""
        rtt = self.link_delay.round_trip_s
        return self.session.link.rtt_median_s if rtt is None else rtt

    def delay_fault(self) -> str:
        """Why the link is too slow to fly on (half the estimated round trip above
        ``link.max_delay``), in one line; "" when it is not."""
        rtt = self.link_delay.round_trip_s
        if rtt is None or rtt / 2.0 <= self.cfg.max_delay:
            return ""
        return (f"{rtt * 500:.0f} ms each way (round trip {rtt * 1e3:.0f} ms from the vehicle's stamps and "
                f"output reports) > link.max_delay {self.cfg.max_delay * 1e3:.0f} ms")

    # -- the state the tick works on ----------------------------------------------------------
    def state(self, now: float) -> np.ndarray:
        """The 12-state the tick works on: the gated samples, or the Kalman filter's estimate,
        predicted ``lookahead`` s ahead with the applied wrenches when compensating the delay."""
        self.follow_delay(now)
        session = self.session
        kalman = session.kalman
        self.lookahead = 0.0
        if kalman is not None:
            session.kalman_batch.fuse_into(kalman)
        if kalman is None or not kalman.ready:
            return session.gates.state()
        kalman.active = session.gates.active
        if self.cfg.compensate_delay:
            self.lookahead = delay_estimate(self.round_trip, self.cfg.period)
        return kalman.state(now + self.lookahead)

    def feed_wrench(self, now: float, mode: Mode) -> None:
        """The filter's input: the wrench delivered this tick, acting once the command lands;
        neutral is zero; outside the companion's control (STANDBY, the pilot flies) unknown."""
        kalman = self.session.kalman
        if kalman is None:
            return
        if mode is Mode.ACTIVE and self._applied is not None:
            tau = self._applied
        elif mode in (Mode.ACTIVE, Mode.RELEASING):
            tau = np.zeros(6)
        else:
            tau = None
        kalman.on_wrench(now, tau, delay=command_delay(self.round_trip))
        self._applied = None

    def record_command(self, now: float) -> None:
        """Tell the output and stick watch what left this tick, as the link sent it (clamped)."""
        link = self.session.link
        if link.overrides_sent == self._takeover_sent:
            return
        self._takeover_sent = link.overrides_sent
        self.session.takeover.commanded(now, link.last_override)
        # the channels that carry a pulse (not the ignore / release codes), for the delay estimate
        self.link_delay.commanded(now, {ch: v for ch, v in link.last_override.items()
                                        if PWM_MIN <= v <= PWM_MAX})

    # -- engage -----------------------------------------------------------------------------
    def engage(self, now: float, x: np.ndarray) -> None:
        """Engage: ask the output for control; the mission starts once the output is ready."""
        session = self.session
        self.engaged_mode = session.vehicle_mode
        self.disarms_at_engage = session.armed_watch.disarms
        session.param_fault = None
        if self.health is not None:
            self.health.reset()           # a fresh history (the failed set is kept)
        self._f_told = None
        session.safe_mode.reset()
        self.engage_used = True
        self.reboots_at_engage = session.gates.reboots
        self.origin = x[:3].copy()       # the radius limit is measured from here from the first tick
        self.controller_ok = True
        self._failed_solves = 0
        self._mission_started = False
        self.progress, self.mission_complete, self._item_said = None, False, ""
        watch = session.mission
        self.mission_changes = 0 if watch is None else watch.changes
        assert self.output is not None
        self.output.begin(now)

    def _start_mission(self, now: float, x: np.ndarray) -> None:
        """Place the reference at the current pose (relative missions) and reset the controller."""
        self.origin = x[:3].copy()
        self._t0 = now
        self._mission_started = True
        self.blocking_work = True    # the first solve is a cold start (converged SQP), not a tick
        watch = self.session.mission
        plan = plan_mission(self.cfg, x, self.vehicle, self.allocator.wrench_limits(),
                            mission=None if watch is None else watch.mission)
        if not plan.ok:         # the vehicle moved while the output was confirmed
            raise MissionRefused(plan.reason)
        if plan.note:
            log.info("%s", plan.note)
        if hasattr(plan.reference, "waypoints"):     # a planned mission: its progress is told
            self.progress = MissionProgress(plan.reference)
            ref = plan.reference
            log.info("mission planned: %d waypoints, %.0f s, within %s", len(ref.waypoints), ref.duration,
                     ref.limits.describe())
        setup = self.session.setup
        assert setup is not None
        passthrough = isinstance(self.output, PassthroughOutput)
        expected = ({s: passthrough_function(m) for m, s in setup.servo_of_motor.items()}
                    if passthrough else dict(setup.original_functions))
        if self.cfg.servo_hz > 0:
            self.session.takeover.arm(setup.servo_of_motor, expected, self.cfg.output, now)
        # a thrust-level preset plans with the vehicle's own MOT_n_DIRECTION and failed motors
        self.controller.set_thrusters(self.allocator.cfg)
        reference = plan.reference      # placed at the engage position and heading
        self.reference = reference
        assert self.controller is not None
        self.controller.trajectory = reference
        self.controller.reset(x)
        self.start_check(0.0)           # mission time of the first step
        log.info("mission started at %s: %s trajectory (%s), controller %s%s", np.round(x[:3], 2),
                 self.cfg.trajectory, self.cfg.placement, self.cfg.controller_preset,
                 " + L1" if self.cfg.use_l1 else "")

    def _watch_thrusters(self, t: float, result: ControlResult,
                         disturbance: np.ndarray | None = None) -> None:
        """A thruster that stopped giving thrust (companion.thrust.health): named once, and from
        then on the allocation (and a thrust-level NMPC) plans on the others. The evidence is
        the L1's ``sigma_hat``; with NMPC alone (no L1) the filter's ``disturbance`` estimate,
        which the L1 would adopt (a dead thruster is a safety matter, not an L1 feature)."""
        sigma, response = result.sigma_hat, 0.0
        if disturbance is not None and not getattr(self.controller, "use_l1", True):
            sigma, response = disturbance, FILTER_RESPONSE_S
        if self.health is None or self.allocator is None or sigma is None \
                or isinstance(self.output, MixerOutput):
            return
        f_cmd = result.f if result.f is not None else self.allocator.thrusts(result.tau)
        # what the filter has absorbed of each thrust, had it not acted (its response's lag)
        k = -math.expm1(-self.cfg.period / FILTER_RESPONSE_S)
        self._f_told = np.array(f_cmd, dtype=float) if self._f_told is None \
            else self._f_told + k * (f_cmd - self._f_told)
        motor = self.health.update(t, sigma, f_cmd, result.tau, response_s=response)
        check = self.check
        if motor is None and check is not None:
            found = check.judge(t, sigma)
            if found is not None and found.motor not in self.health.failed:
                motor = self.health.declare(found)
        if motor is None:
            return
        if check is not None:
            check.stop()          # one thruster named: the check's null space is not the plan's
        failure = self.health.failures[-1]
        log.warning("%s (%d left)", failure.message(), self.thrusters.n - len(self.health.failed))
        # the thrust it was commanded never acted: the estimate that took it for a disturbance
        # drops it now that the re-plan no longer counts on it (KalmanEstimator.correct_actuation)
        phantom = self.allocator.B[:, motor - 1] * self._f_told[motor - 1] * min(failure.loss, 1.0)
        kalman = getattr(self.session, "kalman", None)
        if kalman is not None and kalman.ready:
            kalman.correct_actuation(phantom)
            if getattr(self.controller, "use_l1", False):
                self.controller.l1.correct_actuation(phantom)
        setup = self.session.setup
        assert setup is not None
        # at the voltage and with the failures the allocation already has
        out = left_out(self.allocator.B, self.health.failed,
                       twins_of=[f.motor for f in self.health.failures if f.by_check])
        for twin in sorted(out - self.health.failed - set(self.allocator.cfg.failed)):
            log.warning("thruster %d left out of the plan with %d: a diagonal pair, either may be the "
                        "dead one", twin, motor)
            self.session.link.send_statustext(MAV_SEVERITY_WARNING, f"thruster {twin} out too: {motor}'s twin")
        self.allocator = replan_allocator(self.allocator.cfg, setup.motor_directions, out)
        set_failed = getattr(self.controller, "set_failed", None)
        if callable(set_failed):
            set_failed(sorted(out))
        if self.telemetry is not None and hasattr(self.telemetry, "log_event"):
            self.telemetry.log_event(failure.message())

    # -- the battery -------------------------------------------------------------------------
    def follow_battery(self) -> bool:
        """Re-bound the allocation and the controller at the session's judged battery voltage
        when it moved (a tick's start: never between two uses of the bounds). True if it did."""
        if self.allocator is None:
            return False
        volts = self.session.battery.voltage
        was = self.allocator.cfg.voltage
        if volts == was:
            return False
        self.allocator = Allocator(dataclasses.replace(self.allocator.cfg, voltage=volts))
        if self.controller is not None:
            self.controller.set_voltage(volts)
        log.info("thrust bounds at %.2f V (were %.2f V): +%.1f / -%.1f N per thruster", volts, was,
                 self.allocator.curve.max_forward, self.allocator.curve.max_reverse)
        return True

    # -- one engaged tick ---------------------------------------------------------------------
    def _tell_progress(self, t: float, x: np.ndarray, report: TickReport) -> None:
        """A planned mission: the item in progress (status line, Rerun, log), and each waypoint
        reached (or missed) and the end, also to the pilot's GCS as STATUSTEXT."""
        if self.progress is None:
            return
        item = self.reference.item_at(t)
        report.mission_item = item
        if item != self._item_said:
            self._item_said = item
            log.info("mission: %s", item)
        for warn, text in self.progress.update(t, x[:3]):
            log.log(logging.WARNING if warn else logging.INFO, "mission: %s", text)
            self.session.link.send_statustext(MAV_SEVERITY_WARNING if warn else MAV_SEVERITY_INFO, text)
            if self.telemetry is not None and hasattr(self.telemetry, "log_event"):
                self.telemetry.log_event(text)
        if self.progress.complete:
            self.mission_complete = True

    def _fail(self, report: TickReport, why: str) -> str:
        """Controller-side failure: neutral now; the service releases at once."""
        self.controller_ok = False
        log.warning("controller failure: %s", why)
        assert self.output is not None
        report.pwm = NEUTRAL8.copy()
        return why

    def step(self, now: float, x: np.ndarray, report: TickReport) -> str:
        """One engaged tick into ``report``; "" when it flew, else why the controller failed
        (the report then holds neutral and the service releases)."""
        assert self.output is not None and self.controller is not None and self.allocator is not None
        self.follow_battery()
        ready = self.output.engage_step(now)
        if ready is None:
            report.pwm = NEUTRAL8.copy()
            return ""
        if ready is False:
            return self._fail(report, "output not confirmed in time (SERVO functions / MANUAL mode)")
        if not self._mission_started:
            try:
                self._start_mission(now, x)
            except MissionRefused as exc:
                return self._fail(report, f"mission refused: {exc}")
        t = now - self._t0
        self._tell_progress(t, x, report)
        refs = self.controller.reference_state(np.array([t + self.lookahead, t]))[0]   # both times
        report.x_ref, report.p_ref_now = refs[0], refs[1][:3]
        report.lookahead_s = self.lookahead
        try:
            kalman = self.session.kalman
            d_hat = kalman.disturbance if kalman is not None and kalman.ready else None
            if d_hat is not None:   # the L1 on the filter's estimate, its bandwidth by the delay
                self.controller.set_delay(compensation_delay(self.round_trip, self.cfg.period))
            c0 = time.perf_counter()
            result = self.controller.step(t + self.lookahead, x, disturbance=d_hat)
            report.phases_ms["controller"] = (time.perf_counter() - c0) * 1e3
        except Exception as exc:  # any controller exception is a solver failure: fail safe
            self.counters.solver_failures += 1
            return self._fail(report, f"controller raised {type(exc).__name__}: {exc}")
        report.result = result
        if not result.ok:
            # a failed solve is never applied; the shifted previous plan may bridge a few solves
            if result.solved:
                self.counters.solver_failures += 1
                self._failed_solves += 1
            has_plan = self.controller.nmpc.fallback(t + self.lookahead) is not None
            if not has_plan or self._failed_solves > self.cfg.max_failed_solves:
                return self._fail(report, f"solver status {result.status} "
                                  f"({self._failed_solves} in a row, plan {'left' if has_plan else 'none'})")
            log.warning("solver status %s: flying the shifted previous plan (%d in a row)",
                        result.status, self._failed_solves)
        elif result.solved:
            self._failed_solves = 0
        if not np.isfinite(result.tau).all():
            self.counters.nonfinite += 1
            return self._fail(report, "non-finite wrench")
        result = report.result = self.probed(t, result)
        self._watch_thrusters(t, result, d_hat)
        if isinstance(self.output, MixerOutput):
            self.output.command_wrench(result.tau)
            self._applied = np.asarray(result.tau, dtype=float)
            report.pwm = None      # ArduSub's mixer turns the channels into PWM
            return ""
        if result.f is not None:        # a thrust-level preset: PWM straight from its thrusts
            pwm, delivered = thrusts_to_pwm(result.f, self.controller.thrusters)
        else:
            pwm, delivered = self.allocator.wrench_to_pwm(result.tau)
        self._applied = np.asarray(delivered, dtype=float)
        if not np.isfinite(pwm).all():
            self.counters.nonfinite += 1
            return self._fail(report, "non-finite PWM")
        self.output.command(pwm)
        report.pwm = np.asarray(pwm, dtype=int)
        return ""
