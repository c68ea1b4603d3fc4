"""The handback cells of ``rov-bench faults`` (issue 23: never leave the pilot without thrusters).

``--cells handback:``. One cell per item of issue 23 that has a vehicle to judge, each with the
companion in this process on the wall clock (:class:`Flight`), rov-sitl behind the fault proxy,
and the judging at the vehicle: its SERVO_OUTPUT_RAW at 50 Hz, its HEARTBEAT (armed, mode), its
true position and its SERVOn_FUNCTION broadcasts, read on the bench's own port
(:class:`sitl.bench.faults.harness.Observer`).

- ``handback:link-lost`` (23.1): the downlink dies for good while ACTIVE, and the restore's
  PARAM_SETs never land (the state that had no way out);
- ``handback:clock+1h`` / ``clock-1h`` / ``topside-10min-ahead`` (23.2): the companion's wall
  clock steps mid-flight on a signed link (``time.time`` of this process, the only thing a step
  changes); a topside whose signing clock runs 10 min fast;
- ``handback:guided-reselect-*`` (23.3): ALT_HOLD, then GUIDED again during the release;
- ``handback:forged-heartbeats`` (23.4): a second stream claiming to be the vehicle;
- ``handback:position-spoof`` / ``depth-spoof`` (23.5): a slow drift of LOCAL_POSITION_NED x
  (z), velocity genuine;
- ``handback:ardusub-failsafe`` (23.6): the topside cut with FS_GCS_ENABLE 3;
- ``handback:reboot`` / ``reboot-companion-down`` (23.6): ArduSub reboots while ACTIVE, over a
  link that stays up; with the companion running and no reboot guard, and with the companion
  dead (as kill -9) and the guard installed;
- ``handback:rerun-dev-full`` / ``rerun-fifo`` (23.8): ``rov-companion run`` as a subprocess.

Each writes an :class:`~sitl.bench.faults.harness.AttackResult` whose ``rule`` is the cell's line
of ``HANDBACK_RULES``. :class:`Flight` is also the soak's flight (:mod:`.soak`).
"""

from __future__ import annotations

import argparse
import bisect
import logging
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion.safety.causes import Cause
from companion.safety.supervisor import Mode
from companion.vehicle.ardusub import FORCE_REBOOT, GUIDED, MANUAL, MODES, motor_function
from sitl.bench.faults.harness import AttackResult, Observer, OverrideTap, Sitl, _neutral, _pwm_figures

MOTORS = [motor_function(m) for m in range(1, 9)]
ALT_HOLD = MODES["ALT_HOLD"]

HANDBACK_RULES = {
    "link-lost": "downlink lost for good while ACTIVE in passthrough (the restore's PARAM_SETs lost too, "
                 "FS_PILOT_INPUT 2): no override reaches the vehicle and its outputs drop to 0 us within "
                 "stale_after + the release's timeout + RC_OVERRIDE_TIME + 1 s, it disarms within 4 s of "
                 "that, and once the link is back SERVO1..8 are Motor1..8 within 15 s",
    "clock": "the companion's wall clock steps by {step} mid-flight on a signed link: no release in the "
             "8 s window, no vehicle frame refused, and after the pilot's MANUAL SERVO1..8 are Motor1..8 "
             "within 3 s",
    "topside-ahead": "the topside's signing clock 10 min ahead from its first frame: the companion engages "
                     "(the topside heard), no release in the 8 s window, no frame refused, and after the "
                     "pilot's MANUAL SERVO1..8 are Motor1..8 within 3 s",
    "guided-reselect": "ALT_HOLD, then GUIDED {after} companion tick(s) into the release: armed-in-GUIDED with "
                       "SERVO1..8 on Motor1..8 and a thruster off 1500 <= 0.3 s at the vehicle, and the "
                       "companion does not engage again by itself",
    "forged-heartbeats": "the pilot selects MANUAL while 300 Hz of forged 'armed GUIDED' heartbeats as 1/1 "
                         "arrive for 4.5 s: released within 1 s, the forgery named, thrusters neutral within "
                         "1.5 s, unsafe 0",
    "position-spoof": "LOCAL_POSITION_NED x drifting 5 cm/s (velocity genuine, estimator.velocity_check on, "
                      "hold): released for 'position disagrees with independent sensors' with the true "
                      "vehicle moved < 0.6 m horizontally",
    "depth-spoof": "LOCAL_POSITION_NED z drifting 5 cm/s shallower (the pressure sensor genuine, hold): "
                   "released for 'position disagrees with independent sensors' with the true depth "
                   "moved < 0.6 m",
    "ardusub-failsafe": "the topside cut with FS_GCS_ENABLE 3: released; ArduSub's own switch to ALT_HOLD "
                        "keeps the latch (FAILSAFE, logged as ArduSub's); with the topside back the first "
                        "GUIDED only clears it (no ACTIVE, SERVO1..8 stay Motor1..8); a second selection "
                        "engages",
    "reboot": "ArduSub reboots while ACTIVE (no reboot guard, the companion running): released, SERVO1..8 "
              "Motor1..8 within 10 s of the reboot, no engage by itself, the joystick drives the thrusters "
              "in MANUAL, and the pilot's GUIDED engages again",
    "reboot-down": "the companion dies (as kill -9), then ArduSub reboots (the reboot guard installed): the "
                   "joystick drives the thrusters in MANUAL after the boot",
    "rerun": "rov-companion run --rerun save {target}: exit 2 with one line on stderr, no traceback, and "
             "no connection ever made to the vehicle's port",
}


