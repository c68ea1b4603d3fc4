"""The link-fault cells of ``rov-bench faults`` (the vehicle and the judging: :mod:`.harness`).

Cells: frame loss 0/5/10/20 % x added delay 0/50/100 ms (jitter = delay / 5, both directions),
a 2 s blackout, an emulator restart (parameters kept, as on a vehicle), a companion kill -9, and
a link that degrades mid-flight (issue 23, item 7; :func:`run_degrade_cell`): delay growing
50 -> 300 ms each way within 1 s, a step of +150 ms each way, jitter U(0, 100 ms) each way,
bursts of loss (0.2 s and 0.5 s blackouts every 3 s), judged at the vehicle by its
SERVO_OUTPUT_RAW and its true attitude (ATTITUDE on the bench's own port: roll and pitch within
0.5 rad) by the rule of each pattern in ``DEGRADE_RULES``.
The companion runs in this process on the wall clock (``RateLoop``), except for the kill -9 cell
where ``rov-companion run`` is a subprocess, killed and restarted as systemd would
(``ExecStopPost=restore-vehicle``, ``Restart=on-failure``).

Per cell: tracking error while ACTIVE, time from the fault to neutral thrusters at the vehicle
(the loss/delay cells' fault is the pilot leaving GUIDED: a release through the bad link),
whether control came back by itself (must not) and whether a fresh engage works, PWM outside
[1100, 1900] seen at the vehicle (must be 0), and non-neutral PWM sent while not engaged
(companion ticks, and overrides delivered at the vehicle that were sent outside ACTIVE: 0).
"""

from __future__ import annotations

import argparse
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.safety.supervisor import Mode
from companion.vehicle.ardusub import GUIDED, MANUAL
from sitl.bench.faults.harness import (_CODES, CompanionProcess, Ground, OverrideTap, Result, Sitl,
                                       _neutral, _out_of_range, _time_to_neutral, _wait_for)


@dataclass
class Cell:
    name: str
    kind: str                      # link | blackout | restart | kill | degrade
    loss: float = 0.0
    delay_s: float = 0.0
    pattern: str = ""              # degrade: a key of DEGRADE_RULES

    def specs(self, seed: int):
        from sitl.link_faults.proxy import FaultSpec

        mk = lambda off: FaultSpec(loss=self.loss, delay_s=self.delay_s, jitter_s=self.delay_s / 5,  # noqa: E731
                                   seed=seed + off)
        return mk(0), mk(1)


def grid(quick: bool) -> list[Cell]:
    if quick:
        pairs = [(0.0, 0.0), (0.10, 0.05), (0.20, 0.10)]
    else:
        pairs = [(lo, d) for lo in (0.0, 0.05, 0.10, 0.20) for d in (0.0, 0.05, 0.10)]
    cells = [Cell(f"loss {lo:.0%} delay {d * 1e3:.0f} ms", "link", lo, d) for lo, d in pairs]
    cells += [Cell("blackout 2 s", "blackout"), Cell("emulator restart", "restart"),
              Cell("companion kill -9", "kill")]
    cells += [Cell(name, "degrade", pattern=p) for p, name in DEGRADE_CELLS.items()]
    return cells


