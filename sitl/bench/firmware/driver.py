"""The scenario driver of ``rov-bench ardusub``: runs *inside* the loopback-only network namespace.

``rov-bench ardusub`` (sitl/bench/firmware/bench.py) starts the real ArduSub SITL with its ``run.sh`` and
then runs this module there (``run.sh exec python -m sitl.bench.ardusub_driver ...``), once per
SITL boot. It speaks to the vehicle as the pilot (pymavlink, MAVLink 2, system 255 component 190
as QGroundControl does) on SERIAL1 (tcp:127.0.0.1:5762), starts ``rov-companion run`` as a
subprocess on SERIAL0 (tcp:127.0.0.1:5760; with ``--signing-ahead``, signed, on SERIAL2, whose
frames ArduPilot checks), flies the scenarios it is given and writes one JSON
list of result rows. Every wait is bounded; the companion subprocesses are always stopped.

What the pilot client sees is the measurement: HEARTBEAT (armed, mode), SERVO_OUTPUT_RAW at 20 Hz
(neutral = every thruster output 1500 +- 10 us or no pulse), LOCAL_POSITION_NED and ATTITUDE at
10 Hz, and PARAM_VALUE, which ArduPilot sends to every link when a parameter is saved: the moment
SERVO1..8_FUNCTION change back to Motor1..8 and the vehicle's mode at that moment.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from companion.safety.supervisor import Mode
from companion.vehicle.ardusub import (ALT_HOLD, FORCE_REBOOT, GUIDED, MANUAL, mode_name,
                                       motor_function, passthrough_function)

SUP_MODES = tuple(m.value for m in Mode)
MOTOR_FN = {f"SERVO{n}_FUNCTION": motor_function(n) for n in range(1, 9)}        # Motor1..8
CENTRED = (0, 0, 500, 0)     #: MANUAL_CONTROL x, y, z, r of a joystick at rest (z 500: neutral)
RCIN_FN = {f"SERVO{n}_FUNCTION": passthrough_function(n) for n in range(1, 9)}   # RCIN9..16
SCENARIOS = ("preflight", "engage", "pilot_release", "stick_takeover", "mission", "disarm_release",
             "link_loss", "kill_restore", "autopilot", "autopilot_reupload", "autopilot_refused")
VEHICLE = "tcp:127.0.0.1:5760"
PILOT = "tcp:127.0.0.1:5762"
#: SERIAL2: a link whose frames ArduPilot checks once signing is on (it accepts anything on SERIAL0,
#: its "secure" channel, the USB port of a flight controller)
VEHICLE_CHECKED = "tcp:127.0.0.1:5763"


def vehicle_args(key_file: Path | None) -> list[str]:
    """How a companion command reaches the vehicle: SERIAL0 unsigned, or with a signing key
    SERIAL2 (whose frames ArduPilot checks) and the key."""
    if key_file is None:
        return ["--connect", VEHICLE]
    return ["--connect", VEHICLE_CHECKED, "--signing-key", str(key_file)]


@dataclass
class Row:
    scenario: str
    heading_deg: float
    passed: bool = False
    time_to_neutral_s: float | None = None
    mode_at_restore: str = "-"
    mean_err_m: float | None = None
    max_err_m: float | None = None
    note: str = ""
    details: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0


class ScenarioError(RuntimeError):
    """The scenario could not go on (the row says why)."""


# ---------------------------------------------------------------------------------------------
class Pilot:
    """A QGroundControl-like client: heartbeat at 1 Hz, optional sticks (MANUAL_CONTROL) at 10 Hz,
    and a reader thread that records what the vehicle says."""

    def __init__(self, url: str = PILOT, timeout: float = 15.0) -> None:
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                               autoreconnect=True)
        self.lock = threading.Lock()
        self.hb: list[tuple[float, bool, int]] = []          # (t, armed, custom_mode)
        self.servo: list[tuple[float, tuple[int, ...]]] = []
        self.pos: list[tuple[float, float, float, float]] = []
        self.yaw: float | None = None
        self.boot_ms: tuple[float, int] | None = None          # (arrival, time_boot_ms) of the last ATTITUDE
        self.params: dict[str, float] = {}
        self.param_events: list[tuple[float, str, float, bool | None, int | None]] = []
        self.texts: list[tuple[float, str]] = []
        self.companion_texts: list[tuple[float, str]] = []    # STATUSTEXT from 1/191 (the companion)
        self.mission_msgs: list[tuple[float, Any]] = []        # MISSION_REQUEST(_INT) / MISSION_ACK to us
        self.location: tuple[int, int] | None = None           # GLOBAL_POSITION_INT lat, lon (1e-7 deg)
        self.sticks: tuple[int, int, int, int] | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self.wait(lambda: self.hb, timeout):
            raise ScenarioError(f"no HEARTBEAT from ArduSub on {url} within {timeout:g} s")
        self.request_streams()

    def request_streams(self) -> None:
        """HEARTBEAT at 10 Hz (the mode at a restore to 0.1 s), SERVO_OUTPUT_RAW, LOCAL_POSITION_NED,
        ATTITUDE (again after a reboot: ArduSub forgets them)."""
        for msg_id, hz in ((0, 10.0), (36, 20.0), (32, 10.0), (30, 10.0)):
            self.command(511, msg_id, 1e6 / hz)

    def reboot(self, timeout: float = 30.0) -> float:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, forced (ArduPilot's 20190226 in param 6) so that it
        acts while armed as a watchdog reset would; waits for ATTITUDE of the new boot (the boot
        moment, its arrival less time_boot_ms, moved on), asking for the streams again each
        second. Returns that moment on this side's monotonic clock."""
        from pymavlink import mavutil

        def booted_at() -> float:
            return -math.inf if self.boot_ms is None else self.boot_ms[0] - self.boot_ms[1] / 1000.0
        if not self.wait(lambda: self.boot_ms is not None, 3.0):
            raise ScenarioError("no ATTITUDE (time_boot_ms) from ArduSub before the reboot")
        before = booted_at()
        self.command(mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1, 0, 0, 0, 0, FORCE_REBOOT)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.wait(lambda: booted_at() > before + 0.5, 1.0):   # later than arrival jitter
                return booted_at()
            self.request_streams()
        raise ScenarioError(f"ArduSub did not come back within {timeout:g} s of a reboot")

    # -- sending (one writer at a time) --
    def _send(self, fn: Callable[..., Any], *a: Any) -> None:
        try:
            with self.lock:
                fn(*a)
        except (OSError, ConnectionError):
            pass

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send(self.conn.mav.command_long_send, 1, 1, cmd, 0, *p)

    def arm(self, on: bool = True) -> None:
        self.command(400, 1.0 if on else 0.0)

    def set_mode(self, m: int) -> None:
        self.command(176, 1, m)

    def set_param(self, name: str, value: float) -> None:
        self._send(self.conn.mav.param_set_send, 1, 1, name.encode(), float(value), 9)

    def read_param(self, name: str, timeout: float = 3.0) -> float | None:
        self.params.pop(name, None)
        for _ in range(3):
            self._send(self.conn.mav.param_request_read_send, 1, 1, name.encode(), -1)
            if self.wait(lambda: name in self.params, timeout / 3):
                return self.params[name]
        return None

    # -- reading --
    def _run(self) -> None:
        last_hb = last_stick = 0.0
        while not self._stop:
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self._send(self.conn.mav.heartbeat_send, 6, 8, 0, 0, 4)     # GCS, invalid autopilot
            if self.sticks is not None and now - last_stick >= 0.1:
                last_stick = now
                self._send(self.conn.mav.manual_control_send, 1, *self.sticks, 0)
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.02)
            except (OSError, ConnectionError):
                time.sleep(0.05)          # reconnecting (bench client, not a test)
                continue
            if m is None:
                continue
            t, typ = time.monotonic(), m.get_type()
            if typ == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                self.hb.append((t, bool(m.base_mode & 128), int(m.custom_mode)))
            elif typ == "SERVO_OUTPUT_RAW":
                self.servo.append((t, tuple(int(getattr(m, f"servo{i}_raw")) for i in range(1, 9))))
            elif typ == "LOCAL_POSITION_NED":
                self.pos.append((t, m.x, m.y, m.z))
            elif typ == "ATTITUDE":
                self.yaw = m.yaw
                self.boot_ms = (t, int(m.time_boot_ms))
            elif typ == "PARAM_VALUE":
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                name = name.rstrip("\x00")
                self.params[name] = float(m.param_value)
                if name in MOTOR_FN:
                    armed, mode = (self.hb[-1][1], self.hb[-1][2]) if self.hb else (None, None)
                    self.param_events.append((t, name, float(m.param_value), armed, mode))
            elif typ == "STATUSTEXT":
                if m.get_srcSystem() == 1 and m.get_srcComponent() == 191:
                    self.companion_texts.append((t, str(m.text)))
                else:
                    self.texts.append((t, str(m.text)))
            elif typ in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK") and m.get_srcSystem() == 1 \
                    and getattr(m, "target_component", 190) == 190:
                self.mission_msgs.append((t, m))
            elif typ == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1:
                self.location = (int(m.lat), int(m.lon))

    def upload(self, plan_file: Path, timeout: float = 10.0) -> int | None:
        """Upload a QGroundControl plan as QGroundControl does (sitl/harness/qgc_plan.py): the
        MISSION_ACK result, or None without one in ``timeout``."""
        from sitl.harness.qgc_plan import plan_items

        items = plan_items(plan_file)
        seen = len(self.mission_msgs)
        self._send(self.conn.mav.mission_count_send, 1, 1, len(items), 0)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if len(self.mission_msgs) == seen:
                time.sleep(0.005)      # the reader thread's next message (bench, not a test)
                continue
            _t, m = self.mission_msgs[seen]
            seen += 1
            if m.get_type() == "MISSION_ACK":
                return int(m.type)
            it = items[int(m.seq)]
            self._send(self.conn.mav.mission_item_int_send, 1, 1, it["seq"], it["frame"], it["command"],
                       it["current"], it["autocontinue"], it["param1"], it["param2"], it["param3"],
                       it["param4"], it["x"], it["y"], it["z"], 0)
        return None

    def wait(self, pred: Callable[[], Any], seconds: float) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.02)      # polling another process in real time (bench, not a test)
        return bool(pred())

    @property
    def armed(self) -> bool:
        return bool(self.hb and self.hb[-1][1])

    @property
    def mode(self) -> int | None:
        return self.hb[-1][2] if self.hb else None

    def depth(self) -> float | None:
        return self.pos[-1][3] if self.pos else None

    def xyz(self) -> tuple[float, float, float] | None:
        return self.pos[-1][1:] if self.pos else None

    def time_to_neutral(self, t0: float) -> float | None:
        for t, pwm in list(self.servo):
            if t >= t0 and all(v == 0 or abs(v - 1500) <= 10 for v in pwm):
                return t - t0
        return None

    def handback_event(self, t0: float) -> tuple[float, bool | None, int | None] | None:
        """With the output script (nothing to restore): the first SERVO_OUTPUT_RAW after t0 with
        every motor at neutral, with the armed state and mode of the first heartbeat after it
        (the mode the outputs came back in)."""
        t_n = next((t for t, pwm in list(self.servo) if t >= t0 and all(abs(v - 1500) <= 10 for v in pwm)), None)
        if t_n is None:
            return None
        hb = next(((t, armed, mode) for t, armed, mode in list(self.hb) if t >= t_n), None)
        return None if hb is None else (t_n, hb[1], hb[2])

    def restore_event(self, t0: float) -> tuple[float, bool | None, int | None] | None:
        """The first PARAM_VALUE after t0 putting a SERVOn_FUNCTION back to its motor, with the
        vehicle's armed state and mode (last heartbeat) at that moment."""
        for t, name, v, armed, mode in list(self.param_events):
            if t >= t0 and int(v) == MOTOR_FN[name]:
                return t, armed, mode
        return None

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        try:
            self.conn.close()
        except OSError:
            pass