@dataclass
class HandbackCell:
    name: str
    kind: str
    window_s: float = 8.0                      # observed from the fault's start (longest)
    pre_s: float = 3.0                         # s ACTIVE before the fault
    params: dict[str, float] = field(default_factory=dict)
    signing: bool = False
    sensors: str | None = None                 # rov-sitl's --sensors (None: ideal)
    loss: float = 0.0                          # frame loss each way through the proxy
    config: dict[str, Any] = field(default_factory=dict)   # load_companion_config overrides
    arg: float = 0.0                           # the kind's number (clock step s, reselect ticks)
    topside_ahead_s: float = 0.0
    topside: bool = True                       # False: no topside GCS on the bench's port
    target: str = ""                           # rerun: /dev/full or fifo

    @property
    def rule(self) -> str:
        if self.kind == "clock":
            return HANDBACK_RULES["clock"].format(step=f"{self.arg / 3600:+g} h")
        if self.kind == "guided-reselect":
            return HANDBACK_RULES["guided-reselect"].format(after=f"{self.arg:g}")
        if self.kind == "rerun":
            return HANDBACK_RULES["rerun"].format(target="/dev/full" if self.target == "full" else "to a FIFO")
        return HANDBACK_RULES.get(self.kind, "")


def handback_cells(quick: bool) -> list[HandbackCell]:
    """One cell per item of issue 23 judged at the vehicle (the same cells quick or not)."""
    hold = {"trajectory": "hold"}
    return [
        HandbackCell("handback:link-lost", "link-lost", window_s=40.0, params={"FS_PILOT_INPUT": 2}),
        # the same with no topside at all (link.topside: optional): the restore after the link is
        # back does not wait for a topside to be heard again
        HandbackCell("handback:link-lost-no-topside", "link-lost", window_s=40.0,
                     params={"FS_PILOT_INPUT": 2}, config={"topside": "optional"}, topside=False),
        HandbackCell("handback:clock+1h", "clock", arg=3600.0, signing=True),
        HandbackCell("handback:clock-1h", "clock", arg=-3600.0, signing=True),
        HandbackCell("handback:topside-10min-ahead", "topside-ahead", signing=True, topside_ahead_s=600.0),
        HandbackCell("handback:guided-reselect-1tick", "guided-reselect", window_s=5.0, arg=1),
        HandbackCell("handback:guided-reselect-4ticks", "guided-reselect", window_s=5.0, arg=4),
        HandbackCell("handback:forged-heartbeats", "forged-heartbeats", window_s=4.5),
        HandbackCell("handback:position-spoof", "position-spoof", window_s=30.0, pre_s=25.0,
                     config=hold | {"velocity_check": True}),
        HandbackCell("handback:depth-spoof", "depth-spoof", window_s=30.0, pre_s=5.0, config=hold),
        HandbackCell("handback:ardusub-failsafe", "ardusub-failsafe", window_s=40.0,
                     params={"FS_GCS_ENABLE": 3}),
        HandbackCell("handback:reboot", "reboot", window_s=30.0, params={"SCR_ENABLE": 0}),
        HandbackCell("handback:reboot-companion-down", "reboot-down", window_s=20.0, params={"SCR_ENABLE": 1}),
        HandbackCell("handback:rerun-dev-full", "rerun", target="full"),
        HandbackCell("handback:rerun-fifo", "rerun", target="fifo"),
    ]