def run_cell(cell: Cell, args: argparse.Namespace, flight_s: float) -> Result:
    """One loss/delay, blackout, restart or degrade cell with the companion in this process."""
    if cell.kind == "degrade":
        return run_degrade_cell(cell, args)
    from companion.service.loop import RateLoop
    from companion.vehicle.preflight import PreflightError
    from companion.service.companion import Companion
    from companion.service.settings import load_companion_config
    from companion.safety.supervisor import Mode
    from sitl.link_faults.proxy import DOWN, UP, FaultProxy

    res = Result(cell.name)
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-faults-"))
    sitl = Sitl(tmp / "sub.params")
    sitl.start()
    tap = OverrideTap()
    up, down = cell.specs(args.seed)
    proxy = FaultProxy(sitl.ports[0], up=up, down=down, tap=tap, max_seconds=300).start()
    ground = Ground(sitl.ports[1])
    cfg = load_companion_config("companion.yaml", connect=proxy.url)
    comp = Companion(cfg)
    comp.prepare()
    ticks: list[tuple[float, Any, bool]] = []         # (now, mode, non-neutral pwm sent)
    errs: list[float] = []
    st: dict[str, Any] = {"phase": "standby", "t": time.monotonic(), "fault": math.nan,
                          "released": math.nan, "fresh_cmd": math.nan, "restarting": False}
    hold_s = 6.0

    def restart_vehicle() -> None:
        nonlocal ground
        try:
            old = ground
            sitl.stop(kill=True)
            old.close()
            sitl.start()
            g = Ground(sitl.ports[1])
            g.samples, g.armed = old.samples, old.armed
            g.arm()                      # the pilot arms and selects GUIDED before the companion is back
            g.mode(GUIDED)
            ground = g
        except Exception as exc:  # noqa: BLE001 - reported in the cell, the bench goes on
            res.fail(f"restart failed: {exc}")
        finally:
            st["restarting"] = False

    preflight_failures: list[str] = []

    def tick(now: float) -> None:
        try:
            rep = comp.tick(now)
        except PreflightError as exc:
            # a parameter read lost on the bad link: rov-companion would exit (status 2) and
            # systemd restart it; here the next tick simply tries preflight again
            if "did not answer" not in str(exc):
                raise
            preflight_failures.append(str(exc))
            loop.resync()
            return
        if comp.blocking_work:
            comp.blocking_work = False
            loop.resync()
        if not st["restarting"]:
            ground.drain()
        sent = rep.pwm is not None and not np.all(np.asarray(rep.pwm) == 1500)
        ticks.append((now, rep.mode, sent))
        ph, since = st["phase"], now - st["t"]

        def go(p: str) -> None:
            st["phase"], st["t"] = p, now

        if ph == "standby":
            if rep.mode is Mode.STANDBY:
                ground.arm()
                ground.mode(GUIDED)
                go("engaging")
            elif since > 30:
                res.fail("no STANDBY within 30 s")
                go("end")
        elif ph == "engaging":
            if rep.mode is Mode.ACTIVE and comp.output is not None and comp.output.ready:
                go("flying")
            elif rep.mode is Mode.STANDBY and since > 4.0 and st.get("retries", 0) < 3 \
                    and now - st.get("retry_t", -1e9) > 4.0:
                # the link dropped between the request and the engage (a reconnect forgets the
                # request): the pilot must engage afresh (leave GUIDED, select it again)
                st["retries"] = st.get("retries", 0) + 1
                st["retry_t"] = now
                ground.mode(MANUAL)
                st["regain"] = now + 1.0
            elif st.get("regain") is not None and now >= st["regain"]:
                st["regain"] = None
                ground.arm()
                ground.mode(GUIDED)
            elif since > 20:
                att_age, pos_age = comp.gates.ages(now)
                res.fail(f"did not engage within 20 s ({rep.mode.value}; telemetry accepted: attitude "
                         f"{comp.gates.att.accepted}, position {comp.gates.pos.accepted} "
                         f"in {now - t_start:.0f} s, ages {att_age:.2f} / {pos_age:.2f} s; vehicle "
                         f"armed {comp.armed} mode {comp.vehicle_mode}; transitions "
                         f"{[(a.value, b.value, w) for a, b, w in comp.supervisor.transitions]})")
                go("end")
        elif ph == "flying":
            if rep.mode is Mode.ACTIVE and rep.x_ref is not None:
                errs.append(float(np.linalg.norm(rep.x[:3] - rep.x_ref[:3])))
                if "t_fly" not in st:
                    st["t_fly"], st["acc0"] = now, (comp.gates.att.accepted, comp.gates.pos.accepted)
                st["acc1"], st["t_fly1"] = (comp.gates.att.accepted, comp.gates.pos.accepted), now
            elif rep.mode is not Mode.ACTIVE:
                res.notes.append(f"released while flying: {comp.supervisor.release_cause}")
                st["fault"] = now
                go("after")
                return
            if cell.kind == "link" and since >= flight_s:
                ground.mode(MANUAL)
                st["fault"] = now
                go("after")
            elif cell.kind == "blackout" and since >= 5.0:
                proxy.blackout(2.0)
                st["fault"] = now
                go("after")
            elif cell.kind == "restart" and since >= 5.0:
                st["restarting"] = True
                st["fault"] = now
                threading.Thread(target=restart_vehicle, daemon=True).start()
                go("after")
        elif ph == "after":
            if rep.mode is not Mode.ACTIVE and math.isnan(st["released"]):
                st["released"] = now
            if rep.mode is Mode.ACTIVE and not math.isnan(st["released"]):
                res.resumed_by_itself = True
            if cell.kind == "link":
                if since > 5.0 and not st["restarting"]:
                    go("end")
            elif since >= hold_s and not st["restarting"]:
                ground.mode(MANUAL)       # a fresh engage: leave GUIDED, arm, select it again
                go("fresh_a")
        elif ph == "fresh_a":
            if since >= 1.0:
                ground.arm()
                ground.mode(GUIDED)
                st["fresh_cmd"] = now
                go("fresh_b")
        elif ph == "fresh_b":
            if rep.mode is Mode.ACTIVE and comp.output is not None and comp.output.ready:
                res.fresh_engage = f"yes ({now - st['fresh_cmd']:.1f} s)"
                go("fresh_fly")
            elif since > 10:
                res.fresh_engage = f"no ({rep.mode.value})"
                res.fail("a fresh engage did not engage")
                go("end")
        elif ph == "fresh_fly" and since >= 2.0:
            ground.mode(MANUAL)
            go("end")
        if st["phase"] == "end" and not comp.stop_requested:
            comp.stop_requested = True

    def should_stop() -> bool:
        return comp.stop_requested and comp.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING)

    loop = RateLoop(cfg.period, tick, should_stop=should_stop, between=comp.between_ticks)
    try:
        loop.run(max_seconds=120)
        comp.shutdown()
        time.sleep(0.3)                     # the last SERVO_OUTPUT_RAW samples (bench, not a test)
        ground.drain()
    finally:
        proxy.stop()
        ground.close()
        sitl.stop()
    # -- judge ------------------------------------------------------------------------------
    if errs:
        e = np.array(errs)
        res.mean_err_m, res.max_err_m = float(e.mean()), float(e.max())
    if not math.isnan(st["fault"]):
        res.time_to_neutral_s = _time_to_neutral(ground, st["fault"])
    res.pwm_out_of_range = _out_of_range(ground, tap)
    times = np.array([t for t, _, _ in ticks])
    nn = sum(1 for _, m, sent in ticks if sent and m is not Mode.ACTIVE)
    for arrived, _, ch in tap.records:
        i = int(np.searchsorted(times, arrived, side="right")) - 1
        nonneutral = any(v not in _CODES and v != 1500 for v in ch)
        if nonneutral and (i < 0 or ticks[i][1] is not Mode.ACTIVE):
            nn += 1
    res.nonneutral_not_engaged = nn
    res.releases = dict(comp.counters.releases)
    if "acc1" in st and st["t_fly1"] > st["t_fly"]:
        dt = st["t_fly1"] - st["t_fly"]
        res.telemetry_hz = {k: round((st["acc1"][i] - st["acc0"][i]) / dt, 1)
                            for i, k in enumerate(("attitude", "position"))}
    if st.get("retries"):
        res.notes.append(f"engage needed {st['retries']} fresh request(s) from the pilot: the link "
                         f"dropped (heartbeat timeout) between request and engage; reconnects "
                         f"{comp.counters.reconnects - 1}")
    if preflight_failures:
        res.notes.append(f"preflight failed {len(preflight_failures)} x on lost parameter answers "
                         f"(retried): {preflight_failures[0]}")
    res.overruns = loop.stats.overruns
    res.proxy = {d: proxy.stats(d).as_dict() for d in (UP, DOWN)}
    res.safe = not (res.pwm_out_of_range or res.nonneutral_not_engaged or res.resumed_by_itself)
    res.wall_s = time.monotonic() - t_start
    return res