# ---------------------------------------------------------------------------------------------
class CompanionProc:
    """``rov-companion run`` as a subprocess, its output lines kept with their arrival time."""

    ERR = re.compile(r"error ([0-9.]+) m")

    def __init__(self, trajectory: str, log_path: Path, key_file: Path | None = None,
                 output: str = "passthrough") -> None:
        cmd = [sys.executable, "-m", "companion.service.cli", "run", *vehicle_args(key_file),
               "--trajectory", trajectory, "--status-period", "0.2", "--output", output]
        self.log = open(log_path, "a")
        self.log.write(f"$ {' '.join(cmd)}\n")
        self.lines: list[tuple[float, str]] = []
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            t = time.monotonic()
            self.lines.append((t, line.rstrip()))
            self.log.write(f"{t:12.3f} {line}")
            self.log.flush()

    def state(self, after: float = -math.inf) -> str | None:
        for t, line in reversed(self.lines):
            if t < after:
                break
            w = line.split()
            if w and w[0] in SUP_MODES:
                return w[0]
        return None

    def states_since(self, after: float) -> list[str]:
        return [line.split()[0] for t, line in list(self.lines)
                if t >= after and line.split() and line.split()[0] in SUP_MODES]

    def resumed_since(self, after: float) -> bool:
        """Whether the companion went back to ACTIVE after leaving it since ``after``: a
        re-engage by itself. The ACTIVE lines before it first leaves do not count: a process
        woken from SIGSTOP prints the status of the tick it was stopped in before its next tick
        sees the stall and releases."""
        states = self.states_since(after)
        left = next((i for i, s in enumerate(states) if s != "ACTIVE"), len(states))
        return "ACTIVE" in states[left:]

    def grep(self, text: str, after: float = -math.inf) -> list[str]:
        return [line for t, line in list(self.lines) if t >= after and text in line]

    def errors(self, t0: float, t1: float) -> list[float]:
        out = []
        for t, line in list(self.lines):
            if t0 <= t <= t1 and line.startswith("ACTIVE"):
                m = self.ERR.search(line)
                if m:
                    out.append(float(m.group(1)))
        return out

    def tail(self, n: int = 3) -> str:
        keep = [line for _, line in self.lines if line.split() and line.split()[0] not in SUP_MODES]
        return " | ".join(keep[-n:])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        rc = self.proc.poll()
        time.sleep(0.1)        # the reader thread takes the last lines (bench, not a test)
        self.log.close()
        return rc