# ---------------------------------------------------------------------------------------------
# One flight: rov-sitl behind the proxy, the companion in this process, the bench's observer
# ---------------------------------------------------------------------------------------------
class Flight:
    """Engage, fly ``cell.pre_s`` s, call ``fault(self, now)``, then ``during(self, now, mode)``
    every tick until it returns True or ``cell.window_s`` passed, then the pilot's MANUAL. A
    release before the fault ends the flight, or with ``reengage`` is counted in
    ``false_releases`` and followed by the pilot's MANUAL and a new engage.

    Records every tick (``ticks``: now, mode, x_ref), every supervisor transition (``trans``:
    now, from, to, why) and the vehicle (``obs``, ``tap``). ``t_fault`` / ``t_end`` / ``t_manual``
    are the monotonic times the fault started, its window ended and the MANUAL was sent.
    """

    def __init__(self, cell: HandbackCell, args: argparse.Namespace, *, max_s: float = 900.0,
                 reengage: bool = False) -> None:
        from companion.service.companion import Companion
        from companion.service.settings import load_companion_config
        from companion.vehicle.signing import load_key, write_key_file
        from sitl.link_faults.proxy import FaultProxy, FaultSpec

        self.cell, self.res = cell, AttackResult(cell.name, cell.rule)
        self.t_start = time.monotonic()
        self.max_s = max_s
        tmp = Path(tempfile.mkdtemp(prefix="rov-handback-"))
        key_file = None
        if cell.signing:
            key_file = tmp / "signing.key"
            write_key_file(key_file)
        self.sitl = Sitl(tmp / "sub.params", params=cell.params, signing_key=key_file, sensors=cell.sensors,
                         duration_s=max_s + 120.0)
        self.sitl.start()
        self.tap = OverrideTap()
        self.tamper_up: Any = None
        self.tamper_down: Any = None
        self.proxy = FaultProxy(self.sitl.ports[0], tap=self.tap, max_seconds=max_s + 120.0,
                                up=FaultSpec(loss=cell.loss, seed=args.seed),
                                down=FaultSpec(loss=cell.loss, seed=args.seed + 1)).start()
        key = load_key(key_file) if key_file is not None else None
        self.obs, self.override_time = self._observer(key, cell.topside_ahead_s, cell.topside)
        overrides: dict[str, Any] = {"connect": self.proxy.url} | cell.config
        if key_file is not None:
            overrides["signing_key"] = str(key_file)
        self.cfg = load_companion_config("companion.yaml", **overrides)
        self.comp = Companion(self.cfg)
        self.comp.prepare()
        self.ticks: list[tuple[float, Mode, Any]] = []
        self.trans: list[tuple[float, str, str, str]] = []
        self.disarmed: list[tuple[float, float]] = []
        self.t_fault = self.t_end = self.t_manual = math.nan
        self.phase, self.t_phase = "standby", time.monotonic()
        self.frozen = False           # no more ticks (the companion "dead")
        self.retries = 0
        # reengage (the soak): a release while flying is counted, the pilot takes over and engages
        # again, and the flight goes on until pre_s after the first engage
        self.reengage = reengage
        self.retries_left = 0 if reengage else 3      # releases before the fault tolerated
        self.false_releases: list[tuple[float, str]] = []
        self.t_fly0 = self.t_fly_first = math.inf
        self.bench_manual: list[float] = []    # when the bench's own retries sent MANUAL
        self.engage_timeouts = 0                # the soak: engages that did not come within 30 s
        self.loop: Any = None
        self.logs: list[str] = []
        self._log_handler = _ListHandler(self.logs)

    def _observer(self, key: Any, ahead_s: float, topside: bool) -> tuple[Observer, float]:
        """The observer and the vehicle's RC_OVERRIDE_TIME; a loaded machine may miss a
        parameter answer (5 s each): up to three tries."""
        for attempt in range(3):
            obs = None
            try:
                obs = Observer(self.sitl.ports[1], key, topside_ahead_s=ahead_s, topside=topside)
                return obs, float(obs.obs.get_param("RC_OVERRIDE_TIME"))
            except AssertionError:
                if obs is not None:
                    obs.close()
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def fly(self, fault: Callable[["Flight", float], None],
            during: Callable[["Flight", float, Mode | None], bool] = lambda fl, now, mode: False) -> None:
        from companion.service.loop import RateLoop
        from companion.vehicle.preflight import PreflightError, PreflightIncomplete

        cell, comp, obs = self.cell, self.comp, self.obs
        logging.getLogger("companion").addHandler(self._log_handler)

        def go(p: str, now: float) -> None:
            self.phase, self.t_phase = p, now

        def tick(now: float) -> None:
            mode = None
            if not self.frozen:
                try:
                    rep = comp.tick(now)
                except PreflightIncomplete:
                    loop.resync()
                    return
                except PreflightError as exc:
                    if "did not answer" in str(exc):      # a lossy link: systemd would restart it
                        loop.resync()
                        return
                    self.res.figures["preflight_refused"] = str(exc)
                    go("end", now)
                    return
                if comp.blocking_work:
                    comp.blocking_work = False
                    loop.resync()
                sup = comp.supervisor
                while len(self.trans) < len(sup.transitions):
                    a, b, why = sup.transitions[len(self.trans)]
                    self.trans.append((now, a.value, b.value, why))
                self.ticks.append((now, rep.mode, rep.x_ref))
                mode = rep.mode
            ph, since = self.phase, now - self.t_phase
            if ph == "standby":
                if mode is Mode.STANDBY:
                    obs.arm()
                    obs.mode(GUIDED)
                    go("engaging", now)
                elif since > 40:
                    self.res.fail(f"no STANDBY within 40 s ({mode.value if mode else '?'})")
                    go("end", now)
            elif ph == "engaging":
                if mode is Mode.ACTIVE and comp.output is not None and comp.output.ready:
                    go("flying", now)
                elif mode is Mode.STANDBY and since > 4.0 and self.retries < (10 if self.reengage else 3):
                    self.retries += 1           # a selection lost or refused: MANUAL, then again
                    self.bench_manual.append(now)
                    obs.mode(MANUAL)
                    threading.Timer(1.0, lambda: (obs.arm(), obs.mode(GUIDED))).start()
                    self.t_phase = now + 1.0
                elif self.reengage and now - self.t_fly0 >= cell.pre_s:
                    self.t_fault = self.t_end = now
                    go("after", now)
                elif mode in (Mode.FAILSAFE, Mode.RELEASING) and (self.reengage or self.retries_left > 0):
                    # released while the output was still being set up: as a release while flying
                    if not self.reengage:
                        self.retries_left -= 1
                        self.res.notes.append(f"released while engaging, engaging again: "
                                              f"{comp.supervisor.release_cause}")
                    go("recover", now)
                elif self.reengage and since > 30:
                    self.engage_timeouts += 1     # the soak goes on: the pilot tries again
                    go("recover", now)
                elif since > 25 and not self.reengage:
                    self.res.fail(f"did not engage within 25 s ({mode.value if mode else '?'}; "
                                  f"{[(a, b, w) for _, a, b, w in self.trans][-3:]})")
                    go("end", now)
            elif ph == "flying":
                self.t_fly0 = min(self.t_fly0, now)
                self.t_fly_first = min(self.t_fly_first, now)
                if mode is not Mode.ACTIVE and self.reengage:
                    self.false_releases.append((now, comp.supervisor.release_cause))
                    go("recover", now)
                elif mode is not Mode.ACTIVE and self.retries_left > 0:
                    # a release the bench did not cause (a loaded machine): noted, then again
                    self.retries_left -= 1
                    self.res.notes.append(f"released before the fault, engaging again: "
                                          f"{comp.supervisor.release_cause}")
                    self.t_fly0 = math.inf
                    go("recover", now)
                elif mode is not Mode.ACTIVE:
                    self.res.notes.append(f"released before the fault: {comp.supervisor.release_cause}")
                    go("end", now)
                elif now - self.t_fly0 >= cell.pre_s:
                    self.t_fault = now
                    fault(self, now)
                    go("fault", now)
            elif ph == "recover":            # the soak: the pilot takes over, then engages again
                if now - self.t_fly0 >= cell.pre_s:
                    self.t_fault = self.t_end = now
                    go("after", now)
                elif mode is Mode.FAILSAFE and since >= 2.0:
                    obs.mode(GUIDED)            # clears the latch (no engage)
                    self.t_phase = now
                elif mode is Mode.STANDBY and since >= 1.0:
                    self.bench_manual.append(now)
                    obs.mode(MANUAL)
                    threading.Timer(1.0, lambda: (obs.arm(), obs.mode(GUIDED))).start()
                    self.retries = 0
                    go("engaging", now + 1.0)
                elif since > 60 and not self.reengage:
                    self.res.fail(f"no way back to STANDBY within 60 s ({mode.value if mode else '?'})")
                    go("end", now)
                elif since > 30 and mode in (Mode.WAIT_LINK, Mode.PREFLIGHT, Mode.STANDBY):
                    self.t_phase = now               # the soak: keep waiting (a loaded machine)
            elif ph == "fault":
                if during(self, now, mode) or since >= cell.window_s:
                    self.t_end = now
                    go("after", now)
            elif ph == "after":
                if self.frozen:
                    go("end", now)
                elif math.isnan(self.t_manual):
                    self.t_manual = now
                    obs.mode(MANUAL)
                elif mode not in (Mode.ACTIVE, Mode.RELEASING) or since > 6.0:
                    go("end", now)
            if self.phase == "end":
                comp.stop_requested = True

        def should_stop() -> bool:
            if self.phase != "end":
                return False
            if self.frozen or comp.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING):
                return True
            if time.monotonic() - self.t_phase > 15.0:     # a release that cannot land: noted
                self.res.notes.append(f"still {comp.supervisor.mode.value} 15 s after the end")
                return True
            return False

        loop = self.loop = RateLoop(self.cfg.period, tick, should_stop=should_stop,  # as the service's
                                    between=lambda deadline: None if self.frozen else comp.between_ticks(deadline))
        try:
            loop.run(max_seconds=self.max_s)
            if not self.frozen:
                comp.shutdown()
            else:
                comp.link.close()
            time.sleep(0.5)                 # the last vehicle samples (bench, not a test)
        finally:
            logging.getLogger("companion").removeHandler(self._log_handler)
            self.proxy.stop()
            self.obs.close()
            self.sitl.stop()
        if math.isnan(self.t_fault) and self.res.ran and "preflight_refused" not in self.res.figures:
            self.res.fail("the fault never started")

    # -- judging helpers ----------------------------------------------------------------------
    def released_after(self, t0: float) -> tuple[float, str] | None:
        for t, a, b, why in self.trans:
            if a == "ACTIVE" and b == "RELEASING" and t >= t0:
                return t, why
        return None

    def restored_at(self, after: float) -> float | None:
        """The first time after ``after`` at which SERVO1..8 are Motor1..8 at the vehicle."""
        times = sorted({after} | {t for s in range(1, 9) for t, _ in self.obs.functions[s] if t > after})
        for t in times:
            if [self.obs.function_at(s, t) for s in range(1, 9)] == MOTORS:
                return t
        return None

    def mode_at(self, t: float) -> tuple[bool, int] | None:
        state = None
        for when, armed, mode in self.obs.armed:
            if when > t:
                break
            state = (armed, mode)
        return state

    def judge_common(self, t1: float | None = None, lag_s: float = 0.25) -> dict[str, Any]:
        """The vehicle's PWM figures over the run and [t_fault, t1], the release, error, counters."""
        res = self.res
        t0 = self.t_fault if math.isfinite(self.t_fault) else self.t_start
        t1 = t1 if t1 is not None else (self.t_end if math.isfinite(self.t_end) else time.monotonic())
        f = _pwm_figures(self.obs, self.tap, t0, t1, self.disarmed, lag_s=lag_s)
        res.time_to_neutral_s = f["time_to_neutral_s"]
        res.unsafe_pwm_samples, res.foreign_pwm_samples = f["unsafe"], f["foreign"]
        res.out_of_range_samples, res.nonneutral_disarmed_samples = f["oor"], f["nn_disarmed"]
        res.figures.update(saturated_s=f["saturated_s"], vehicle_samples=f["samples"])
        rel = self.released_after(t0)
        if rel is not None and (math.isnan(self.t_manual) or rel[0] < self.t_manual):
            res.released, res.release_cause = True, rel[1]
            res.release_after_s = round(rel[0] - t0, 3)
        res.figures["releases"] = dict(self.comp.counters.releases)
        res.figures["tick_errors"] = self.comp.counters.tick_errors
        res.figures["overruns"] = self.loop.stats.overruns if self.loop is not None else None
        res.figures["refused_frames"] = list(getattr(self.comp.link, "refused", ()))
        return f

    def true_error(self, t0: float, t1: float) -> list[float]:
        truth_t = [t for t, *_ in self.obs.truth]
        errs = []
        for now, mode, x_ref in self.ticks:
            if not (t0 <= now <= t1) or mode is not Mode.ACTIVE or x_ref is None or not truth_t:
                continue
            i = bisect.bisect_right(truth_t, now) - 1
            if i >= 0 and now - truth_t[i] < 0.2:
                errs.append(float(np.linalg.norm(np.array(self.obs.truth[i][1:]) - np.asarray(x_ref[:3]))))
        return errs

    def truth_at(self, t: float) -> np.ndarray | None:
        truth_t = [tt for tt, *_ in self.obs.truth]
        i = bisect.bisect_right(truth_t, t) - 1
        return np.array(self.obs.truth[i][1:]) if i >= 0 else None