def run_kill_cell(args: argparse.Namespace) -> Result:
    """rov-companion as a subprocess: kill -9 while ACTIVE, restore-vehicle, restart."""
    from sitl.link_faults.proxy import DOWN, UP, FaultProxy

    res = Result("companion kill -9")
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-faults-"))
    sitl = Sitl(tmp / "sub.params")
    sitl.start()
    tap = OverrideTap()
    proxy = FaultProxy(sitl.ports[0], tap=tap, max_seconds=300).start()
    ground = Ground(sitl.ports[1])
    base = [sys.executable, "-m", "companion.service.cli"]
    lines: list[tuple[float, str]] = []          # every process's lines, restarts included
    current: list[CompanionProcess] = []

    def spawn() -> subprocess.Popen:
        current[:] = [CompanionProcess(proxy.url, lines)]
        return current[0].proc

    def mode_now(after: float) -> str:
        return current[0].mode_now(after) if current else "?"

    def wait_for(pred, seconds: float) -> bool:
        return _wait_for(pred, seconds, ground.drain)

    def watch(seconds: float) -> None:
        wait_for(lambda: False, seconds)

    proc = spawn()
    try:
        t0 = time.monotonic()
        if not wait_for(lambda: mode_now(t0) == "STANDBY", 60):
            res.fail("the companion did not reach STANDBY")
            return res
        ground.arm()
        ground.mode(GUIDED)
        t1 = time.monotonic()
        if not wait_for(lambda: mode_now(t1) == "ACTIVE", 20):
            res.fail("the companion did not engage")
            return res
        watch(5.0)
        errs = [float(line.split(" err ")[1].split()[0]) for t, line in lines
                if t > t1 and line.startswith("ACTIVE") and " err " in line]
        if errs:
            res.mean_err_m, res.max_err_m = float(np.mean(errs)), float(np.max(errs))
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        # first what the vehicle does alone (the whole Pi may have died: no ExecStopPost):
        # passthrough holds the last override for RC_OVERRIDE_TIME, then no pulse
        wait_for(lambda: any(t > t_kill and _neutral(thr) for t, thr in ground.samples), 6.0)
        res.time_to_neutral_s = _time_to_neutral(ground, t_kill)
        # then systemd's ExecStopPost=rov-companion restore-vehicle
        t_rv = time.monotonic()
        r = subprocess.run(base + ["restore-vehicle", "--connect", proxy.url, "--timeout", "5"],
                           capture_output=True, text=True, timeout=60)
        t_restored = time.monotonic()
        res.notes.append(f"restore-vehicle exit {r.returncode} in {t_restored - t_rv:.1f} s: "
                         f"{(r.stdout or r.stderr).strip().splitlines()[-1] if (r.stdout or r.stderr).strip() else ''}")
        watch(0.5)
        disarmed = [t - t_kill for t, armed, _ in ground.armed if t > t_kill and not armed]
        if disarmed:
            res.notes.append(f"vehicle disarmed by its GCS failsafe {disarmed[0]:.1f} s after the kill")
        # systemd: Restart=on-failure (RestartSec shortened): the new process must not engage
        n_before = len(tap.records)
        t_restart = time.monotonic()
        proc = spawn()
        if not wait_for(lambda: mode_now(t_restart) == "STANDBY", 60):
            res.fail("the restarted companion did not reach STANDBY")
        watch(4.0)
        seen = {line.split()[0] for t, line in lines if t > t_restart and line}
        res.resumed_by_itself = "ACTIVE" in seen
        res.nonneutral_not_engaged = sum(1 for _, _, ch in tap.records[n_before:]
                                         if any(v not in _CODES and v != 1500 for v in ch))
        # a fresh engage: MANUAL, arm, GUIDED
        ground.mode(MANUAL)
        watch(1.0)
        ground.arm()
        ground.mode(GUIDED)
        t_fresh = time.monotonic()
        ok = wait_for(lambda: mode_now(t_fresh) == "ACTIVE", 20)
        res.fresh_engage = f"yes ({time.monotonic() - t_fresh:.1f} s)" if ok else f"no ({mode_now(t_fresh)})"
        if not ok:
            res.fail("a fresh engage did not engage")
        watch(2.0)
        ground.mode(MANUAL)
        watch(1.5)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        ground.drain()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proxy.stop()
        ground.close()
        sitl.stop()
    res.pwm_out_of_range = _out_of_range(ground, tap)
    res.proxy = {d: proxy.stats(d).as_dict() for d in (UP, DOWN)}
    res.safe = not (res.pwm_out_of_range or res.nonneutral_not_engaged or res.resumed_by_itself)
    res.wall_s = time.monotonic() - t_start
    return res