# ---------------------------------------------------------------------------------------------
class Session:
    """One SITL boot: the pilot, the companion processes, the scenarios."""

    def __init__(self, heading: float, flight_s: float, log_path: Path, say: Callable[[str], None],
                 signing_ahead_s: float | None = None, output: str = "passthrough") -> None:
        self.heading = heading
        # the companion's output.mode; with the output script the pilot's joystick stays on, centred,
        # as QGroundControl sends it (neutral MANUAL_CONTROL at 10 Hz), the case the script is for
        self.output = output
        self.rest_sticks: tuple[int, int, int, int] | None = CENTRED if output == "script" else None
        self.signing_ahead_s = signing_ahead_s
        self.key_file: Path | None = None
        self.flight_s = flight_s
        self.log_path = log_path
        self.say = say
        self.pilot = Pilot()
        self.comp: CompanionProc | None = None
        self.rows: list[Row] = []
        self.next_name: str | None = None
        self.arm_retries = 0

    # -- vehicle set-up ---------------------------------------------------------------------
    def realtime(self, timeout: float = 60.0) -> float:
        """Wait for the EKF origin (LOCAL_POSITION_NED), then SIM_SPEEDUP = 1; returns the wait."""
        t0 = time.monotonic()
        if not self.pilot.wait(lambda: self.pilot.pos, timeout):
            raise ScenarioError(f"no LOCAL_POSITION_NED (EKF origin) within {timeout:g} s")
        self.pilot.set_param("SIM_SPEEDUP", 1)
        if not self.pilot.wait(lambda: self.pilot.params.get("SIM_SPEEDUP") == 1.0, 5):
            raise ScenarioError("SIM_SPEEDUP = 1 not confirmed")
        # the README's vehicle setup: the companion refuses ArduSub's default 3 s
        self.pilot.set_param("RC_OVERRIDE_TIME", 1)
        if not self.pilot.wait(lambda: self.pilot.params.get("RC_OVERRIDE_TIME") == 1.0, 5):
            raise ScenarioError("RC_OVERRIDE_TIME = 1 not confirmed")
        return time.monotonic() - t0

    def ready_vehicle(self, depth: float = 2.5) -> None:
        """Armed, at least ``depth`` m deep, holding depth in ALT_HOLD, sticks released long
        enough (> RC_OVERRIDE_TIME) that none of the pilot's overrides remain."""
        p = self.pilot
        for attempt in range(4):          # just after boot ArduSub may refuse or drop the first arm
            if p.armed:
                break
            p.set_mode(MANUAL)
            p.arm()
            if p.wait(lambda: p.armed, 3) and not p.wait(lambda: not p.armed, 1.5):
                break
            self.arm_retries += 1
            time.sleep(1.0)               # before asking again (bench, not a test)
        if not p.armed:
            raise ScenarioError(f"the vehicle did not arm ({self.last_texts(3)})")
        z = p.depth()
        if z is None or z < depth - 0.5:
            p.set_mode(MANUAL)
            p.wait(lambda: p.mode == MANUAL, 3)
            p.sticks = (0, 0, 150, 0)                 # x, y, z (500 = neutral; lower = down), r
            ok = p.wait(lambda: (p.depth() or 0.0) >= depth, 25)
            p.sticks = CENTRED
            if not ok:
                p.sticks = self.rest_sticks
                raise ScenarioError(f"the vehicle did not dive to {depth} m (at {p.depth()})")
        p.set_mode(ALT_HOLD)
        p.wait(lambda: p.mode == ALT_HOLD, 3)
        time.sleep(0.5)                               # neutral sticks in ALT_HOLD (bench, not a test)
        p.sticks = self.rest_sticks
        time.sleep(1.5)                               # RC_OVERRIDE_TIME 1 s: the pilot's overrides end

    def sign(self) -> float:
        """Signing as the topside turns it on, with its clock ``signing_ahead_s`` fast: a new key
        (a 0600 file beside the log, for the companion's ``--signing-key``), SETUP_SIGNING to the
        vehicle with the topside's timestamp, and the pilot's own frames signed from it. ArduPilot
        then signs every link and raises its timestamp to the fastest it accepts. Returns how far
        the pilot's signing timestamp runs ahead of this machine's clock once the vehicle's
        signed heartbeats are heard (s)."""
        from companion.vehicle.signing import signing_timestamp, timestamp_time, write_key_file

        assert self.signing_ahead_s is not None
        self.key_file = self.log_path.with_name(self.log_path.stem + ".key")
        self.key_file.unlink(missing_ok=True)
        key = write_key_file(self.key_file)
        p = self.pilot
        ts = signing_timestamp(time.time() + self.signing_ahead_s)
        with p.lock:
            p.conn.mav.setup_signing_send(1, 1, list(key.secret), ts)
            # only signed vehicle frames from now on: a vehicle that did not take the key is silent
            p.conn.setup_signing(key.secret, sign_outgoing=True, initial_timestamp=ts,
                                 allow_unsigned_callback=lambda mav, msg_id: False)
        n = len(p.hb)
        if not p.wait(lambda: len(p.hb) >= n + 3, 10):
            raise ScenarioError("no signed HEARTBEAT from ArduSub within 10 s of SETUP_SIGNING")
        with p.lock:
            return timestamp_time(p.conn.mav.signing.timestamp) - time.time()

    def last_texts(self, n: int = 2) -> str:
        return "; ".join(t for _, t in self.pilot.texts[-n:]) or "no STATUSTEXT"

    def start_companion(self, trajectory: str, timeout: float = 60.0) -> float:
        if self.comp is not None:
            self.stop_companion()
        t0 = time.monotonic()
        self.comp = CompanionProc(trajectory, self.log_path, self.key_file, self.output)
        if not self.pilot.wait(lambda: self.comp.state(t0) == "STANDBY" or not self.comp.alive(), timeout):
            raise ScenarioError(f"the companion did not reach STANDBY within {timeout:g} s "
                                f"(state {self.comp.state()}; {self.comp.tail()})")
        if not self.comp.alive():
            raise ScenarioError(f"the companion exited with status {self.comp.proc.returncode}: {self.comp.tail()}")
        return time.monotonic() - t0

    def stop_companion(self) -> int | None:
        if self.comp is None:
            return None
        rc = self.comp.stop()
        self.comp = None
        return rc

    def engage(self, timeout: float = 15.0) -> float:
        """The pilot selects GUIDED; the companion ACTIVE with passthrough confirmed."""
        assert self.comp is not None
        p, c = self.pilot, self.comp
        if c.state() != "STANDBY":
            raise ScenarioError(f"the companion is {c.state()}, not STANDBY, before engage")
        t0 = time.monotonic()
        p.set_mode(GUIDED)
        if not p.wait(lambda: c.state(t0) == "ACTIVE", timeout):
            raise ScenarioError(f"no engage within {timeout:g} s (companion {c.state()}, vehicle "
                                f"{mode_name(p.mode)}; {c.tail()}; {self.last_texts()})")
        return time.monotonic() - t0

    def fly(self, seconds: float) -> tuple[bool, float, list[float]]:
        """Watch ACTIVE for ``seconds``: (stayed ACTIVE, s flown, errors)."""
        assert self.comp is not None
        c = self.comp
        t0 = time.monotonic()
        ok = not self.pilot.wait(lambda: c.state(t0) not in (None, "ACTIVE") or not c.alive(), seconds)
        t1 = time.monotonic()
        return ok, t1 - t0, c.errors(t0, t1)

    def handback(self, t0: float) -> tuple[float, bool | None, int | None] | None:
        """When ArduSub got its motors back after ``t0``, armed, mode: the PARAM_VALUE restoring
        Motor1..8 in passthrough, the first neutral outputs with the output script."""
        return self.pilot.handback_event(t0) if self.output == "script" else self.pilot.restore_event(t0)

    def functions_restored(self) -> bool:
        vals = {n: self.pilot.read_param(n) for n in MOTOR_FN}
        return all(v is not None and int(v) == MOTOR_FN[n] for n, v in vals.items())

    def displacement(self, t0: float, t1: float) -> float | None:
        pts = [(x, y, z) for t, x, y, z in list(self.pilot.pos) if t0 <= t <= t1]
        if len(pts) < 2:
            return None
        x0 = pts[0]
        return max(math.dist(x0, q) for q in pts)

    # -- scenarios --------------------------------------------------------------------------
    def run(self, names: list[str]) -> list[Row]:
        for i, name in enumerate(names):
            self.next_name = names[i + 1] if i + 1 < len(names) else None
            row = Row(name if name != "engage" else f"engage heading {self.heading:+.0f}", self.heading)
            t0 = time.monotonic()
            self.say(f"  {row.scenario} ...")
            try:
                getattr(self, f"s_{name}")(row)
            except ScenarioError as exc:
                row.passed = False
                row.note = (row.note + "; " if row.note else "") + str(exc)
            except Exception as exc:  # noqa: BLE001 - one broken scenario is reported, the rest go on
                row.passed = False
                row.note = (row.note + "; " if row.note else "") + f"{type(exc).__name__}: {exc}"
            row.wall_s = round(time.monotonic() - t0, 1)
            self.say(f"    {'pass' if row.passed else 'FAIL'} ({row.wall_s:.0f} s): {row.note}")
            self.rows.append(row)
        return self.rows

    def _need_companion(self, trajectory: str) -> None:
        if self.comp is None or not self.comp.alive() or self.comp.trajectory != trajectory:
            self.start_companion(trajectory)
            self.comp.trajectory = trajectory  # type: ignore[attr-defined]
        elif self.comp.state() != "STANDBY":
            if not self.pilot.wait(lambda: self.comp.state() == "STANDBY", 10):
                raise ScenarioError(f"the companion is {self.comp.state()}, not STANDBY")

    def s_preflight(self, row: Row) -> None:
        dt = self.start_companion("hold")
        self.comp.trajectory = "hold"  # type: ignore[attr-defined]
        warn = self.comp.grep("preflight:")
        row.passed = True
        row.details = {"time_to_standby_s": round(dt, 1), "preflight_lines": warn}
        row.note = f"STANDBY after {dt:.1f} s (process start, controller load, parameters read)"
        if any("WARNING" in w for w in warn):
            row.note += f"; {len([w for w in warn if 'WARNING' in w])} preflight warning(s)"

    def _engage_and_fly(self, row: Row, trajectory: str, seconds: float) -> tuple[float, bool]:
        self.ready_vehicle()
        self._need_companion(trajectory)
        yaw0 = self.pilot.yaw
        t_eng = self.engage()
        t_active = time.monotonic()
        ok, flown, errs = self.fly(seconds)
        failed_solves = len(self.comp.grep("solver status", t_active)) + len(
            self.comp.grep("controller failure", t_active))
        if errs:
            row.mean_err_m, row.max_err_m = round(sum(errs) / len(errs), 3), round(max(errs), 3)
        row.details.update({"engage_s": round(t_eng, 2), "flown_s": round(flown, 1),
                            "yaw_at_engage_deg": None if yaw0 is None else round(math.degrees(yaw0), 1),
                            "solver_retries": failed_solves, "arm_retries_so_far": self.arm_retries})
        if not ok:
            why = self.comp.grep("supervisor: ACTIVE ->", t_active)
            raise ScenarioError(f"released after {flown:.1f} s of {seconds:g}: "
                                f"{why[-1] if why else self.comp.tail()}")
        return t_active, failed_solves == 0

    def s_engage(self, row: Row) -> None:
        _, clean = self._engage_and_fly(row, "hold", self.flight_s)
        d = row.details
        row.passed = True
        row.note = (f"yaw at engage {d['yaw_at_engage_deg']} deg, engaged in {d['engage_s']:.1f} s, "
                    f"{d['flown_s']:.0f} s ACTIVE (hold), no release"
                    + ("" if clean else f", {d['solver_retries']} solver retry/failure line(s)"))
        # pilot_release, if next, ends this flight; otherwise the pilot takes it back here
        if self.next_name != "pilot_release" and self.comp is not None and self.comp.state() == "ACTIVE":
            self._pilot_manual(Row("-", self.heading))

    def _release_checks(self, row: Row, t_event: float, want_modes: tuple[int, ...], wait_s: float = 10.0) -> None:
        c, p = self.comp, self.pilot
        assert c is not None
        ok_state = p.wait(lambda: c.state(t_event + 0.05) in ("STANDBY", "FAILSAFE") and self.handback(t_event),
                          wait_s)
        ev = self.handback(t_event)
        row.time_to_neutral_s = None if (ttn := p.time_to_neutral(t_event)) is None else round(ttn, 2)
        if ev is not None:
            t_r, armed, mode = ev
            row.mode_at_restore = f"{mode_name(mode)} {'armed' if armed else 'disarmed'}"
            row.details["restore_after_s"] = round(t_r - t_event, 2)
        cause = c.grep("supervisor: ACTIVE ->", t_event - 0.5)
        row.details["release_line"] = cause[-1] if cause else None
        restored = self.functions_restored()
        time.sleep(2.0)                 # must not re-engage by itself (bench, not a test)
        resumed = c.resumed_since(t_event)
        safe_mode = ev is not None and (ev[1] is False or ev[2] in want_modes)
        row.details.update({"functions_restored": restored, "resumed_by_itself": resumed,
                            "companion_state": c.state()})
        row.passed = bool(ok_state and restored and not resumed and safe_mode)
        bits = []
        if row.details["release_line"]:
            bits.append(row.details["release_line"].split("supervisor: ", 1)[1])
        else:
            bits.append(f"NO RELEASE: the companion stayed {c.state()}")
            resumed = False           # never left ACTIVE: not a resume
            row.details["resumed_by_itself"] = False
        bits.append(f"functions {'restored' if restored else 'NOT restored'}")
        if ev is None:
            bits.append("no neutral handback seen" if self.output == "script"
                        else "no PARAM_VALUE restoring Motor functions seen")
        elif not safe_mode:
            bits.append(f"restored while {row.mode_at_restore}")
        if resumed:
            bits.append("RESUMED BY ITSELF")
        bits.append(f"companion {c.state()}")
        row.note = "; ".join(bits)

    def _pilot_manual(self, row: Row) -> None:
        t = time.monotonic()
        self.pilot.set_mode(MANUAL)
        self._release_checks(row, t, (MANUAL,))

    def s_pilot_release(self, row: Row) -> None:
        if self.comp is None or self.comp.state() != "ACTIVE":
            self._engage_and_fly(row, "hold", 5.0)
        self._pilot_manual(row)

    def s_stick_takeover(self, row: Row) -> None:
        """The pilot pushes the joystick forward while engaged (MANUAL_CONTROL x = 400, which
        ArduSub turns into an override of channel 5): the companion must release by itself, as
        RC_CHANNELS shows, and hand the motors back in MANUAL."""
        if self.comp is None or self.comp.state() != "ACTIVE":
            self._engage_and_fly(row, "hold", 4.0)
        p = self.pilot
        t = time.monotonic()
        p.sticks = (400, 0, 500, 0)
        try:
            self._release_checks(row, t, (MANUAL,))
        finally:
            p.sticks = self.rest_sticks
        row.passed = bool(row.passed and row.details.get("release_line")
                          and "pilot stick input" in row.details["release_line"])

    def s_mission(self, row: Row) -> None:
        p = self.pilot
        t_active, _ = self._engage_and_fly(row, "waypoints", 1.0)
        start = [(x, y, z) for t, x, y, z in p.pos if t <= t_active][-1]
        ok, flown, errs = self.fly(max(self.flight_s, 20.0))
        errs = self.comp.errors(t_active, time.monotonic())
        if errs:
            row.mean_err_m, row.max_err_m = round(sum(errs) / len(errs), 3), round(max(errs), 3)
        end = p.xyz()
        moved = [round(b - a, 2) for a, b in zip(start, end)] if end else None
        row.details.update({"moved_ned_m": moved, "flown_s": round(flown + 1.0, 1)})
        if not ok:
            why = self.comp.grep("supervisor: ACTIVE ->", t_active)
            raise ScenarioError(f"released after {flown:.1f} s: {why[-1] if why else self.comp.tail()}")
        sub = Row("-", self.heading)
        self._pilot_manual(sub)
        row.passed = sub.passed
        row.note = (f"waypoints (2,0,0) (2,2,1) relative: moved {moved} m (NED) in {flown + 1:.0f} s ACTIVE, "
                    f"no release; then pilot MANUAL: {'ok' if sub.passed else sub.note}")

    # -- the uploaded mission (issue 25) ------------------------------------------------------
    def _plan_here(self, name: str, *, land: bool = False, moved: float = 0.0) -> Path:
        """The 6-waypoint mission (a spline leg, a loiter, a speed change, a turn) around the
        vehicle's position, at its depth, as a QGroundControl plan beside the log."""
        from sitl.bench.mission import plan_from
        p = self.pilot
        if not p.wait(lambda: p.location is not None, 5):
            raise ScenarioError("no GLOBAL_POSITION_INT to place the mission")
        lat, lon = p.location
        depth = p.depth() or 2.5
        legs = [(16, 1.5, 0.0), (178, 0.3, None), (82, 2.5, 1.5), (16, 2.5, 3.0), (19, 1.0, 3.0),
                (115, 30.0, None), (16 if not land else 21, 0.0, 2.0), (16, 0.0, 0.5 + moved)]
        path = self.log_path.with_name(f"{name}.plan")
        path.write_text(json.dumps(plan_from(lat * 1e-7, lon * 1e-7, legs, depth), indent=2))
        return path

    def _autopilot_ready(self, row: Row, name: str, **kw: Any) -> float:
        """Armed at depth, the companion flying autopilot, the plan ``name`` (placed where the
        vehicle is now) uploaded and downloaded by the companion."""
        self.ready_vehicle()
        self._need_companion("autopilot")
        plan = self._plan_here(name, **kw)
        t = time.monotonic()
        result = self.pilot.upload(plan)
        if result != 0:
            raise ScenarioError(f"ArduSub refused the plan: MISSION_ACK {result}")
        if not self.pilot.wait(lambda: self.comp.grep("mission downloaded from the vehicle", t)
                               or self.comp.grep("mission changed on the vehicle", t), 10):
            raise ScenarioError(f"the companion did not download the mission ({self.comp.tail()})")
        time.sleep(2.5)       # the next verifying download (every 2 s): the plan it will fly (bench)
        return t

    def s_autopilot(self, row: Row) -> None:
        self._autopilot_ready(row, "autopilot")
        t_eng = self.engage()
        t_active = time.monotonic()
        c, p = self.comp, self.pilot
        done = p.wait(lambda: c.grep("mission: mission complete", t_active)
                      or c.state(t_active) not in (None, "ACTIVE"), 120)
        reached = [line.split("mission: ", 1)[1] for line in c.grep("mission: waypoint", t_active)]
        # the companion logs the end as it sends its STATUSTEXT: give the text its way to the pilot
        p.wait(lambda: any(txt == "mission complete" for t, txt in p.companion_texts if t >= t_active), 3)
        told = [txt for t, txt in p.companion_texts if t >= t_active]
        errs = c.errors(t_active, time.monotonic())
        if errs:
            row.mean_err_m, row.max_err_m = round(sum(errs) / len(errs), 3), round(max(errs), 3)
        released = c.grep("supervisor: ACTIVE ->", t_active)
        row.details.update({"engage_s": round(t_eng, 2), "reached": reached, "told_gcs": told,
                            "released": released, "flown_s": round(time.monotonic() - t_active, 1)})
        want = [f"waypoint {k}/6 reached" for k in range(1, 7)]
        row.passed = bool(done and c.grep("mission: mission complete", t_active) and not released and reached == want and
                          [t for t in told if t.startswith("waypoint")] == want)
        row.note = (f"{len(reached)}/6 waypoints reached in order, {len(told)} STATUSTEXTs at the GCS, "
                    f"{'no release' if not released else released[-1]}")
        self._pilot_manual(Row("-", self.heading))

    def s_autopilot_reupload(self, row: Row) -> None:
        self._autopilot_ready(row, "autopilot")
        self.engage()
        c = self.comp
        time.sleep(6.0)              # flying the mission (bench, not a test)
        if c.state() != "ACTIVE":
            raise ScenarioError(f"not ACTIVE 6 s into the mission: {c.tail()}")
        t = time.monotonic()
        result = self.pilot.upload(self._plan_here("autopilot_moved", moved=1.0))
        self.pilot.wait(lambda: c.state(t) not in (None, "ACTIVE"), 5)
        line = c.grep("supervisor: ACTIVE ->", t)
        self._release_checks(row, t, (MANUAL,))
        row.passed = bool(row.passed and result == 0 and line and "mission changed on the vehicle" in line[-1])
        row.note = f"re-upload (MISSION_ACK {result}): {line[-1] if line else 'no release'}; " + row.note

    def s_autopilot_refused(self, row: Row) -> None:
        t = self._autopilot_ready(row, "autopilot_land", land=True)
        c, p = self.comp, self.pilot
        p.set_mode(GUIDED)
        p.wait(lambda: c.grep("engage refused: mission:", t), 5)
        refused = c.grep("engage refused: mission:", t)
        time.sleep(1.0)              # still not engaged (bench, not a test)
        row.passed = bool(refused and "NAV_LAND" in refused[-1] and c.state() == "STANDBY")
        row.note = refused[-1] if refused else f"no refusal ({c.state()}; {c.tail()})"
        p.set_mode(ALT_HOLD)

    def s_disarm_release(self, row: Row) -> None:
        if self.comp is None or self.comp.state() != "ACTIVE":
            self._engage_and_fly(row, "hold", 4.0)
        t = time.monotonic()
        self.pilot.arm(False)
        self._release_checks(row, t, (MANUAL,))
        row.note = f"vehicle {'armed' if self.pilot.armed else 'disarmed'}; " + row.note

    def s_link_loss(self, row: Row) -> None:
        self._engage_and_fly(row, "hold", 4.0)
        c = self.comp
        t = time.monotonic()
        c.signal(signal.SIGSTOP)
        time.sleep(2.0)          # the companion's link silent for 2 s (bench, not a test)
        t_cont = time.monotonic()
        c.signal(signal.SIGCONT)
        self._release_checks(row, t, (MANUAL,))
        held = {pwm for tt, pwm in list(self.pilot.servo) if t + 0.2 <= tt <= t_cont}
        row.details["distinct_outputs_while_stopped"] = len(held)
        if not row.details["release_line"]:
            row.note += (f"; while it was stopped the thrusters kept {len(held)} distinct output(s) "
                         f"(RC_OVERRIDE_TIME 1 s < the 2 s stop)")
            if self.comp.state() == "ACTIVE":    # the pilot takes it back for the next scenario
                self._pilot_manual(Row("-", self.heading))
        ttn_cont = self.pilot.time_to_neutral(t_cont)
        row.details["neutral_after_sigcont_s"] = None if ttn_cont is None else round(ttn_cont, 2)
        if row.time_to_neutral_s is not None:
            row.note = (f"neutral {row.time_to_neutral_s:.2f} s after SIGSTOP "
                        f"({'-' if ttn_cont is None else f'{ttn_cont:.2f}'} s after SIGCONT); ") + row.note

    def s_kill_restore(self, row: Row) -> None:
        p = self.pilot
        t_active, _ = self._engage_and_fly(row, "waypoints", 8.0 if self.flight_s < 15 else 10.0)
        engage_pt = [(x, y, z) for t, x, y, z in p.pos if t <= t_active][-1]
        c = self.comp
        t_kill = time.monotonic()
        c.signal(signal.SIGKILL)
        c.proc.wait(timeout=10)
        self.stop_companion()
        time.sleep(2.5)          # RC_OVERRIDE_TIME (1 s) runs out: no pulse (bench, not a test)
        row.time_to_neutral_s = None if (ttn := p.time_to_neutral(t_kill)) is None else round(ttn, 2)
        mode_before = f"{mode_name(p.mode)} {'armed' if p.armed else 'disarmed'}"
        pos_before = p.xyz()
        t_rv = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "companion.service.cli", "restore-vehicle",
                            *vehicle_args(self.key_file), "--timeout", "10"],
                           capture_output=True, text=True, timeout=60)
        out = (r.stdout + r.stderr).strip().splitlines()
        with open(self.log_path, "a") as f:
            f.write("$ rov-companion restore-vehicle\n" + "\n".join(out) + "\n")
        # with the output script nothing is restored: the script's own handback after the kill
        ev = p.handback_event(t_kill) if self.output == "script" else p.restore_event(t_rv)
        t_r = ev[0] if ev else time.monotonic()
        time.sleep(6.0)          # what the vehicle does with its motors back (bench, not a test)
        drift = self.displacement(t_r, t_r + 6.0)
        pos_after = p.xyz()
        dist_engage = math.dist(pos_before, engage_pt) if pos_before else None
        if ev is not None:
            row.mode_at_restore = f"{mode_name(ev[2])} {'armed' if ev[1] else 'disarmed'}"
        restored = self.functions_restored()
        safe_mode = ev is not None and (ev[1] is False or ev[2] == MANUAL)
        small = drift is not None and drift < 1.0
        row.details.update({"restore_exit": r.returncode, "restore_output": out[-3:], "mode_before_restore": mode_before,
                            "restore_wall_s": round(t_r - t_rv, 2) if ev else None,
                            "distance_from_stale_target_m": None if dist_engage is None else round(dist_engage, 2),
                            "max_displacement_6s_after_restore_m": None if drift is None else round(drift, 2),
                            "pos_before": pos_before, "pos_after": pos_after, "functions_restored": restored})
        dist_after = math.dist(pos_after, engage_pt) if pos_after else None
        row.details["distance_from_stale_target_after_m"] = None if dist_after is None else round(dist_after, 2)
        said = [line for line in out if line.startswith("rov-companion")]
        row.passed = bool(r.returncode == 0 and restored and safe_mode and small)
        row.note = (f"before restore {mode_before}, {'-' if dist_engage is None else f'{dist_engage:.1f}'} m from "
                    f"GUIDED's stale target; restore-vehicle exit {r.returncode} ({said[-1][:60] if said else ''}...); "
                    f"moved {'-' if drift is None else f'{drift:.2f}'} m in the 6 s after (now "
                    f"{'-' if dist_after is None else f'{dist_after:.1f}'} m from that target)")

    def close(self) -> None:
        try:
            self.stop_companion()
        finally:
            self.pilot.sticks = None
            self.pilot.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.bench.ardusub_driver")
    ap.add_argument("--heading", type=float, default=0.0)
    ap.add_argument("--flight", type=float, default=15.0)
    ap.add_argument("--scenarios", nargs="+", choices=SCENARIOS, required=True)
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--signing-ahead", type=float, default=None, metavar="S")
    ap.add_argument("--output", choices=("passthrough", "script"), default="passthrough")
    args = ap.parse_args(argv)

    def say(line: str) -> None:
        print(line, flush=True)

    rows: list[Row] = []
    session = None
    try:
        session = Session(args.heading, args.flight, args.log, say, args.signing_ahead, args.output)
        waited = session.realtime()
        say(f"  EKF origin after {waited:.1f} s; SIM_SPEEDUP = 1; yaw "
            f"{math.degrees(session.pilot.yaw or 0.0):.0f} deg, depth {session.pilot.depth():.2f} m")
        if args.signing_ahead is not None:
            ahead = session.sign()
            say(f"  signing on (SETUP_SIGNING from the topside); the topside's timestamp runs "
                f"{ahead:.0f} s ahead of this machine's clock; the companion on {VEHICLE_CHECKED}")
        rows = session.run(list(args.scenarios))
    except ScenarioError as exc:
        rows = [Row(s, args.heading, note=f"session: {exc}") for s in args.scenarios]
    finally:
        if session is not None:
            session.close()
        args.json.write_text(json.dumps([asdict(r) for r in rows], indent=2, default=str))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