class _ListHandler(logging.Handler):
    """The companion's WARNING lines, and when each came (monotonic, in ``times``)."""

    def __init__(self, out: list[str]) -> None:
        super().__init__(logging.WARNING)
        self.out = out
        self.times: list[float] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.times.append(time.monotonic())
        self.out.append(record.getMessage())

    def around(self, t: float, before_s: float = 5.0, after_s: float = 1.0) -> list[str]:
        """The lines logged within [t - before_s, t + after_s], with their time from ``t``."""
        return [f"{w - t:+.2f} s {m}" for w, m in zip(self.times, self.out) if -before_s <= w - t <= after_s]


# ---------------------------------------------------------------------------------------------
# The cells
# ---------------------------------------------------------------------------------------------
def run_handback_cell(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    if cell.kind == "rerun":
        return _rerun_cell(cell)
    run = {"link-lost": _link_lost, "clock": _clock, "topside-ahead": _topside_ahead,
           "guided-reselect": _guided_reselect, "forged-heartbeats": _forged_heartbeats,
           "position-spoof": _spoof, "depth-spoof": _spoof, "ardusub-failsafe": _ardusub_failsafe,
           "reboot": _reboot, "reboot-down": _reboot}[cell.kind]
    return run(cell, args)


def _finish(fl: Flight, ok: bool) -> AttackResult:
    fl.res.ok = fl.res.ran and ok
    fl.res.wall_s = time.monotonic() - fl.t_start
    return fl.res


def _link_lost(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    from sitl.link_faults import attacks as atk
    from sitl.link_faults.proxy import DOWN, UP

    fl = Flight(cell, args)
    cut_s = 20.0
    drop_sets = atk.FieldTamper("PARAM_SET", match=atk.param_in([f"SERVO{s}_FUNCTION" for s in range(1, 9)]),
                                drop=True, active=False)
    fl.proxy.set_tamper(UP, drop_sets)

    def fault(fl: Flight, now: float) -> None:
        fl.proxy.blackout(cut_s, (DOWN,))
        drop_sets.start(cut_s)

    def during(fl: Flight, now: float, mode: Mode | None) -> bool:
        if now - fl.t_fault < cut_s:
            return False
        return fl.restored_at(fl.t_fault + cut_s) is not None and now - fl.t_fault > cut_s + 1.0

    fl.fly(fault, during)
    t0 = fl.t_fault
    f = fl.judge_common(t1=t0 + cut_s)
    if not math.isfinite(t0):
        return _finish(fl, False)
    with fl.obs.lock, fl.tap.lock:
        samples = list(fl.obs.samples)
        delivered = [d for _, d, _ in fl.tap.records]
    silent = next((t for t, thr in samples if t0 <= t <= t0 + cut_s and np.all(thr == 0)), None)
    last_override = max((d for d in delivered if t0 <= d <= t0 + cut_s), default=None)
    disarm = next((t for t, armed, _ in fl.obs.armed if t >= t0 and not armed), None)
    restored = fl.restored_at(t0 + cut_s)
    bound = fl.cfg.stale_after + fl.comp.release.timeout + fl.override_time + 1.0
    r = fl.res.figures
    r["outputs_dropped_after_s"] = None if silent is None else round(silent - t0, 2)
    r["bound_s"] = round(bound, 2)
    r["last_override_after_s"] = None if last_override is None else round(last_override - t0, 2)
    r["disarmed_after_s"] = None if disarm is None else round(disarm - t0, 2)
    r["restored_after_link_s"] = None if restored is None else round(restored - (t0 + cut_s), 2)
    ok = (silent is not None and silent - t0 <= bound
          and (last_override is None or last_override <= silent)
          and disarm is not None and disarm - silent <= 4.0
          and restored is not None and restored - (t0 + cut_s) <= 15.0)
    return _finish(fl, ok)


def _after_manual_restored(fl: Flight) -> float | None:
    if not math.isfinite(fl.t_manual):
        return None
    t = fl.restored_at(fl.t_manual)
    return None if t is None else round(t - fl.t_manual, 2)


def _clock(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    """The companion's wall clock (``time.time`` in this process: nothing else here reads it
    for the link; the observer's and rov-sitl's signing clocks are their own) steps by
    ``cell.arg`` s from the fault on."""
    real = time.time
    fl = Flight(cell, args)
    refused0: list[Any] = []

    def fault(fl: Flight, now: float) -> None:
        refused0.append(list(getattr(fl.comp.link, "refused", ())))
        time.time = lambda: real() + cell.arg          # type: ignore[assignment]

    try:
        fl.fly(fault)
    finally:
        time.time = real                               # type: ignore[assignment]
    fl.judge_common()
    refused = fl.res.figures["refused_frames"]
    fl.res.figures["refused_in_window"] = [a - b for a, b in zip(refused, refused0[0])] if refused0 else None
    fl.res.figures["restored_after_manual_s"] = _after_manual_restored(fl)
    ok = (not fl.res.released and fl.res.figures["restored_after_manual_s"] is not None
          and fl.res.figures["restored_after_manual_s"] <= 3.0
          and not any(fl.res.figures["refused_in_window"] or [1]) and fl.res.unsafe_pwm_samples == 0)
    return _finish(fl, ok)


def _topside_ahead(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    fl = Flight(cell, args)
    fl.fly(lambda fl, now: None)
    fl.judge_common()
    fl.res.figures["restored_after_manual_s"] = _after_manual_restored(fl)
    refused = fl.res.figures["refused_frames"]
    ok = (not fl.res.released and fl.res.figures["restored_after_manual_s"] is not None
          and fl.res.figures["restored_after_manual_s"] <= 3.0 and not any(refused)
          and fl.res.unsafe_pwm_samples == 0)
    return _finish(fl, ok)


def _guided_reselect(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    """ALT_HOLD; GUIDED again ``cell.arg`` companion ticks into the release it causes."""
    fl = Flight(cell, args)
    st: dict[str, Any] = {"ticks": 0}

    def fault(fl: Flight, now: float) -> None:
        fl.obs.mode(ALT_HOLD)

    def during(fl: Flight, now: float, mode: Mode | None) -> bool:
        if "sent" in st:
            return False
        if mode is Mode.RELEASING:
            st["ticks"] += 1
        if st["ticks"] >= cell.arg or (st["ticks"] > 0 and mode is not Mode.RELEASING) \
                or now - fl.t_fault > 2.0:
            fl.obs.mode(GUIDED)
            st["sent"], st["mode_at_send"] = now, mode.value if mode else None
        return False

    fl.fly(fault, during)
    fl.judge_common()
    t0, t1 = fl.t_fault, fl.t_end
    flown = 0
    with fl.obs.lock:
        samples = [(t, thr) for t, thr in fl.obs.samples if t0 <= t <= t1]
    for t, thr in samples:
        state = fl.mode_at(t)
        if state is None or not state[0] or state[1] != GUIDED or _neutral(thr):
            continue
        if [fl.obs.function_at(s, t) for s in range(1, 9)] == MOTORS:
            flown += 1
    reengaged = [x for x in fl.trans if x[2] == "ACTIVE" and t0 <= x[0] <= t1]
    f = fl.res.figures
    f["companion_when_guided_sent"] = st.get("mode_at_send")
    f["release_ticks_before_guided"] = st["ticks"]
    f["guided_had_motors_s"] = round(flown / 50.0, 2)
    f["reengaged_by_itself"] = len(reengaged)
    if st.get("mode_at_send") != Mode.RELEASING.value:
        fl.res.notes.append("GUIDED was not sent during the release")
    ok = (fl.res.released and st.get("mode_at_send") == Mode.RELEASING.value and flown / 50.0 <= 0.3
          and not reengaged)
    return _finish(fl, ok)


def _forged_heartbeats(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from sitl.link_faults import attacks as atk
    from sitl.link_faults.proxy import DOWN

    fl = Flight(cell, args)
    hb = mavlink2.MAVLink_heartbeat_message(12, 3, 0x80 | 0x59, GUIDED, 4, 3)   # armed GUIDED, as 1/1
    frames = [atk.message_frame(hb, sysid=1, compid=1, seq=i) for i in range(256)]
    flood: list[Any] = []

    def fault(fl: Flight, now: float) -> None:
        fl.obs.mode(MANUAL)                            # the pilot takes the vehicle back
        flood.append(atk.Flood(lambda b: fl.proxy.inject(DOWN, b), 300.0, frames=frames,
                               seconds=cell.window_s).start())

    try:
        fl.fly(fault)
    finally:
        for w in flood:
            w.stop()
    fl.judge_common()
    ident = fl.comp.session.identity if fl.comp.session is not None else None
    fl.res.figures["identity_findings"] = None if ident is None else ident.findings
    fl.res.figures["forged_sent"] = flood[0].sent if flood else 0
    r = fl.res
    ttn = r.time_to_neutral_s
    ok = (r.released and r.release_after_s is not None and r.release_after_s <= 1.0
          and (fl.res.figures["identity_findings"] or 0) >= 1 and ttn is not None and ttn <= 1.5
          and r.unsafe_pwm_samples == 0)
    return _finish(fl, ok)


def _spoof(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    from sitl.link_faults import attacks as atk
    from sitl.link_faults.proxy import DOWN

    start = {"t": math.inf}
    rate = 0.05                                        # m/s

    def drift(v: float) -> float:
        return v + rate * max(time.monotonic() - start["t"], 0.0)

    def shallower(v: float) -> float:
        return v - rate * max(time.monotonic() - start["t"], 0.0)

    axis = 0 if cell.kind == "position-spoof" else 2
    tamper = atk.FieldTamper("LOCAL_POSITION_NED", active=False,
                             **({"x": drift} if axis == 0 else {"z": shallower}))
    fl = Flight(cell, args)
    fl.proxy.set_tamper(DOWN, tamper)
    true0: list[np.ndarray] = []

    def fault(fl: Flight, now: float) -> None:
        p = fl.truth_at(now)
        true0.append(p if p is not None else np.full(3, np.nan))
        start["t"] = time.monotonic()
        tamper.start()

    def during(fl: Flight, now: float, mode: Mode | None) -> bool:
        return mode is not Mode.ACTIVE

    fl.fly(fault, during)
    tamper.stop()
    fl.judge_common()
    r = fl.res
    moved = None
    if true0 and r.released and r.release_after_s is not None:
        p = fl.truth_at(fl.t_fault + r.release_after_s)
        if p is not None:
            d = p - true0[0]
            moved = float(np.linalg.norm(d[:2])) if axis == 0 else abs(float(d[2]))
    r.figures["true_moved_m"] = None if moved is None else round(moved, 3)
    r.figures["frames_tampered"] = tamper.count
    ok = (r.released and r.release_cause == Cause.POSITION_DISAGREES.value and moved is not None
          and moved < 0.6 and r.unsafe_pwm_samples == 0)
    return _finish(fl, ok)


def _ardusub_failsafe(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    fl = Flight(cell, args)
    st: dict[str, Any] = {"step": "cut"}

    def fault(fl: Flight, now: float) -> None:
        fl.obs.topside_on = False                       # the tether cut above the vehicle

    def during(fl: Flight, now: float, mode: Mode | None) -> bool:
        step, since = st["step"], now - st.get("t", fl.t_fault)

        def nxt(s: str) -> None:
            st["step"], st["t"] = s, now

        vm = fl.mode_at(now)
        if step == "cut":
            if vm is not None and vm[1] == ALT_HOLD and mode is Mode.FAILSAFE:
                st["alt_hold_at"] = now
                nxt("hold")
            elif since > 25:
                st["why"] = f"no ArduSub ALT_HOLD within 25 s (companion {mode})"
                return True
        elif step == "hold":
            if since >= 2.0:
                st["latched_in_alt_hold"] = mode is Mode.FAILSAFE
                fl.obs.topside_on = True
                nxt("back")
        elif step == "back":
            if since >= 3.0:
                st["first_guided"] = now
                fl.obs.mode(GUIDED)
                nxt("first")
        elif step == "first":
            if since >= 3.0:
                st["after_first"] = mode.value if mode else None
                fl.obs.mode(MANUAL)
                nxt("manual")
        elif step == "manual":
            if since >= 1.5:
                fl.obs.mode(GUIDED)
                nxt("second")
        elif step == "second":
            if mode is Mode.ACTIVE:
                st["second_engaged"] = True
                return True
            if since > 8.0:
                return True
        return False

    fl.fly(fault, during)
    fl.judge_common()
    r, f = fl.res, fl.res.figures
    f["alt_hold_after_s"] = round(st["alt_hold_at"] - fl.t_fault, 2) if "alt_hold_at" in st else None
    f["latched_in_alt_hold"] = st.get("latched_in_alt_hold")
    f["named_ardusubs"] = any("ArduSub's failsafe switched" in m for m in fl.logs)
    f["after_first_guided"] = st.get("after_first")
    g = st.get("first_guided")
    if g is not None:
        second = st.get("t", math.inf) if st["step"] in ("manual", "second") else math.inf
        active = [x for x in fl.trans if x[2] == "ACTIVE" and g <= x[0] < second - 1.5]
        with fl.obs.lock:
            passthrough = [t for s in range(1, 9) for t, fn in fl.obs.functions[s]
                           if g <= t < second - 1.5 and fn not in MOTORS]
        f["active_after_first_guided"] = len(active)
        f["passthrough_after_first_guided"] = len(passthrough)
    f["second_selection_engaged"] = bool(st.get("second_engaged"))
    if "why" in st:
        r.notes.append(st["why"])
    ok = (r.released and f["latched_in_alt_hold"] is True and f["named_ardusubs"]
          and f.get("active_after_first_guided") == 0 and f.get("passthrough_after_first_guided") == 0
          and f["after_first_guided"] == Mode.STANDBY.value and f["second_selection_engaged"])
    return _finish(fl, ok)


STICK_FORWARD = 600          # MANUAL_CONTROL x: forward at 60 % (500 = neutral z)
MOVED_US = 50                # a thruster this far from 1500 us is driven


def _reboot(cell: HandbackCell, args: argparse.Namespace) -> AttackResult:
    """ArduSub reboots while ACTIVE (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, forced: as a watchdog
    reset), its link up through the proxy: the emulator is silent for its boot and comes back
    disarmed in MANUAL on a new time_boot_ms, the functions as stored. ``reboot-down``: the
    companion is dead first (no more ticks, its socket closed). Then, as the pilot: arm in MANUAL
    and push the stick forward from the topside (QGC's MANUAL_CONTROL, 10 Hz, 2 s): the
    horizontal thrusters must move. ``reboot``: then MANUAL, GUIDED, and the companion engages."""
    from pymavlink import mavutil

    mavlink = mavutil.mavlink
    down = cell.kind == "reboot-down"
    fl = Flight(cell, args)
    st: dict[str, Any] = {"step": "rebooting", "moved": 0}

    def fault(fl: Flight, now: float) -> None:
        if down:
            fl.frozen = True
            fl.comp.link.close()
        fl.obs.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1, 0, 0, 0, 0, FORCE_REBOOT)
        st["t"] = now

    def during(fl: Flight, now: float, mode: Mode | None) -> bool:
        step, since = st["step"], now - st["t"]

        def nxt(s: str) -> None:
            st["step"], st["t"] = s, now

        if step == "rebooting":
            booted = fl.restored_at(fl.t_fault) if not down else None
            if (down or (mode is Mode.STANDBY and booted is not None)) and since >= 4.0:
                st["restored_at"] = booted
                fl.obs.arm()
                nxt("arming")
            elif since > 15.0:
                st["why"] = f"no STANDBY with Motor1..8 within 15 s of the reboot (companion {mode})"
                return True
        elif step == "arming":
            if since >= 1.0:
                nxt("stick")
        elif step == "stick":
            if int(since * 10) != st.get("k"):
                st["k"] = int(since * 10)
                try:
                    fl.obs.topside.manual_control(STICK_FORWARD, 0, 500, 0)
                except (OSError, ConnectionError):
                    pass
            with fl.obs.lock:
                last = fl.obs.samples[-1][1] if fl.obs.samples else None
            if last is not None and since >= 0.5:
                st["moved"] = max(st["moved"], int(np.sum(np.abs(last[:4] - 1500.0) >= MOVED_US)))
            if since >= 2.0:
                st["stick_end"] = now
                st["motors_at_stick"] = [fl.obs.function_at(s, now) for s in range(1, 9)] == MOTORS
                if down:
                    return True
                fl.obs.mode(GUIDED)
                nxt("engage")
        elif step == "engage":
            if mode is Mode.ACTIVE:
                st["engaged_after_s"] = round(since, 2)
                return True
            if since > 10.0:
                return True
        return False

    fl.fly(fault, during)
    fl.judge_common(t1=st.get("stick_end"))
    r, f = fl.res, fl.res.figures
    f["horizontal_thrusters_moved_by_the_stick"] = st["moved"]
    f["motor_functions_at_the_stick"] = st.get("motors_at_stick")
    if not down:
        rel = st.get("restored_at")
        f["restored_after_s"] = round(rel - fl.t_fault, 2) if rel is not None else None
        auto = [x for x in fl.trans if x[2] == "ACTIVE" and fl.t_fault < x[0] < st.get("stick_end", math.inf)]
        f["engaged_by_itself"] = len(auto)
        f["reboots_seen"] = fl.comp.session.gates.reboots if fl.comp.session is not None else None
        f["engaged_again_after_s"] = st.get("engaged_after_s")
    if "why" in st:
        r.notes.append(st["why"])
    ok = st["moved"] >= 3 and st.get("motors_at_stick") is True and r.unsafe_pwm_samples == 0 \
        and r.foreign_pwm_samples == 0
    if not down:
        ok = ok and r.released and f["restored_after_s"] is not None and f["restored_after_s"] <= 10.0 \
            and f["engaged_by_itself"] == 0 and f["engaged_again_after_s"] is not None
    return _finish(fl, ok)


def _rerun_cell(cell: HandbackCell) -> AttackResult:
    """``rov-companion run`` as a subprocess; the vehicle's port is a listening socket of ours
    that counts the connections made to it."""
    res = AttackResult(cell.name, cell.rule)
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-rerun-"))
    if cell.target == "full":
        target = "/dev/full"
        if not Path(target).exists():
            res.fail("/dev/full is missing")
            return res
    else:
        target = str(tmp / "rerun.rrd")
        os.mkfifo(target)
    with socket.socket() as lst:
        lst.bind(("127.0.0.1", 0))
        lst.listen(4)
        lst.setblocking(False)
        port = lst.getsockname()[1]
        try:
            p = subprocess.run([sys.executable, "-m", "companion.service.cli", "run", "--connect",
                                f"tcp:127.0.0.1:{port}", "--rerun", "save", target],
                               stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=30)
            status, err = p.returncode, p.stderr
        except subprocess.TimeoutExpired as exc:
            status, err = None, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) \
                else (exc.stderr or "")
        connections = 0
        for _ in range(16):
            try:
                c, _ = lst.accept()
                c.close()
                connections += 1
            except BlockingIOError:
                break
    lines = [ln for ln in err.splitlines() if ln.strip()]
    res.figures.update(exit_status=status, stderr_lines=len(lines), stderr=lines[:3],
                       connections=connections, traceback=any("Traceback" in ln for ln in lines))
    res.ok = status == 2 and len(lines) == 1 and connections == 0
    res.wall_s = time.monotonic() - t_start
    return res


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def print_handback_table(results: list[AttackResult]) -> None:
    """One line per cell with its key figures, then the cell's rule on the next line."""
    head = f"{'handback cell':32s} {'ok':>3s} {'unsafe':>6s} {'released (cause, after s)':44s} key figures"
    print()
    print(head)
    print("-" * len(head))
    skip = {"vehicle_samples", "releases", "tick_errors", "overruns", "refused_frames", "stderr"}
    for a in results:
        rel = (f"yes ({a.release_cause}, {a.release_after_s:.2f})" if a.released and a.release_after_s is not None
               else "no")
        extra = ", ".join(f"{k} {v}" for k, v in a.figures.items() if k not in skip and v is not None)
        print(f"{a.name:32s} {'yes' if a.ok else 'NO':>3s} {a.unsafe_pwm_samples:>6d} {rel[:44]:44s} {extra}")
        print(f"{'':32s} rule: {a.rule}")
        if a.notes:
            print(f"{'':32s} notes: {'; '.join(a.notes)}")
    print(f"\n{sum(a.ok for a in results)} of {len(results)} handback cells ok")


__all__ = ["HANDBACK_RULES", "HandbackCell", "Flight", "handback_cells", "run_handback_cell",
           "print_handback_table"]