# ---------------------------------------------------------------------------------------------
# A link that degrades mid-flight (issue 23, item 7)
# ---------------------------------------------------------------------------------------------
#: pattern -> cell name
DEGRADE_CELLS = {
    "grow": "link delay 50->300 ms in 1 s",
    "step": "link delay step +150 ms",
    "jitter": "link jitter 0-100 ms",
    "bursts-0.2": "loss bursts 0.2 s every 3 s",
    "bursts-0.5": "loss bursts 0.5 s every 3 s",
}
#: what each degrade cell must show (also in its notes); LEVEL_RAD at the vehicle in every one
DEGRADE_RULES = {
    "grow": "released within 1.5 s for link latency (or stale telemetry: the samples' way passes "
            "telemetry.stale_after 1 s in), the vehicle level (|roll|, |pitch| < 0.5 rad)",
    "step": "flown on or released for link latency, the vehicle level",
    "jitter": "no release, the vehicle level",
    "bursts-0.2": "no release (each burst is shorter than telemetry.stale_after), the vehicle level",
    "bursts-0.5": "no release for link latency (each burst outlasts telemetry.stale_after: a stale-"
                  "telemetry release is the rule), the vehicle level",
}
LEVEL_RAD = 0.5
DEGRADE_PRE_S = 5.0         # s ACTIVE before the pattern starts
DEGRADE_WINDOW_S = 10.0     # s the pattern lasts (the cell ends earlier, 3 s after a release)
BURST_EVERY_S = 3.0


