"""The companion flying the emulator in lockstep, over loopback MAVLink, deterministically.

Each control period the emulator advances ``period`` of simulated time (its telemetry is then in
the companion's socket), and the companion ticks once with the emulator's clock. The override it
sends is read by the emulator at its next physics step. No sleeps: time only moves when
:meth:`Flight.step` says so.

The period is advanced one physics step at a time, and after each step the companion's link
reads what arrived (:func:`advance_reading`): the lockstep twin of the service's wait between
ticks (:func:`companion.vehicle.link.sleep_reading`), so that a message is stamped with the
simulated time it arrived at, to one physics step (2.5 ms at 400 Hz), and a TIMESYNC round trip
is the link's, not rounded up to the tick.

As in the service's loop, the frames read so far are handled once more just before each tick
(:func:`advance_to_tick`: :meth:`~companion.service.companion.Companion.between_ticks` at
:func:`companion.service.loop.lead` before it, at that simulated time).

The tick itself reads nothing (``VehicleSession.read_in_tick`` False), and its poll has no
wall-clock budget (an injected clock). The emulator's thread answers and greets while time
stands still (a new client's HEARTBEAT, a COMMAND_ACK, a routed GCS message), at whatever moment
of wall time; had the tick read its socket, such a message would land in this tick or the next
by the machine's load. Before this, one lockstep flight (a depth kick) ended on "stale
telemetry" in 3 of 8 runs and on the depth limit in the others, diverging from the first
HEARTBEAT; now every run reads every message at the same simulated time.
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from companion.estimation.kalman import KalmanTuning
from companion.safety.supervisor import Mode
from companion.service.companion import Companion, TickReport
from companion.service.loop import lead as loop_lead
from companion.vehicle.ardusub import GUIDED, motor_function, passthrough_function
from companion.service.settings import load_companion_config
from sitl.emulator.core import Emulator
from sitl.harness.clients import MavClient, heartbeat_each_second, running_emulator, sign_like_the_vehicle

__all__ = ["Flight", "flight", "engage_by_pilot", "advance_reading", "advance_to_tick",
           "lockstep_companion", "DEEP_START"]

#: where test flights start unless told otherwise: 12 m deep, so that the default mission (the
#: sine, 10 m up and down) passes the companion's check against the water
DEEP_START = np.array([0.0, 0.0, 12.0] + [0.0] * 9)


def advance_reading(emu: Emulator, link: Any, seconds: float,
                    after_step: Callable[[], None] | None = None) -> float:
    """Advance the lockstep emulator ``seconds`` (whole physics steps) one step at a time; after
    each, ``after_step()`` (e.g. a proxy's sync) and ``link.receive()``: the link reads what
    arrived in that step, stamped with its clock (the emulator's in lockstep). Returns the time."""
    for _ in range(int(round(seconds / emu.dt))):
        emu.advance(emu.dt)
        if after_step is not None:
            after_step()
        if link.is_open:
            link.receive()
    return emu.time


def advance_to_tick(emu: Emulator, comp: Companion, period: float,
                    after_step: Callable[[], None] | None = None) -> float:
    """Advance one control period as the service's loop spends it (companion.service.loop):
    reading after each physics step (:func:`advance_reading`), with the frames read so far
    handled :func:`~companion.service.loop.lead` before the tick's time
    (:meth:`Companion.between_ticks`), at that simulated time. Returns the tick's time."""
    lead = loop_lead(period)
    advance_reading(emu, comp.link, period - lead, after_step)
    comp.between_ticks(emu.time + lead)
    return advance_reading(emu, comp.link, lead, after_step)


def lockstep_companion(cfg: Any, emu: Emulator, *, engage_now: bool = False) -> Companion:
    """A companion on the emulator's simulated clock that reads its link only after each step
    (``read_in_tick`` False, module doc): the one every lockstep harness flies."""
    comp = Companion(cfg, engage_now=engage_now, clock=lambda: emu.time)
    comp.session.read_in_tick = False
    return comp


@dataclass
class Flight:
    emu: Emulator
    companion: Companion
    gcs: MavClient
    topside: MavClient | None = None   # the pilot's QGroundControl (255/190) on the second port
    topside_alive: bool = True         # it heartbeats once a simulated second while True
    #: the topside's joystick: MANUAL_CONTROL (x, y, z, r) at 10 Hz while set, as QGroundControl
    #: sends with a joystick enabled ((0, 0, 500, 0): centred); None: no joystick
    joystick: tuple[int, int, int, int] | None = None
    reports: list[TickReport] = field(default_factory=list)
    thruster_pwm: list[np.ndarray] = field(default_factory=list)   # emulator side, after each step
    times: list[float] = field(default_factory=list)

    @property
    def period(self) -> float:
        return self.companion.cfg.period

    def step(self, n: int = 1) -> TickReport:
        """Advance n control periods; returns the last tick's report."""
        rep = None
        for _ in range(n):
            self._topside_sends()
            rep = self.companion.tick(advance_to_tick(self.emu, self.companion, self.period))
            self.reports.append(rep)
            self.thruster_pwm.append(self.emu.snapshot().thruster_pwm.copy())
            self.times.append(self.emu.time)
        assert rep is not None
        return rep

    def _topside_sends(self) -> None:
        t = self.emu.time
        if self.topside_alive:
            heartbeat_each_second(self.topside, t, self.period)
        if self.joystick is not None and self.topside is not None \
                and int(round(t * 1e6)) // 100_000 != int(round((t + self.period) * 1e6)) // 100_000:
            self.topside.mav.manual_control_send(1, *self.joystick, 0)

    def coast(self, seconds: float) -> None:
        """Advance ``seconds`` with the companion gone (killed: it neither ticks nor reads), the
        topside still sending; the emulator's thrusters are recorded once a period."""
        for _ in range(int(round(seconds / self.period))):
            self._topside_sends()
            for _ in range(int(round(self.period / self.emu.dt))):
                self.emu.advance(self.emu.dt)
            self.thruster_pwm.append(self.emu.snapshot().thruster_pwm.copy())
            self.times.append(self.emu.time)

    def run_until(self, predicate: Any, max_seconds: float) -> TickReport:
        """Step until ``predicate(report)`` holds; raises AssertionError after ``max_seconds``."""
        for _ in range(int(round(max_seconds / self.period))):
            rep = self.step()
            if predicate(rep):
                return rep
        raise AssertionError(f"condition not reached within {max_seconds} s of simulated time "
                             f"(mode {self.companion.supervisor.mode.value})")

    def engage(self, via_mode: bool = True) -> None:
        engage_by_pilot(self, via_mode)

    def position_errors(self) -> np.ndarray:
        return np.array([np.linalg.norm(r.x[:3] - r.x_ref[:3]) for r in self.reports
                         if r.x_ref is not None and r.x is not None])

    def servo_functions(self) -> list[int]:
        return [int(self.emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)]


def engage_by_pilot(f: Any, via_mode: bool = True) -> None:
    """The pilot engages a lockstep flight ``f`` (a :class:`Flight` or a proxied one): arm, select
    GUIDED (unless ``--engage-now`` engages by itself), and the companion is ACTIVE with the motors
    in passthrough (or, with the output script, still on Motor1..8) for 10 ticks."""
    f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    f.gcs.arm()
    if via_mode:
        f.gcs.set_mode(GUIDED)
    f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
    script = f.companion.cfg.output == "script"       # the output script changes no function
    assert [int(f.emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)] == \
        [motor_function(m) if script else passthrough_function(m) for m in range(1, 9)]
    f.step(10)
    assert f.companion.supervisor.mode is Mode.ACTIVE


@contextmanager
def flight(*, engage_now: bool = False, emulator: dict[str, Any] | None = None,
           config: str = "companion.yaml", prepare: bool = True, tuning: dict[str, Any] | None = None,
           **overrides: Any) -> Iterator[Flight]:
    """An emulator (lockstep, loopback, free port), a GCS client (system 250), the topside
    (QGroundControl as 255/190 on a second port, heartbeating each simulated second: the
    companion's ``link.topside: required`` default sees it through the emulator's routing) and
    a companion.

    ``prepare``: build the controller before the link opens, as ``rov-companion run`` does
    (False: the companion builds it beside its loop once connected). ``tuning``: fields of the
    filter's tuning (``estimator.kalman``) to change, e.g. the thrusters' ``actuator_lag`` of
    the emulated vehicle.
    """
    opts = dict(emulator or {})
    opts.setdefault("x0", DEEP_START)
    opts.setdefault("listen", ["tcp:127.0.0.1:0", "tcp:127.0.0.1:0"])
    with running_emulator(lockstep=True, **opts) as emu:
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        cfg = load_companion_config(config, connect=url, **overrides)
        if tuning:
            cfg = dataclasses.replace(cfg, kalman=dataclasses.replace(cfg.kalman or KalmanTuning(), **tuning))
        comp = lockstep_companion(cfg, emu, engage_now=engage_now)
        if prepare:
            comp.prepare()
        with MavClient(emu.ports[0], source_system=250) as gcs:
            topside = MavClient(emu.ports[-1], source_system=255, source_component=190) \
                if len(emu.ports) > 1 else None
            try:
                if topside is not None:
                    sign_like_the_vehicle(topside, opts.get("signing_key"))
                    topside.heartbeat()
                yield Flight(emu, comp, gcs, topside)
            finally:
                comp.link.close()
                if topside is not None:
                    topside.close()
