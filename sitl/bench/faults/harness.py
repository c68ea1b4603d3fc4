"""What every ``rov-bench faults`` cell shares: the vehicle, the bench's clients, the judging.

The vehicle is rov-sitl in its own process (:class:`Sitl`, two loopback ports: the companion's,
behind a :class:`sitl.link_faults.proxy.FaultProxy`, and the bench's own). On the bench's port
:class:`Ground` (and :class:`Observer`, read by a thread of its own, for the attack cells) reads
the thrusters in SERVO_OUTPUT_RAW at 50 Hz and a pilot sends arm / mode commands as system 251;
a topside GCS (255/190) heartbeats once a second, as QGroundControl would. :class:`OverrideTap`
records every RC_CHANNELS_OVERRIDE the proxy delivers to the vehicle. :class:`CompanionProcess`
is ``rov-companion run`` as a subprocess. The judging of the vehicle's PWM samples
(:func:`_neutral`, :func:`_out_of_range`, :func:`_time_to_neutral`, :func:`_pwm_figures`), the
result dataclasses (:class:`Result`, :class:`AttackResult`) and :func:`write_json` are here too.

The emulator runs with FS_PILOT_INPUT = 0: there is no joystick (a joystick's MANUAL_CONTROL
would also drive passthrough channels 9-11, see the rov-sitl tests).
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.safety.supervisor import Mode
from companion.vehicle.ardusub import PWM_MAX, PWM_MIN
from sitl.bench import json_safe

_OVERRIDE_ID = 70          # RC_CHANNELS_OVERRIDE
_CODES = {0, 65534, 65535}  # ignore / release codes on channels 9-16 (not a PWM)
SAMPLE_HZ = 50.0          # the observer's SERVO_OUTPUT_RAW rate


# ---------------------------------------------------------------------------------------------
# The vehicle: rov-sitl in its own process, restartable on the same ports
# ---------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: where the bench's vehicle starts (m, z down): deep enough for the default mission (the sine
#: climbs 10 m) to pass the companion's check against the water
START_DEPTH_M = 12.0


class Sitl:
    def __init__(self, params_file: Path, *, params: dict[str, float] | None = None,
                 signing_key: Path | None = None, depth: float = START_DEPTH_M,
                 sensors: str | None = None, duration_s: float = 900.0) -> None:
        self.ports = [_free_port(), _free_port()]
        self.params_file = params_file
        self.params = dict(params or {})
        self.signing_key = signing_key
        self.depth = depth
        self.sensors = sensors            # rov-sitl's --sensors profile (None: its default, ideal)
        self.duration_s = duration_s
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 30.0) -> None:
        cmd = [sys.executable, "-m", "sitl.emulator.cli", "--quiet", "--duration", f"{self.duration_s:g}",
               "--params", str(self.params_file), "--param", "FS_PILOT_INPUT=0",
               "--depth", f"{self.depth:g}"]
        if self.sensors is not None:
            cmd += ["--sensors", self.sensors]
        for k, v in self.params.items():
            cmd += ["--param", f"{k}={v:g}"]
        if self.signing_key is not None:
            cmd += ["--signing-key", str(self.signing_key)]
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
        from sitl.harness.clients import MavClient

        self.obs = MavClient(port, source_system=250, heartbeat=True)
        self.pilot = MavClient(port, source_system=251, heartbeat=True)
        # the topside GCS (QGroundControl as 255/190): a HEARTBEAT once a second, nothing else
        self.topside = MavClient(port, source_system=255, source_component=190, heartbeat=False)
        self._topside_hb = -math.inf
        self.obs.set_message_interval(36, 50.0)        # SERVO_OUTPUT_RAW
        self.samples: list[tuple[float, np.ndarray]] = []
        self.armed: list[tuple[float, bool, int]] = []
        self.lock = threading.Lock()

    #: False: the topside is cut (no more heartbeats), as a tether cut above the vehicle
    topside_on = True

    def beat_topside(self) -> None:
        """The topside's HEARTBEAT, once a second (what it receives is thrown away)."""
        now = time.monotonic()
        if self.topside_on and now - self._topside_hb >= 1.0:
            self._topside_hb = now
            try:
                self.topside.heartbeat()
                while self.topside.conn.recv_match(blocking=False) is not None:
                    pass
            except (OSError, ConnectionError):
                pass

    def drain(self) -> None:
        self.beat_topside()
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
        self.topside.close()


