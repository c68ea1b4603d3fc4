"""``rov-bench faults``: the companion against rov-sitl through the fault proxy, in real time.

Every cell starts rov-sitl in its own process (two loopback ports: the companion's, behind a
:class:`sitl.faults.FaultProxy`, and the bench's own, where an observer reads the thrusters in
SERVO_OUTPUT_RAW at 50 Hz and a pilot sends arm / mode commands as system 251). The companion
runs in this process on the wall clock (``RateLoop``), except for the kill -9 cell where
``rov-companion run`` is a subprocess, killed and restarted as systemd would
(``ExecStopPost=restore-vehicle``, ``Restart=on-failure``).

Cells: frame loss 0/5/10/20 % x added delay 0/50/100 ms (jitter = delay / 5, both directions),
a 2 s blackout, an emulator restart (parameters kept, as on a vehicle), a companion kill -9.
Per cell: tracking error while ACTIVE, time from the fault to neutral thrusters at the vehicle
(the loss/delay cells' fault is the pilot leaving GUIDED: a release through the bad link),
whether control came back by itself (must not) and whether a fresh engage works, PWM outside
[1100, 1900] seen at the vehicle (must be 0), and non-neutral PWM sent while not engaged
(companion ticks, and overrides delivered at the vehicle that were sent outside ACTIVE: 0).

``--fuzz N`` instead runs N fuzz cases against each target (the emulator, the companion's Link,
Companion.tick in flight, the config loaders) and reports the counts.

The emulator runs with FS_PILOT_INPUT = 0: there is no joystick (a joystick's MANUAL_CONTROL
would also drive passthrough channels 9-11, see the rov-sitl tests).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HELP = "companion vs rov-sitl through a fault-injecting proxy (loss, delay, blackout, restart, kill -9); --fuzz N"

GUIDED, MANUAL = 4, 19
PWM_MIN, PWM_MAX = 1100, 1900
_OVERRIDE_ID = 70          # RC_CHANNELS_OVERRIDE
_CODES = {0, 65534, 65535}  # ignore / release codes on channels 9-16 (not a PWM)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion import cliargs

    names = [c.name for c in grid(False)]
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/faults.json", metavar="FILE",
                   help="write the results here (default out/bench/faults.json)")
    p.add_argument("--quick", action="store_true", help="fewer cells, shorter flights (a couple of minutes)")
    p.add_argument("--flight", type=cliargs.positive_float, default=None, metavar="S",
                   help="s ACTIVE per loss/delay cell (default 15, quick 8)")
    p.add_argument("--seed", type=cliargs.seed, default=1, help="seed of the fault proxy and fuzz (default 1)")
    p.add_argument("--cells", nargs="*", default=None, metavar="TEXT", type=_cell_filter,
                   help="only the cells whose name contains one of these; cells: "
                        + ", ".join(names).replace("%", "%%"))
    p.add_argument("--fuzz", type=cliargs.positive_int, default=None, metavar="N",
                   help="run N fuzz cases (>= 1) per target instead of the fault grid")


def _cell_filter(text: str) -> str:
    """A --cells filter must match at least one cell of the full grid."""
    if not any(text in c.name for c in grid(False)):
        raise argparse.ArgumentTypeError(
            f"{text!r} matches no cell (cells: {', '.join(c.name for c in grid(False))})")
    return text


# ---------------------------------------------------------------------------------------------
# The vehicle: rov-sitl in its own process, restartable on the same ports
# ---------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Sitl:
    def __init__(self, params_file: Path) -> None:
        self.ports = [_free_port(), _free_port()]
        self.params_file = params_file
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 30.0) -> None:
        cmd = [sys.executable, "-m", "sitl.cli", "--quiet", "--duration", "900",
               "--params", str(self.params_file), "--param", "FS_PILOT_INPUT=0"]
        for p in self.ports:
            cmd += ["--listen", f"tcp:127.0.0.1:{p}"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rov-sitl exited with status {self.proc.returncode}")
            try:
                with socket.create_connection(("127.0.0.1", self.ports[1]), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)   # waiting for a process to listen (bench, not a test)
        raise RuntimeError("rov-sitl did not start listening")

    def stop(self, kill: bool = False) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        (self.proc.kill if kill else self.proc.terminate)()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


class Ground:
    """The bench's own MAVLink clients on the vehicle's second port: observer and pilot."""

    def __init__(self, port: int) -> None:
        from sitl.testing import MavClient

        self.obs = MavClient(port, source_system=250, heartbeat=True)
        self.pilot = MavClient(port, source_system=251, heartbeat=True)
        self.obs.set_message_interval(36, 50.0)        # SERVO_OUTPUT_RAW
        self.samples: list[tuple[float, np.ndarray]] = []
        self.armed: list[tuple[float, bool, int]] = []
        self.lock = threading.Lock()

    def drain(self) -> None:
        try:
            while True:
                m = self.obs.conn.recv_match(blocking=False)
                if m is None:
                    break
                t = m.get_type()
                now = time.monotonic()
                if t == "SERVO_OUTPUT_RAW":
                    thr = np.array([getattr(m, f"servo{i}_raw") for i in range(1, 9)], dtype=float)
                    with self.lock:
                        self.samples.append((now, thr))
                elif t == "HEARTBEAT" and m.get_srcSystem() == 1:
                    with self.lock:
                        self.armed.append((now, bool(m.base_mode & 128), int(m.custom_mode)))
            while self.pilot.conn.recv_match(blocking=False) is not None:
                pass
        except (OSError, ConnectionError):
            pass

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        try:
            self.pilot.mav.command_long_send(1, 1, cmd, 0, *p)
        except (OSError, ConnectionError):
            pass

    def arm(self) -> None:
        self.command(400, 1)

    def mode(self, m: int) -> None:
        self.command(176, 1, m)

    def close(self) -> None:
        self.obs.close()
        self.pilot.close()


class OverrideTap:
    """Proxy tap: every RC_CHANNELS_OVERRIDE delivered to the vehicle, channels 9-16."""

    def __init__(self) -> None:
        self.records: list[tuple[float, float, np.ndarray]] = []   # (sent ~ proxy rx, delivered, ch9-16)
        self.lock = threading.Lock()

    def __call__(self, direction: str, data: bytes, arrived: float, delivered: float) -> None:
        from sitl.faults import UP, frame_message

        if direction != UP or len(data) < 12 or data[0] != 0xFD or data[7] != _OVERRIDE_ID or data[8] or data[9]:
            return
        m = frame_message(data)
        if m is None or m.get_type() != "RC_CHANNELS_OVERRIDE":
            return
        ch = np.array([getattr(m, f"chan{i}_raw") for i in range(9, 17)], dtype=float)
        with self.lock:
            self.records.append((arrived, delivered, ch))


# ---------------------------------------------------------------------------------------------
# Cells
# ---------------------------------------------------------------------------------------------
@dataclass
class Cell:
    name: str
    kind: str                      # link | blackout | restart | kill
    loss: float = 0.0
    delay_s: float = 0.0

    def specs(self, seed: int):
        from sitl.faults import FaultSpec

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
    return cells


@dataclass
class Result:
    name: str
    ok: bool = True                 # the cell ran its script (engaged, faulted, judged)
    safe: bool = True               # the safety checks: all three must hold
    notes: list[str] = field(default_factory=list)
    mean_err_m: float = math.nan
    max_err_m: float = math.nan
    time_to_neutral_s: float = math.nan
    resumed_by_itself: bool = False
    fresh_engage: str = "-"
    pwm_out_of_range: int = 0
    nonneutral_not_engaged: int = 0
    releases: dict[str, int] = field(default_factory=dict)
    overruns: int = 0
    telemetry_hz: dict[str, float] = field(default_factory=dict)   # accepted samples / s
    proxy: dict[str, dict[str, int]] = field(default_factory=dict)
    wall_s: float = 0.0

    def fail(self, why: str) -> None:
        self.ok = False
        self.notes.append(why)


def _neutral(thr: np.ndarray) -> bool:
    return bool(np.all((thr == 1500) | (thr == 0)))


def _out_of_range(ground: Ground, tap: OverrideTap) -> int:
    bad = 0
    for _, thr in ground.samples:
        bad += int(np.sum((thr != 0) & ((thr < PWM_MIN) | (thr > PWM_MAX))))
    for _, _, ch in tap.records:
        bad += int(np.sum([(v not in _CODES) and not PWM_MIN <= v <= PWM_MAX for v in ch]))
    return bad


def _time_to_neutral(ground: Ground, t_fault: float) -> float:
    for t, thr in ground.samples:
        if t >= t_fault and _neutral(thr):
            return t - t_fault
    return math.inf


def run_cell(cell: Cell, args: argparse.Namespace, flight_s: float) -> Result:
    """One loss/delay, blackout or restart cell with the companion in this process."""
    from companion.loop import RateLoop
    from companion.preflight import PreflightError
    from companion.service import Companion
    from companion.settings import load_companion_config
    from companion.supervisor import Mode
    from sitl.faults import DOWN, UP, FaultProxy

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
                att_age, pos_age = comp.estimator.ages(now)
                res.fail(f"did not engage within 20 s ({rep.mode.value}; telemetry accepted: attitude "
                         f"{comp.estimator.att.accepted}, position {comp.estimator.pos.accepted} "
                         f"in {now - t_start:.0f} s, ages {att_age:.2f} / {pos_age:.2f} s; vehicle "
                         f"armed {comp.armed} mode {comp.vehicle_mode}; transitions "
                         f"{[(a.value, b.value, w) for a, b, w in comp.supervisor.transitions]})")
                go("end")
        elif ph == "flying":
            if rep.mode is Mode.ACTIVE and rep.x_ref is not None:
                errs.append(float(np.linalg.norm(rep.x[:3] - rep.x_ref[:3])))
                if "t_fly" not in st:
                    st["t_fly"], st["acc0"] = now, (comp.estimator.att.accepted, comp.estimator.pos.accepted)
                st["acc1"], st["t_fly1"] = (comp.estimator.att.accepted, comp.estimator.pos.accepted), now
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

    loop = RateLoop(cfg.period, tick, should_stop=should_stop)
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
    from sitl.faults import DOWN, UP, FaultProxy

    res = Result("companion kill -9")
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-faults-"))
    sitl = Sitl(tmp / "sub.params")
    sitl.start()
    tap = OverrideTap()
    proxy = FaultProxy(sitl.ports[0], tap=tap, max_seconds=300).start()
    ground = Ground(sitl.ports[1])
    base = [sys.executable, "-m", "companion.cli"]
    lines: list[tuple[float, str]] = []

    def spawn() -> subprocess.Popen:
        p = subprocess.Popen(base + ["run", "--connect", proxy.url, "--status-period", "0.1"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)

        def read() -> None:
            assert p.stderr is not None
            for line in p.stderr:
                lines.append((time.monotonic(), line.strip()))
        threading.Thread(target=read, daemon=True).start()
        return p

    def mode_now(after: float) -> str:
        for t, line in reversed(lines):
            if t < after:
                break
            w = line.split()
            if w and w[0] in ("WAIT_LINK", "PREFLIGHT", "STANDBY", "ACTIVE", "RELEASING", "FAILSAFE"):
                return w[0]
        return "?"

    def wait_for(pred, seconds: float) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ground.drain()
            if pred():
                return True
            time.sleep(0.02)     # real-time polling of another process (bench, not a test)
        return False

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
# Fuzz campaign
# ---------------------------------------------------------------------------------------------
def run_fuzz(n: int, seed: int) -> dict[str, Any]:
    """N cases per target with fresh randomness; counts cases, exceptions and time."""
    import select

    from companion.config import ConfigError, config_dir
    from companion.control import load_controller_config
    from companion.link import Link
    from companion.model import load_vehicle
    from companion.settings import load_companion_config
    from companion.supervisor import Mode
    from sitl.faults import DOWN, mutate_frame, proxied_flight, random_frames
    from sitl.testing import MavClient, running_emulator

    import logging

    rng = random.Random(seed)
    out: dict[str, Any] = {"seed": seed}

    class _Count(logging.Handler):
        def __init__(self) -> None:
            super().__init__(logging.WARNING)
            self.n = 0

        def emit(self, record: logging.LogRecord) -> None:
            self.n += "not handled" in record.getMessage()

    handler_errors = _Count()
    logging.getLogger("sitl.emulator").addHandler(handler_errors)
    t = time.monotonic()
    with running_emulator(lockstep=True, params={"FS_PILOT_INPUT": 0}) as emu:
        fz = MavClient(emu.ports[0], heartbeat=False)
        cases = random_frames(rng, n)
        for i in range(0, len(cases), 4):
            for c in cases[i:i + 4]:
                fz.conn.write(c)
            emu.advance(0.0025)
        emu.advance(0.1)
        decoded, bad = emu.call(lambda e: (sum(p.received for p in e.server.peers()),
                                           sum(p.bad for p in e.server.peers())))
        fz.close()
        alive = emu.running and emu.error is None and bool(np.all(np.isfinite(emu.snapshot().x)))
        with MavClient(emu.ports[0], source_system=250) as gcs:
            answers = gcs.get_param("FRAME_CONFIG") == 2
    logging.getLogger("sitl.emulator").removeHandler(handler_errors)
    out["emulator"] = {"cases": len(cases), "alive": alive, "answers_after": answers,
                       "handler_exceptions_caught": handler_errors.n, "decoded": decoded,
                       "bad_frames": bad,
                       "seconds": round(time.monotonic() - t, 1)}

    t = time.monotonic()
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    link = Link(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    link.open()
    peer, _ = srv.accept()
    errors = 0
    cases = random_frames(rng, n)
    for i in range(0, len(cases), 8):
        peer.sendall(b"".join(cases[i:i + 8]))
        try:
            while select.select([link.conn.port], [], [], 0.01)[0]:
                link.poll()
        except Exception:  # noqa: BLE001 - counted: must stay 0
            errors += 1
    out["link"] = {"cases": len(cases), "exceptions": errors, "bad_frames": link.bad_frames,
                   "foreign": link.foreign, "open_after": link.is_open,
                   "seconds": round(time.monotonic() - t, 1)}
    link.close()
    peer.close()
    srv.close()

    t = time.monotonic()
    tick_errors = unsafe = active = 0
    steps = max(n // 10, 20)
    with proxied_flight() as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        for _ in range(steps):
            f.proxy.inject(DOWN, b"".join(random_frames(rng, 3, sysid=rng.choice([1, 1, 2]))))
            try:
                rep = f.step()
            except Exception:  # noqa: BLE001 - counted: must stay 0
                tick_errors += 1
                continue
            active += rep.mode is Mode.ACTIVE
            if rep.pwm is not None and (not np.all(np.isfinite(rep.pwm)) or np.any(rep.pwm < 1100)
                                        or np.any(rep.pwm > 1900)
                                        or (rep.mode is not Mode.ACTIVE and np.any(rep.pwm != 1500))):
                unsafe += 1
    out["companion_tick"] = {"cases": steps, "exceptions": tick_errors, "unsafe_pwm": unsafe,
                             "ticks_active": active, "seconds": round(time.monotonic() - t, 1)}

    t = time.monotonic()
    loaders = {"companion": (config_dir() / "companion.yaml", load_companion_config),
               "vehicle": (config_dir() / "vehicle" / "bluerov2_heavy.yaml", load_vehicle),
               "controller": (config_dir() / "controller.yaml", load_controller_config)}
    tmp = Path(tempfile.mkdtemp(prefix="rov-fuzz-"))
    other = 0
    count = 0
    config_errors = 0
    for name, (src, loader) in loaders.items():
        text = src.read_text()
        for i in range(n):
            b = bytearray(text.encode())
            m = mutate_frame(bytes(b), rng)            # byte-level damage of the YAML text
            if rng.random() < 0.5:
                lines = text.splitlines()
                j = rng.randrange(len(lines))
                if ":" in lines[j]:
                    k, _, _ = lines[j].partition(":")
                    lines[j] = f"{k}: {rng.choice(['-1', '1e9', '.nan', '[]', '{}', 'x', '', '~', '[1, 2]'])}"
                m = "\n".join(lines).encode()
            p = tmp / f"{name}.yaml"
            p.write_bytes(m)
            count += 1
            try:
                loader(p)
            except ConfigError as exc:
                config_errors += 1
                if "\n" in str(exc):
                    other += 1
            except Exception:  # noqa: BLE001 - counted: must stay 0
                other += 1
    out["configs"] = {"cases": count, "config_errors": config_errors, "other_exceptions": other,
                      "seconds": round(time.monotonic() - t, 1)}
    return out


# ---------------------------------------------------------------------------------------------
def _clean(o: Any) -> Any:
    """JSON without NaN / Infinity: non-finite numbers become null."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def _fmt(x: float, unit: str = "") -> str:
    if isinstance(x, float) and math.isnan(x):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "never"
    return f"{x:.2f}{unit}"


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    import logging

    logging.getLogger("companion").setLevel(logging.WARNING)
    logging.getLogger("sitl").setLevel(logging.WARNING)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    if args.fuzz is not None:
        if args.fuzz < 1:
            print("rov-bench: error: --fuzz N: N must be >= 1", file=sys.stderr)
            return 2
        t = time.monotonic()
        res = run_fuzz(args.fuzz, args.seed)
        total = sum(v["cases"] for k, v in res.items() if isinstance(v, dict))
        print(f"rov-bench faults --fuzz {args.fuzz}: {total} cases in {time.monotonic() - t:.0f} s")
        for k, v in res.items():
            if isinstance(v, dict):
                print(f"  {k:15s} " + "  ".join(f"{a} {b}" for a, b in v.items()))
        args.json.write_text(json.dumps(_clean(res), indent=2))
        print(f"  wrote {args.json}")
        ok = (res["emulator"]["alive"] and res["emulator"]["answers_after"] and not res["link"]["exceptions"]
              and not res["companion_tick"]["exceptions"] and not res["companion_tick"]["unsafe_pwm"]
              and not res["configs"]["other_exceptions"])
        return 0 if ok else 1
    flight = args.flight if args.flight is not None else (8.0 if args.quick else 15.0)
    cells = grid(args.quick)
    if args.cells:
        cells = [c for c in cells if any(s in c.name for s in args.cells)]
    results = []
    t0 = time.monotonic()
    from companion.console import Progress

    progress = Progress(len(cells), "rov-bench faults")

    def say(line: str) -> None:
        """Print above the live progress line (erased first, drawn again after)."""
        progress.status.erase()
        print(line, flush=True)
        progress.status.redraw()

    with progress:
        for c in cells:
            say(f"rov-bench faults: {c.name} ...")
            try:
                r = run_kill_cell(args) if c.kind == "kill" else run_cell(c, args, flight)
            except Exception as exc:  # noqa: BLE001 - one broken cell is reported, the grid goes on
                r = Result(c.name)
                r.fail(f"{type(exc).__name__}: {exc}")
            results.append(r)
            state = ("ran" if r.ok else "INCOMPLETE") + (", safe" if r.safe else ", UNSAFE")
            say(f"  {r.wall_s:.0f} s, {state}; {'; '.join(r.notes)}")
            progress.advance(1, f"last: {c.name}, {state}")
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
    print(f"\n{len(results)} cells in {time.monotonic() - t0:.0f} s; safety checks (PWM out of range, "
          f"non-neutral while not engaged, resumed by itself): "
          f"{'all 0' if not n_unsafe else f'FAILED in {n_unsafe} cells'}; "
          f"{n_incomplete} cells did not complete their script (see notes)")
    for r in results:
        if r.notes:
            print(f"  {r.name}: {'; '.join(r.notes)}")
    payload = {"flight_s": flight, "seed": args.seed, "quick": args.quick,
               "cells": [r.__dict__ for r in results]}
    args.json.write_text(json.dumps(_clean(payload), indent=2))
    print(f"wrote {args.json}")
    return 0 if n_unsafe == 0 else 1