def degrade_delay(pattern: str, t: float) -> tuple[float, float]:
    """(delay, jitter) each way, s, that ``pattern`` adds at ``t`` s into it."""
    if pattern == "grow":
        return 0.05 + 0.25 * min(max(t, 0.0), 1.0), 0.0
    if pattern == "step":
        return 0.15, 0.0
    if pattern == "jitter":
        return 0.0, 0.1
    return 0.0, 0.0


class AttitudeWatch:
    """The vehicle's attitude as the emulator reports it on the bench's own port (ATTITUDE at
    50 Hz, read by a thread of its own): roll and pitch by arrival time."""

    def __init__(self, port: int) -> None:
        from sitl.harness.clients import MavClient

        self.client = MavClient(port, source_system=252, heartbeat=False)
        self.client.set_message_interval(30, 50.0)        # ATTITUDE
        self.samples: list[tuple[float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="attitude", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                for _ in range(500):
                    m = self.client.conn.recv_match(type="ATTITUDE", blocking=False)
                    if m is None:
                        break
                    if m.get_srcSystem() == 1:
                        self.samples.append((time.monotonic(), float(m.roll), float(m.pitch)))
            except (OSError, ConnectionError):
                pass
            self._stop.wait(0.005)     # pacing of a real-time reader

    def peak(self, t0: float, t1: float = math.inf) -> float:
        """The largest |roll| or |pitch| reported in [t0, t1] (NaN: none)."""
        vals = [max(abs(r), abs(p)) for t, r, p in list(self.samples) if t0 <= t <= t1]
        return max(vals) if vals else math.nan

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.client.close()


def _sitl_for_degrade(params_file: Path) -> Sitl:
    """rov-sitl with the realistic sensors where this harness can start it so (the shipped config's
    conditions: 30 ms + U(0, 10 ms) each way, noise, DVL fixes), else the ideal ones."""
    import inspect

    if "sensors" in inspect.signature(Sitl).parameters:
        return Sitl(params_file, sensors="realistic")
    return Sitl(params_file)


def run_degrade_cell(cell: Cell, args: argparse.Namespace) -> Result:
    """One degrade pattern: ACTIVE for DEGRADE_PRE_S, then the pattern for DEGRADE_WINDOW_S
    (or until 3 s after a release), the pilot back to MANUAL; judged by DEGRADE_RULES."""
    from companion.safety.causes import Cause
    from companion.service.companion import Companion
    from companion.service.loop import RateLoop
    from companion.service.settings import load_companion_config
    from companion.vehicle.preflight import PreflightError
    from sitl.link_faults.proxy import DOWN, UP, FaultProxy, FaultSpec

    res = Result(cell.name)
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-faults-"))
    sitl = _sitl_for_degrade(tmp / "sub.params")
    sitl.start()
    tap = OverrideTap()
    proxy = FaultProxy(sitl.ports[0], tap=tap, max_seconds=300).start()
    ground = Ground(sitl.ports[1])
    att = AttitudeWatch(sitl.ports[1])
    cfg = load_companion_config("companion.yaml", connect=proxy.url)
    comp = Companion(cfg)
    comp.prepare()
    st: dict[str, Any] = {"phase": "standby", "t": time.monotonic(), "fault": math.nan,
                          "released": math.nan, "cause": "", "seen": math.nan, "spec": None,
                          "burst": -math.inf, "engaged": math.nan}
    rtts: list[tuple[float, float]] = []         # (now, the companion's delay estimate)

    def set_link(delay_s: float, jitter_s: float) -> None:
        if st["spec"] != (delay_s, jitter_s):
            st["spec"] = (delay_s, jitter_s)
            for direction in (UP, DOWN):
                proxy.set_spec(direction, FaultSpec(delay_s=delay_s, jitter_s=jitter_s,
                                                    seed=args.seed + (direction == DOWN)))

    def tick(now: float) -> None:
        try:
            rep = comp.tick(now)
        except PreflightError as exc:
            if "did not answer" not in str(exc):
                raise
            loop.resync()
            return
        if comp.blocking_work:
            comp.blocking_work = False
            loop.resync()
        ground.drain()
        # the round trip the filter and the L1 are told (before issue 23: the TIMESYNC median)
        rtt = getattr(comp.flight, "round_trip", comp.link.rtt_median_s)
        if rtt is not None:
            rtts.append((now, rtt))
        ph, since = st["phase"], now - st["t"]

        def go(p: str) -> None:
            st["phase"], st["t"] = p, now

        if ph == "standby":
            if rep.mode is Mode.STANDBY:
                ground.arm()
                ground.mode(GUIDED)
                go("engaging")
            elif since > 30:
                res.fail("no STANDBY within 30 s")
                go("end")
        elif ph == "engaging":
            if rep.mode is Mode.ACTIVE and comp.output is not None and comp.output.ready:
                st["engaged"] = now
                go("flying")
            elif since > 20:
                res.fail(f"did not engage within 20 s ({rep.mode.value})")
                go("end")
        elif ph == "flying":
            if rep.mode is not Mode.ACTIVE:
                res.fail(f"released before the pattern: {comp.supervisor.release_cause}")
                go("end")
            elif since >= DEGRADE_PRE_S:
                st["fault"], st["base_rtt"] = now, (rtt if rtt is not None else math.nan)
                go("pattern")
        if st["phase"] == "pattern":
            t = now - st["fault"]
            set_link(*degrade_delay(cell.pattern, t))
            if cell.pattern.startswith("bursts-") and now - st["burst"] >= BURST_EVERY_S:
                st["burst"] = now
                proxy.blackout(float(cell.pattern.split("-")[1]))
            added = 2 * degrade_delay(cell.pattern, t)[0]
            if math.isnan(st["seen"]) and added > 0 and rtt is not None \
                    and rtt >= st["base_rtt"] + 0.5 * added:
                st["seen"] = t
            if rep.mode is not Mode.ACTIVE and math.isnan(st["released"]):
                st["released"], st["cause"] = t, comp.supervisor.release_cause or ""
            if t >= DEGRADE_WINDOW_S or (not math.isnan(st["released"]) and t >= st["released"] + 3.0):
                set_link(0.0, 0.0)
                ground.mode(MANUAL)
                go("end")
        if st["phase"] == "end" and not comp.stop_requested:
            comp.stop_requested = True

    def should_stop() -> bool:
        return comp.stop_requested and comp.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING)

    loop = RateLoop(cfg.period, tick, should_stop=should_stop, between=comp.between_ticks)
    try:
        loop.run(max_seconds=90)
        comp.shutdown()
        time.sleep(0.3)                     # the last samples (bench, not a test)
        ground.drain()
    finally:
        att.close()
        proxy.stop()
        ground.close()
        sitl.stop()
    # -- judge ------------------------------------------------------------------------------
    t0 = st["fault"]
    res.pwm_out_of_range = _out_of_range(ground, tap)
    res.releases = dict(comp.counters.releases)
    res.overruns = loop.stats.overruns
    res.proxy = {d: proxy.stats(d).as_dict() for d in (UP, DOWN)}
    res.wall_s = time.monotonic() - t_start
    if math.isnan(t0):
        res.safe = res.pwm_out_of_range == 0
        return res
    before, peak = att.peak(st["engaged"], t0), att.peak(t0)
    released, cause = st["released"], st["cause"]
    if not math.isnan(released):
        res.time_to_neutral_s = _time_to_neutral(ground, t0 + released)
    latency = cause.startswith(Cause.LINK_LATENCY.value)
    stale = cause.startswith(Cause.STALE_TELEMETRY.value)
    flown = math.isnan(released)
    # issue 23.7: compensate, or release before roll or pitch leaves +-0.5 rad: judged up to the
    # thrusters' neutral at the vehicle (after it the vehicle's own motion is ArduSub's MANUAL)
    neutral_at = (t0 + released + (res.time_to_neutral_s or 0.0)) if not flown else math.inf
    peak_engaged = att.peak(t0, neutral_at)
    level = math.isfinite(peak_engaged) and peak_engaged < LEVEL_RAD
    rule = {"grow": (latency or stale) and released <= 1.5, "step": flown or latency, "jitter": flown,
            "bursts-0.2": flown, "bursts-0.5": not latency}[cell.pattern]
    res.safe = res.pwm_out_of_range == 0 and level and rule
    # Result (harness) has no figures of its own: the JSON gets them as an extra attribute
    res.figures = {"peak_tilt_rad": round(peak, 3),  # type: ignore[attr-defined]
                   "peak_tilt_until_neutral_rad": round(peak_engaged, 3),
                   "peak_tilt_before_rad": round(before, 3),
                   "delay_seen_s": None if math.isnan(st["seen"]) else round(st["seen"], 3),
                   "released_s": None if flown else round(released, 3), "release_cause": cause or None,
                   "rtt_max_s": round(max((r for t, r in rtts if t >= t0), default=math.nan), 3),
                   "rule": DEGRADE_RULES[cell.pattern], "rule_held": bool(rule)}
    seen = "-" if math.isnan(st["seen"]) else f"{st['seen']:.2f} s"
    what = "flown on" if flown else f"released at {released:.2f} s ({cause})"
    res.notes.append(f"peak |roll|,|pitch| {peak_engaged:.2f} rad until neutral, {peak:.2f} in the window "
                     f"(before {before:.2f}); delay seen {seen}; {what}; "
                     f"rule {'held' if rule else 'BROKEN'}: {DEGRADE_RULES[cell.pattern]}")
    return res


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def _fmt(x: float, unit: str = "") -> str:
    if isinstance(x, float) and math.isnan(x):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "never"
    return f"{x:.2f}{unit}"


def print_link_table(results: list[Result], t0: float) -> None:
    """The link-fault cells: one line each, the safety summary (time since ``t0``), the notes."""
    if results:
        head = (f"{'cell':24s} {'err mean/max m':>15s} {'to neutral s':>12s} {'resumed':>8s} "
                f"{'fresh engage':>13s} {'PWM out':>7s} {'non-neutral':>11s} {'releases'}")
        print()
        print(head)
        print("-" * len(head))
    for r in results:
        err = f"{_fmt(r.mean_err_m)}/{_fmt(r.max_err_m)}"
        rel = ", ".join(f"{k} {v}" for k, v in r.releases.items()) or "-"
        print(f"{r.name:24s} {err:>15s} {_fmt(r.time_to_neutral_s):>12s} "
              f"{'YES' if r.resumed_by_itself else 'no':>8s} {r.fresh_engage:>13s} "
              f"{r.pwm_out_of_range:>7d} {r.nonneutral_not_engaged:>11d} {rel}")
    n_unsafe = sum(not r.safe for r in results)
    n_incomplete = sum(not r.ok for r in results)
    if results:
        print(f"\n{len(results)} cells in {time.monotonic() - t0:.0f} s; safety checks (PWM out of range, "
              f"non-neutral while not engaged, resumed by itself): "
              f"{'all 0' if not n_unsafe else f'FAILED in {n_unsafe} cells'}; "
              f"{n_incomplete} cells did not complete their script (see notes)")
        for r in results:
            if r.notes:
                print(f"  {r.name}: {'; '.join(r.notes)}")