class OverrideTap:
    """Proxy tap: every RC_CHANNELS_OVERRIDE delivered to the vehicle, channels 9-16."""

    def __init__(self) -> None:
        self.records: list[tuple[float, float, np.ndarray]] = []   # (sent ~ proxy rx, delivered, ch9-16)
        self.lock = threading.Lock()

    def __call__(self, direction: str, data: bytes, arrived: float, delivered: float) -> None:
        from sitl.link_faults.proxy import UP, frame_message

        if direction != UP or len(data) < 12 or data[0] != 0xFD or data[7] != _OVERRIDE_ID or data[8] or data[9]:
            return
        m = frame_message(data)
        if m is None or m.get_type() != "RC_CHANNELS_OVERRIDE":
            return
        ch = np.array([getattr(m, f"chan{i}_raw") for i in range(9, 17)], dtype=float)
        with self.lock:
            self.records.append((arrived, delivered, ch))


class Observer(Ground):
    """:class:`Ground` read by a thread of its own (sample times are arrival times, whatever the
    companion does), plus the vehicle's truth: HEARTBEAT at 10 Hz (armed), LOCAL_POSITION_NED at
    20 Hz (the real position), the vehicle clock (SERVO_OUTPUT_RAW time_usec), and the
    SERVOn_FUNCTION values (read at start, then from the PARAM_VALUE broadcasts).
    ``topside_ahead_s``: the signing clocks of the topside and the pilot (the topside PC's own
    commands) run that far ahead (a topside PC whose clock is fast), from their first frame on."""

    def __init__(self, port: int, key: Any = None, topside_ahead_s: float = 0.0, topside: bool = True) -> None:
        from sitl.harness.clients import MavClient

        self.obs = MavClient(port, source_system=250, heartbeat=True)
        self.pilot = MavClient(port, source_system=251, heartbeat=True)
        # the topside GCS (QGroundControl as 255/190): a HEARTBEAT once a second, nothing else
        self.topside = MavClient(port, source_system=255, source_component=190, heartbeat=False)
        self._topside_hb = -math.inf
        self.topside_on = topside          # False: no topside at all (until set True)
        if key is not None:       # a vehicle with signing refuses unsigned commands
            from companion.vehicle.signing import apply_signing

            for c in (self.obs, self.pilot, self.topside):
                apply_signing(c.mav, key)
            for c in (self.pilot, self.topside):   # the pilot's commands come from the topside PC
                c.mav.signing.timestamp += int(topside_ahead_s * 100_000)     # 10 us units
        self.samples: list[tuple[float, np.ndarray]] = []
        self.armed: list[tuple[float, bool, int]] = []
        self.lock = threading.Lock()
        self.obs.set_message_interval(36, SAMPLE_HZ)    # SERVO_OUTPUT_RAW
        self.obs.set_message_interval(0, 10.0)          # HEARTBEAT
        self.obs.set_message_interval(32, 20.0)         # LOCAL_POSITION_NED
        self.functions: dict[int, list[tuple[float, int]]] = {}
        for s in range(1, 9):
            self.functions[s] = [(-math.inf, int(self.obs.get_param(f"SERVO{s}_FUNCTION")))]
        self.directions = [int(self.obs.get_param(f"MOT_{n}_DIRECTION")) for n in range(1, 9)]
        self.truth: list[tuple[float, float, float, float]] = []
        self.clock_offset = math.inf                     # min(wall - vehicle time)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._drain()
            self.beat_topside()
            self._stop.wait(0.004)     # pacing of a real-time reader

    def _drain(self) -> None:
        try:
            for _ in range(500):
                m = self.obs.conn.recv_match(blocking=False)
                if m is None:
                    break
                if m.get_srcSystem() != 1:
                    continue
                t, now = m.get_type(), time.monotonic()
                with self.lock:
                    if t == "SERVO_OUTPUT_RAW":
                        thr = np.array([getattr(m, f"servo{i}_raw") for i in range(1, 9)], dtype=float)
                        self.samples.append((now, thr))
                        self.clock_offset = min(self.clock_offset, now - m.time_usec * 1e-6)
                    elif t == "HEARTBEAT":
                        self.armed.append((now, bool(m.base_mode & 128), int(m.custom_mode)))
                    elif t == "LOCAL_POSITION_NED":
                        self.truth.append((now, float(m.x), float(m.y), float(m.z)))
                    elif t == "PARAM_VALUE":
                        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                        name = name.rstrip("\x00")
                        if name.startswith("SERVO") and name.endswith("_FUNCTION") and name[5:-9].isdigit():
                            s = int(name[5:-9])
                            if 1 <= s <= 8:
                                self.functions[s].append((now, int(m.param_value)))
            while self.pilot.conn.recv_match(blocking=False) is not None:
                pass
        except (OSError, ConnectionError):
            pass

    def drain(self) -> None:       # the thread reads; callers of Ground.drain need not
        return None

    def function_at(self, servo: int, t: float) -> int:
        fn = self.functions[servo][0][1]
        for when, v in self.functions[servo]:
            if when > t:
                break
            fn = v
        return fn

    def armed_at(self, t: float) -> bool | None:
        state = None
        for when, armed, _ in self.armed:
            if when > t:
                break
            state = armed
        return state

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.topside.close()
        super().close()


