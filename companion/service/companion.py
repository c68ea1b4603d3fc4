"""The companion: one tick of MAVLink in -> state -> supervisor -> NMPC (+ L1) -> PWM -> MAVLink out.

:class:`Companion` wires four parts with plain calls, and :meth:`Companion.tick` is what the
fixed-rate loop calls (and what lockstep tests call directly with their own clock):

- :class:`~companion.service.session.VehicleSession`: the link and what arrives on it, preflight;
- :class:`~companion.service.engage_gates.EngageGates`: the supervisor's inputs and the faults;
- :class:`~companion.safety.supervisor.Supervisor`: whether thrust may leave the companion;
- :class:`~companion.service.flight.Flight`: engage, the mission's start, one engaged tick;
- :class:`~companion.safety.release.Release`: neutral, the safe mode, the SERVO functions back.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import time
from typing import Any, Callable

import numpy as np

from companion.config import ConfigError
from companion.control.build import ControllerBuild
from companion.control.controller import ControllerConfig, TrackingController, load_controller_config
from companion.estimation.gates import StateLimits
from companion.model import load_vehicle
from companion.safety.release import Release
from companion.safety.supervisor import Mode, Supervisor
from companion.service.engage_gates import EngageGates
from companion.service.flight import Counters, Flight, MissionRefused, TickReport
from companion.service.gcs import GcsReport
from companion.service.refusal import PreflightHold
from companion.service.session import VehicleSession, disarm_cause
from companion.service.settings import CompanionConfig, build_reference
from companion.thrust.allocation import Allocator
from companion.thrust.health import ThrusterHealth
from companion.thrust.mixer import ChannelMapper
from companion.thrust.thrusters import load_thrusters
from companion.ui.console import StatusLine
from companion.web.state import SettingsRequest, SnapshotPublisher, WebLink
from companion.vehicle.output import NEUTRAL8, MixerOutput, PassthroughOutput, ScriptOutput
from companion.vehicle.preflight import PreflightError, PreflightIncomplete, VehicleSetup

__all__ = ["Companion", "TickReport", "Counters", "MissionRefused", "disarm_cause", "at_rate"]

log = logging.getLogger("companion.service")

#: s that the handling of frames between ticks leaves free before the next tick's deadline
BETWEEN_GUARD_S = 0.001


def at_rate(ctrl: ControllerConfig, period: float) -> ControllerConfig:
    """The controller preset run at the companion's tick ``period`` (L1 at the tick).

    The NMPC interval ``nmpc.dt`` must be a whole number of ticks.
    """
    every = round(ctrl.nmpc.dt / period)
    if every < 1 or abs(every * period - ctrl.nmpc.dt) > 1e-9:
        raise ConfigError(f"{ctrl.source}: {ctrl.preset}.nmpc.dt = {ctrl.nmpc.dt:g} s must be a whole "
                          f"multiple of the companion loop period {period:g} s (loop.rate_hz)")
    return dataclasses.replace(ctrl, control_dt=period, nmpc_every=every)


def _delegate(part: str, name: str) -> property:
    """An attribute of one of the Companion's parts, read and set under the Companion's name."""
    return property(lambda self: getattr(getattr(self, part), name),
                    lambda self, value: setattr(getattr(self, part), name, value),
                    doc=f"``{part}.{name}``")


class Companion:
    """The vehicle-side autopilot service."""

    def __init__(self, cfg: CompanionConfig, *, engage_now: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 telemetry: Any = None, stay_up_on_refusal: bool = False,
                 wall_budget: bool | None = None) -> None:
        self.cfg = cfg
        self.clock = clock
        # the solver's time budget on the wall clock (None: only on the service's own clock; an
        # injected one is simulated time, where no wall-clock budget may decide an outcome)
        self.wall_budget = (clock is time.monotonic) if wall_budget is None else bool(wall_budget)
        self.engage_now = engage_now
        self.telemetry = telemetry
        self.vehicle = load_vehicle(cfg.vehicle)
        self.thrusters = load_thrusters(cfg.vehicle)
        self.controller_cfg = at_rate(load_controller_config(cfg.controller_file, cfg.controller_preset),
                                      cfg.period)
        self.counters = Counters()
        self.session = VehicleSession(cfg, self.vehicle, clock=clock)
        if not self.wall_budget:
            # simulated time: no wall-clock budget decides how much of what arrived a tick handles
            self.session.link.poll_budget_s = math.inf
        self.supervisor = Supervisor()
        self.flight = Flight(cfg, self.vehicle, self.thrusters, self.session, self.counters, telemetry)
        self.engage_gates = EngageGates(cfg, self.vehicle, self.session, self.flight, self.supervisor,
                                        engage_now=engage_now, controller_ready=self._controller_ready)
        self.release = Release(self.link, self.session.safe_mode, release_mode=cfg.release_mode,
                               engage_mode=cfg.engage_mode,
                               timeout=3 * cfg.param_timeout + cfg.neutral_ticks * cfg.period + 1.5)
        self.build = ControllerBuild(self._make_controller)
        # the web page (companion.web): the tick publishes a snapshot, the page leaves requests
        self.web = WebLink()
        self._publisher = SnapshotPublisher(self.web)
        self._publish_failed: set[str] = set()
        self._release_pressed = False       # Release pressed on the page, taken this tick
        # what the topside sees: NAMED_VALUE_FLOAT, STATUSTEXT on engage / release / refusal / dead thruster
        self.gcs = GcsReport(self.link)
        # a preflight refusal: raised (lockstep tests, benches), or held in PREFLIGHT (the service)
        self.stay_up_on_refusal = stay_up_on_refusal
        self.refusal = PreflightHold()
        self.stop_requested = False
        self.blocking_work = False   # set by a tick that did blocking setup (preflight, a cold solve)
        self._blocked_last_tick = False
        self._build_error_said = False
        self.handed_off = False      # outputs in passthrough, vehicle unverifiable: we say nothing
        self._between_error: Exception | None = None   # raised by the next tick (between_ticks)
        self.between_ms = 0.0        # ms spent handling frames since the last tick began

    # -- the parts, by the names the loop, the benches and the tests use ---------------------
    link = _delegate("session", "link")
    gates = _delegate("session", "gates")
    kalman = _delegate("session", "kalman")
    takeover = _delegate("session", "takeover")
    topside = _delegate("session", "topside")
    armed_watch = _delegate("session", "armed_watch")
    safe_mode = _delegate("session", "safe_mode")
    setup = _delegate("session", "setup")
    disarm_reason = _delegate("session", "disarm_reason")
    output = _delegate("flight", "output")
    allocator = _delegate("flight", "allocator")
    health = _delegate("flight", "health")
    reference = _delegate("flight", "reference")
    controller = _delegate("flight", "controller")
    _controller_ok = _delegate("flight", "controller_ok")

    @property
    def armed(self) -> bool:
        """Armed by the heartbeat and no disarm heard since (:mod:`companion.vehicle.armed`): engage
        and release judge by this. Handing the motors back judges by the heartbeat alone
        (:attr:`Link.vehicle_armed`): a forged "Disarming motors" must not make it look safe."""
        return self.session.armed

    @property
    def vehicle_mode(self) -> int | None:
        return self.session.vehicle_mode

    # -- the controller ---------------------------------------------------------------------
    def _make_controller(self) -> TrackingController:
        alloc = Allocator(self.thrusters)  # its compiled bounded solve, into the cache before any link opens
        ThrusterHealth(alloc.B, self.cfg.period)   # the thruster watch's compiled fit, likewise
        if self.kalman is not None:  # the filter's compiled model, likewise
            self.kalman.compile()
        # the reference is placed at engage time; this one only sizes the controller
        budget = time.perf_counter if self.wall_budget else None
        return TrackingController(self.vehicle, self.controller_cfg,
                                  build_reference(self.cfg, np.zeros(3)), use_l1=self.cfg.use_l1,
                                  thrusters=self.thrusters, budget_clock=budget)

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

    # -- preflight ---------------------------------------------------------------------------
    def preflight(self) -> VehicleSetup:
        """Read and check the vehicle (:meth:`VehicleSession.preflight`), then build what flies
        it: the allocation with its MOT_n_DIRECTION, the thruster watch, the output."""
        setup = self.session.preflight()
        dirs = setup.motor_directions
        allocator = Allocator(self.thrusters.with_directions(dirs))
        # telemetry gated against what this vehicle's thrusters can do (companion.estimation.gates)
        self.gates.limits = StateLimits.from_vehicle(self.vehicle, allocator.wrench_limits())
        if self.cfg.output == "passthrough":
            output: PassthroughOutput | ScriptOutput | MixerOutput = PassthroughOutput(
                self.link, setup, neutral_ticks=self.cfg.neutral_ticks, param_timeout=self.cfg.param_timeout)
        elif self.cfg.output == "script":
            output = ScriptOutput(self.link, neutral_ticks=self.cfg.neutral_ticks)
        else:
            output = MixerOutput(self.link, ChannelMapper(self.thrusters.with_directions(dirs)),
                                 mode_timeout=self.cfg.param_timeout)
        self.flight.adopt(output, allocator)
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

    def _forget_link(self) -> None:
        self.session.forget()
        if self.output is not None:
            self.output.forget_link()

    # -- the tick ----------------------------------------------------------------------------
    def tick(self, now: float | None = None) -> TickReport:
        """One tick. A preflight refusal (PreflightError) propagates unless ``stay_up_on_refusal``
        holds it (:mod:`companion.service.refusal`); any other exception holds neutral."""
        now = self.clock() if now is None else now
        try:
            return self._tick(now)
        except PreflightError:
            raise
        except Exception as exc:  # a bug or a dead socket must not leave the last PWM standing
            log.exception("tick failed (%s): holding neutral, releasing", exc)
            self.counters.tick_errors += 1
            self.flight.controller_ok = False
            pwm = None
            if self.output is not None and (self.output.in_passthrough or self.output.ready):
                try:
                    self.output.neutral()
                    pwm = NEUTRAL8.copy()
                except Exception:  # the link itself is broken: RC_OVERRIDE_TIME will drop it
                    log.exception("could not send neutral")
            return TickReport(now, self.supervisor.mode, pwm=pwm)

    def between_ticks(self, deadline: float) -> None:
        """Handle the frames read so far, just before the tick due at ``deadline`` (the
        loop's ``between``, companion.service.loop; ``deadline`` on :attr:`clock`): what the
        tick's poll would handle at its start, in the same order, by the same code, stamped
        with the time it was handled. It stops :data:`BETWEEN_GUARD_S` before the deadline
        (whatever is left waits for the tick's poll) and reads nothing more from the socket. An
        exception is kept and raised at the next tick's poll, so that the tick's one error path
        holds neutral and releases."""
        if self._between_error is not None:
            return
        t0 = time.perf_counter()
        # as at the tick's start: while engaged nothing re-seeds a source the gates refuse
        self.gates.active = self.session.active = self.supervisor.mode is Mode.ACTIVE
        now = self.clock()
        # simulated time (lockstep): no wall-clock budget decides what is handled where
        budget = min(self.link.poll_budget_s, deadline - now - BETWEEN_GUARD_S) \
            if self.wall_budget else math.inf
        if budget <= 0.0:
            return
        try:
            self.session.poll(now, between=budget)
        except Exception as exc:  # raised by the tick, which holds neutral (tick's docstring)
            self._between_error = exc
        self.between_ms += (time.perf_counter() - t0) * 1e3

    def _inputs(self, now: float, x: np.ndarray):
        inputs = self.engage_gates.inputs(now, x, stop_requested=self.stop_requested)
        inputs.operator_release = self._release_pressed
        return inputs

    # -- the web page's requests --------------------------------------------------------------
    def apply_config(self, cfg: CompanionConfig) -> None:
        """A new config for the next engage (the page's settings: the mission keys only)."""
        self.cfg = self.session.cfg = self.flight.cfg = self.engage_gates.cfg = cfg
        self.engage_gates.forget_plan()

    def _take_web_requests(self) -> None:
        """Release (always honoured: a release if engaged) and a settings change (between
        engagements only), left by the web thread since the last tick."""
        who = self.web.take_release()
        self._release_pressed = who is not None
        mode = self.supervisor.mode
        if who is not None and mode is not Mode.ACTIVE:
            log.info("Release pressed on the web page (%s) while %s: nothing engaged", who, mode.value)
        req = self.web.take_settings()
        if req is not None:
            self._apply_settings(req, mode)

    def _apply_settings(self, req: SettingsRequest, mode: Mode) -> None:
        from companion.service.settings import with_settings

        if mode in (Mode.ACTIVE, Mode.RELEASING):
            req.answer(409, f"the companion is {mode.value}: change the mission once it is released")
            return
        try:
            cfg = with_settings(self.cfg, req.changes)
        except ConfigError as exc:
            req.answer(400, str(exc))
            return
        self.apply_config(cfg)
        log.info("settings changed from the web page (%s): %s", req.who, req.changes)
        req.answer(200, "applied: at the next engage")

    def _publish(self, report: TickReport) -> None:
        """The tick's snapshot for the page, and its values and messages for the GCS; neither
        may cost a tick (a failure is one ERROR line, once)."""
        for what, call in (("web snapshot", lambda: self._publisher.publish(self, report)),
                           ("GCS report", lambda: self.gcs.update(report.now, self, report))):
            try:
                call()
            except Exception as exc:
                if what not in self._publish_failed:
                    self._publish_failed.add(what)
                    log.error("%s failed (%s: %s)", what, type(exc).__name__, exc)

    def _tick(self, now: float) -> TickReport:
        t_start = time.perf_counter()
        session, flight, sup = self.session, self.flight, self.supervisor
        self.counters.ticks += 1
        if self.engage_gates.check_stall(now, self._blocked_last_tick) and self.output is not None \
                and (self.output.ready or self.output.in_passthrough):
            self.output.neutral()
        self.blocking_work = self.engage_gates.blocking_work = flight.blocking_work = False
        # while engaged nothing re-seeds a telemetry source that the gates refuse (it goes stale)
        self.gates.active = session.active = sup.mode is Mode.ACTIVE
        if session.ensure_link(now):
            self.counters.reconnects = session.reconnects
            if self.output is not None:
                self.output.forget_link()
        report_between, self.between_ms = self.between_ms, 0.0
        if self._between_error is not None:
            exc, self._between_error = self._between_error, None
            raise exc
        session.poll(now)
        self.topside.update(now, self.link.gcs_heartbeats)
        session.watch_arming(now)
        # a lost topside: once released, say nothing as the GCS system, so that ArduSub's own
        # GCS failsafe sees the loss (companion.safety.topside)
        self.link.muted = (self.topside.quiet and sup.mode not in (Mode.ACTIVE, Mode.RELEASING)) \
            or self.handed_off
        self.link.heartbeat_if_due(now)
        self.link.timesync_if_due(now)
        alive = session.link_alive(now)
        session.keep_rates(now)
        t_link = time.perf_counter()
        x = flight.state(now)
        t_state = time.perf_counter()
        self._take_web_requests()
        if sup.mode is Mode.PREFLIGHT and self.setup is None and alive \
                and self.refusal.due(now, session.params_announced):
            try:
                self.preflight()
                self.refusal.passed(self.gcs)
            except PreflightIncomplete as exc:      # lost answers: stay in PREFLIGHT, ask again
                self.blocking_work = True
                log.warning("%s; retrying", exc)
            except PreflightError as exc:
                if not self.stay_up_on_refusal:
                    raise
                self.blocking_work = True
                self.refusal.refuse(now, str(exc), session.params_announced, self.link, self.gcs)
        inputs = self._inputs(now, x)
        inputs.release_done = False
        prev = sup.mode
        mode = sup.update(inputs)
        report = TickReport(now, mode, x=x)
        t_checks = time.perf_counter()
        if mode is Mode.ACTIVE:
            if prev is not Mode.ACTIVE:
                flight.engage(now, x)
            if flight.step(now, x, report):       # a controller-side failure: release at once
                report.mode = sup.update(self._inputs(now, x))
            if report.mode is not Mode.ACTIVE:
                mode = report.mode
        if mode is Mode.RELEASING:
            if not self.release.active:
                cause = sup.release_cause
                self.counters.releases[cause] = self.counters.releases.get(cause, 0) + 1
                self.release.begin(now, cause, self.output)
                self.takeover.disarm()
            step = self.release.step(now, self.output, self.armed)
            report.pwm = NEUTRAL8.copy() if self.output is not None and self.output.sent else None
            inputs.release_done, inputs.release_abandoned = step.done, step.abandoned
            if step.done or step.abandoned:
                mode = sup.update(inputs)
                report.mode = mode
        elif mode is not Mode.ACTIVE and self.output is not None:
            self._hand_off_if_unverified(mode)
            before = self.output.sent
            if not self.handed_off:
                self.output.idle()
            if self.output.sent != before:
                report.pwm = NEUTRAL8.copy()
        if mode is Mode.WAIT_LINK and prev is not Mode.WAIT_LINK:
            self.link.close()
            self._forget_link()
        if report.mode is not Mode.RELEASING:
            self.release.active = False
        session.heartbeat_rate(report.mode in (Mode.ACTIVE, Mode.RELEASING))
        report.between_ms = report_between
        t_end = time.perf_counter()
        report.tick_ms = (t_end - t_start) * 1e3
        rtt = self.link.rtt_median_s
        report.rtt_ms = None if rtt is None else rtt * 1e3
        age = max(self.gates.ages(now))
        report.telemetry_age_ms = age * 1e3 if math.isfinite(age) else None
        if self.output is not None and self.output.last_send >= t_start:
            report.latency_ms = (self.output.last_send - t_start) * 1e3
        flight.record_command(now)
        flight.feed_wrench(now, mode)
        self.blocking_work = self.blocking_work or self.engage_gates.blocking_work or flight.blocking_work
        t_feed = time.perf_counter()
        if self.telemetry is not None:
            self.telemetry.log_tick(self, report)
        t_rerun = time.perf_counter()
        self._publish(report)
        self._blocked_last_tick = self.blocking_work
        ph = report.phases_ms             # flight.TICK_PHASES
        controller = ph.get("controller", 0.0)
        ph.update(link=(t_link - t_start) * 1e3, state=(t_state - t_link + t_feed - t_end) * 1e3,
                  checks=(t_checks - t_state) * 1e3, controller=controller,
                  output=(t_end - t_checks) * 1e3 - controller, rerun=(t_rerun - t_feed) * 1e3,
                  publish=(time.perf_counter() - t_rerun) * 1e3)
        return report

    def _hand_off_if_unverified(self, mode: Mode) -> None:
        """No state leaves the pilot without thrusters: with the outputs in passthrough and the
        vehicle unverifiable (no heartbeat the companion accepts for ``link.heartbeat_timeout``:
        WAIT_LINK), neutral overrides from the companion would hold every thruster while the
        pilot's joystick drives channels 1-6, which drive nothing. So the companion stops sending
        anything: ArduSub's RC_OVERRIDE_TIME drops the outputs and its own failsafes (the GCS
        failsafe, once the companion's heartbeat is gone too) act. As soon as the vehicle is
        heard again, preflight gives the SERVO functions back."""
        unverified = mode is Mode.WAIT_LINK and self.output is not None and self.output.in_passthrough
        if unverified and not self.handed_off:
            log.warning("the vehicle cannot be verified (no heartbeat accepted for %.1f s) with its outputs "
                        "in passthrough: no more overrides or heartbeats from the companion, so that "
                        "ArduSub's RC_OVERRIDE_TIME and failsafes act; the SERVO functions go back to "
                        "Motor1..8 once it is heard again", self.cfg.heartbeat_timeout)
        elif self.handed_off and not unverified:
            log.info("the vehicle is heard again: speaking again (preflight restores the SERVO functions)")
        self.handed_off = unverified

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