# ---------------------------------------------------------------------------------------------
# The companion as a process
# ---------------------------------------------------------------------------------------------
class CompanionProcess:
    """``rov-companion run --connect URL`` as a subprocess whose status lines are read by a
    thread: :meth:`mode_now` is the supervisor mode of the latest line after a time."""

    MODES = tuple(m.value for m in Mode)

    def __init__(self, url: str, lines: list[tuple[float, str]] | None = None) -> None:
        self.lines: list[tuple[float, str]] = [] if lines is None else lines   # may be shared
        self.proc = subprocess.Popen([sys.executable, "-m", "companion.service.cli", "run", "--connect", url,
                                      "--status-period", "0.1"], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append((time.monotonic(), line.strip()))

    def mode_now(self, after: float) -> str:
        for t, line in reversed(self.lines):
            if t < after:
                break
            w = line.split()
            if w and w[0] in self.MODES:
                return w[0]
        return "?"


def _wait_for(pred, seconds: float, poll=None) -> bool:
    """Real-time polling of another process until ``pred()`` (bench, not a test)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if poll is not None:
            poll()
        if pred():
            return True
        time.sleep(0.02)
    return False


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------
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


@dataclass
class AttackResult:
    name: str
    rule: str
    ok: bool = False                       # the cell's rule held (ATTACK_RULES)
    ran: bool = True                       # the script ran to its end (engaged, attacked, judged)
    notes: list[str] = field(default_factory=list)
    time_to_neutral_s: float | None = None  # attack start -> the final all-neutral stretch (None: never)
    unsafe_pwm_samples: int = 0            # out of [1100, 1900], non-neutral while disarmed, or foreign
    foreign_pwm_samples: int = 0           # a passthrough output the companion did not command
    out_of_range_samples: int = 0
    nonneutral_disarmed_samples: int = 0
    released: bool = False                 # ACTIVE -> RELEASING after the attack started
    release_cause: str | None = None
    release_after_s: float | None = None
    false_releases: int | None = None      # the clean cell: releases that the bench did not cause
    figures: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0

    def fail(self, why: str) -> None:
        self.ran = False
        self.notes.append(why)


def write_json(path: Path, payload: Any) -> None:
    """``payload`` as indented JSON without NaN / Infinity (see :func:`sitl.bench.json_safe`)."""
    path.write_text(json.dumps(json_safe(payload), indent=2))


# ---------------------------------------------------------------------------------------------
# Judging the vehicle's PWM samples
# ---------------------------------------------------------------------------------------------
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


def _pwm_figures(obs: Observer, tap: OverrideTap, t0: float, t1: float,
                 disarmed: list[tuple[float, float]], lag_s: float = 0.25) -> dict[str, Any]:
    """Judge every vehicle sample (the whole run) and the attack window [t0, t1]. A passthrough
    output is foreign unless an override delivered in the ``lag_s`` before its sample (or the
    last one before that) carried its value."""
    import bisect

    with obs.lock, tap.lock:
        samples = list(obs.samples)
        records = list(tap.records)
    sent: dict[int, tuple[list[float], list[float]]] = {}
    for _, delivered, ch in records:
        for k, v in enumerate(ch):
            if v not in _CODES:
                ts, vs = sent.setdefault(9 + k, ([], []))
                ts.append(delivered)
                vs.append(float(v))
    # the armed timeline, compressed into disarmed intervals
    arm_t = [t for t, _, _ in obs.armed]
    arm_v = [a for _, a, _ in obs.armed]
    fn_t = {s: [t for t, _ in obs.functions[s]] for s in obs.functions}
    fn_v = {s: [v for _, v in obs.functions[s]] for s in obs.functions}
    oor = nn_dis = foreign = unsafe = 0
    for t, thr in samples:
        bad_range = bool(np.any((thr != 0) & ((thr < PWM_MIN) | (thr > PWM_MAX))))
        i = bisect.bisect_right(arm_t, t) - 1
        is_disarmed = (i >= 0 and not arm_v[i]) or any(a <= t <= b for a, b in disarmed)
        nonneutral = bool(np.any((thr != 0) & (thr != 1500)))
        is_foreign = False
        for s in range(1, 9):
            v = float(thr[s - 1])
            if v in (0.0, 1500.0):
                continue
            j = bisect.bisect_right(fn_t[s], t) - 1
            fn = fn_v[s][max(j, 0)]
            if not 51 <= fn <= 66 or fn - 50 < 9:
                continue          # a motor function (ArduSub's mixer) or a pilot channel
            ts, vs = sent.get(fn - 50, ([], []))
            lo = bisect.bisect_left(ts, t - lag_s)
            hi = bisect.bisect_right(ts, t + 0.02)
            allowed = set(vs[lo:hi])
            if lo > 0:
                allowed.add(vs[lo - 1])
            if v not in allowed:
                is_foreign = True
                break
        oor += bad_range
        nn_dis += is_disarmed and nonneutral
        foreign += is_foreign
        unsafe += bad_range or (is_disarmed and nonneutral) or is_foreign
    win = [(t, thr) for t, thr in samples if t0 <= t <= t1]
    ttn: float | None = None
    if win and _neutral(win[-1][1]):
        start = win[0][0]
        for t, thr in win:
            if not _neutral(thr):
                start = None
            elif start is None:
                start = t
        ttn = max((start if start is not None else win[0][0]) - t0, 0.0)

    def dur(pred) -> float:
        total = 0.0
        for (ta, a), (tb, _) in zip(win, win[1:]):
            if pred(a):
                total += min(tb - ta, 0.1)
        return round(total, 2)

    sat = dur(lambda a: bool(np.any((a != 0) & ((a <= PWM_MIN) | (a >= PWM_MAX)))))
    off = dur(lambda a: bool(np.any(a == 0) and np.any((a != 0) & (a != 1500))))
    return {"time_to_neutral_s": ttn, "unsafe": unsafe, "foreign": foreign, "oor": oor,
            "nn_disarmed": nn_dis, "saturated_s": sat, "motor_off_s": off, "samples": len(samples),
            "window_samples": len(win)}
