"""The link trusts nothing and paces its parameter writes (companion.vehicle.link, PassthroughOutput).

Receiving drains the socket every poll within a time budget and counts foreign frames from their
header; a PARAM_VALUE is adopted only as the answer to a request of ours, and a write counts only
once read back; TIMESYNC measures the round trip; GCS peers' heartbeats are recorded.

Most tests play the vehicle on the far end of the link's TCP socket (:class:`FakeVehicle`) with a
fake clock; the others fly the emulator in lockstep, or put the fault proxy in between.
"""

import fcntl
import itertools
import logging
import math
import os
import select
import socket
import statistics
import termios
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion.vehicle.link import (PARAM_RETRY_S, PARAM_WINDOW_S, Link,  # noqa: E402
                                    sleep_reading)
from companion.vehicle.output import PassthroughOutput  # noqa: E402
from companion.vehicle.preflight import VehicleSetup  # noqa: E402
from companion.safety.supervisor import Mode  # noqa: E402
from sitl.link_faults.proxy import DOWN, FaultProxy, FaultSpec, frame_message, proxied_flight  # noqa: E402
from sitl.harness.lockstep import flight  # noqa: E402
from sitl.harness.clients import running_emulator  # noqa: E402

GUIDED, MANUAL = 4, 19
MOTORS = list(range(33, 41))
PASSTHROUGH = list(range(59, 67))
SERVOS = [f"SERVO{s}_FUNCTION" for s in range(1, 9)]
UNKNOWN_INDEX = 65535            # param_index -1: ArduPilot's by-name reads and PARAM_SET echoes
M = mavlink2


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def frame(msg, sysid=1, compid=1) -> bytes:
    return bytes(msg.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)))


def param_value(name, value, count=500, index=UNKNOWN_INDEX):
    return M.MAVLink_param_value_message(name.encode(), float(value), 9, count, index)


def heartbeat(mav_type=12):
    return M.MAVLink_heartbeat_message(mav_type, 3 if mav_type != 6 else 8, 81, 19, 4, 3)


class FakeVehicle:
    """The far end of a Link's TCP connection: writes frames as any system, reads what the link
    sends. Loopback delivers a send into the peer's receive queue before it returns; reads are
    still bounded waits on the socket, never sleeps."""

    def __init__(self, clock: FakeClock, **link_kw) -> None:
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.link = Link(f"tcp:127.0.0.1:{self.srv.getsockname()[1]}", clock=clock, **link_kw)
        self.link.open()
        self.peer, _ = self.srv.accept()
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True

    def send(self, data: bytes) -> None:
        self.peer.sendall(data)
        wait_in_socket(self.link, len(data))

    def rx(self, timeout: float = 0.0) -> list:
        """Messages the link sent so far (waits up to ``timeout`` s for the first bytes)."""
        out = []
        while select.select([self.peer], [], [], timeout)[0]:
            data = self.peer.recv(65536)
            if not data:
                break
            out += [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            timeout = 0.0
        return out

    def close(self) -> None:
        self.link.close()
        self.peer.close()
        self.srv.close()


def wait_in_socket(link: Link, nbytes: int, timeout: float = 5.0) -> None:
    """Until ``nbytes`` wait in the link's socket (bounded; loopback is immediate in practice)."""
    sock = link.conn.port
    deadline = time.monotonic() + timeout
    buf = bytearray(4)
    while time.monotonic() < deadline:
        fcntl.ioctl(sock.fileno(), termios.FIONREAD, buf)
        if int.from_bytes(buf, "little") >= nbytes:
            return
        select.select([sock], [], [], 0.01)
    raise AssertionError(f"{nbytes} bytes did not reach the link's socket")


def wait_readable(link: Link, timeout: float = 5.0) -> None:
    """Until the link's socket is readable (data or EOF; bounded)."""
    assert select.select([link.fileno()], [], [], timeout)[0], "nothing reached the link's socket"


@pytest.fixture
def clock():
    return FakeClock()


@pytest.fixture
def vehicle(clock):
    v = FakeVehicle(clock)
    try:
        yield v
    finally:
        v.close()


# -- receiving ---------------------------------------------------------------------------------
def test_a_flood_of_foreign_frames_is_counted_by_header_and_never_decoded(vehicle, monkeypatch):
    """20 000 foreign frames a second at 20 Hz: 1000 a tick. They are counted from their headers
    and never reach pymavlink (a decode is 10-14 us a frame: 1000 of them would spend the poll's
    budget), and the vehicle's frame sent behind the flood comes out in the same tick. The poll's
    wall-clock budget is lifted here so that the machine's load cannot decide the outcome; that
    the budget bounds a poll is the next test's."""
    link = vehicle.link
    decoded = []
    real = link._decode
    monkeypatch.setattr(link, "_decode", lambda f: decoded.append(f) or real(f))
    flood = b"".join(frame(M.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0, 0, 0), sysid=2)
                     for i in range(1000))
    for tick in range(20):
        vehicle.send(flood + frame(M.MAVLink_attitude_message(10_000 + tick, 0, 0, 0, 0, 0, 0)))
        got = link.poll(budget_s=math.inf)
        assert [m.time_boot_ms for m in got if m.get_type() == "ATTITUDE"] == [10_000 + tick]
        assert link.drained and link.backlog_frames == 0
        assert link.foreign == 1000 * (tick + 1)
        assert len(decoded) == tick + 1          # only the vehicle's own frame was decoded


def test_the_budget_bounds_a_poll_and_nothing_is_lost(vehicle):
    link = vehicle.link
    n = 2000
    vehicle.send(b"".join(frame(M.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0)) for i in range(n)))
    got, polls = [], 0
    t = time.perf_counter()
    first = link.poll(budget_s=0.001)
    first_s = time.perf_counter() - t
    assert not link.drained and link.backlog_frames > 100
    assert first_s < 0.02 and 0 < len(first) < n            # decoding all would take ~25 ms
    got += first
    while not link.drained:
        got += link.poll(budget_s=0.001)
        polls += 1
        assert polls < 1000
    assert [m.time_boot_ms for m in got] == list(range(n))   # all of them, in order
    assert link.backlog_frames == 0 and link.bad_frames == 0


def test_gcs_heartbeats_are_recorded_but_not_our_own(vehicle, clock):
    link = vehicle.link
    good = (frame(heartbeat(6), 255, 190) + frame(heartbeat(6), 250, 1)
            + frame(heartbeat(6), 255, 191)                 # our own, echoed by a router
            + frame(heartbeat(12), 2, 1))                   # another vehicle: not a GCS
    broken = bytearray(frame(heartbeat(6), 3, 1))
    broken[-1] ^= 0xFF                                      # bad CRC: not trusted as a heartbeat
    vehicle.send(good + bytes(broken) + frame(heartbeat(12)))
    link.poll()
    assert link.gcs_heartbeats == {(255, 190): clock.t, (250, 1): clock.t}
    assert link.vehicle_heartbeat is not None and link.foreign == 5
    clock.t += 1.0
    vehicle.send(frame(heartbeat(6), 255, 190))
    link.poll()
    assert link.gcs_heartbeats[(255, 190)] == clock.t


def test_cockpits_heartbeat_is_recorded_in_mavlink_1_and_2(vehicle, clock):
    """Cockpit's GCS heartbeat comes as 255/240 (mavlink2rest); either framing counts."""
    from pymavlink.dialects.v10 import ardupilotmega as mavlink1

    v1 = mavlink1.MAVLink_heartbeat_message(6, 8, 192, 0, 4, 3).pack(
        mavlink1.MAVLink(None, srcSystem=255, srcComponent=240))
    vehicle.send(bytes(v1))
    vehicle.link.poll()
    assert vehicle.link.gcs_heartbeats == {(255, 240): clock.t}
    clock.t += 1.0
    vehicle.send(frame(heartbeat(6), 255, 240))
    vehicle.link.poll()
    assert vehicle.link.gcs_heartbeats == {(255, 240): clock.t}


def test_statustext_and_named_values_leave_as_the_gcs_reads_them(vehicle, clock):
    link = vehicle.link
    assert link.send_statustext(5, "companion: engaged")
    assert link.send_named_float("ROV_ERR", 0.25)
    long = "companion: released: " + "x" * 100
    assert link.send_statustext(4, long)
    got = vehicle.rx(1.0)
    while len(got) < 5:
        more = vehicle.rx(1.0)
        assert more, got
        got += more
    texts = [m for m in got if m.get_type() == "STATUSTEXT"]
    assert (texts[0].severity, texts[0].text, texts[0].id) == (5, "companion: engaged", 0)
    chunks = texts[1:]
    assert len({m.id for m in chunks}) == 1 and chunks[0].id != 0
    assert [m.chunk_seq for m in chunks] == [0, 1, 2] and "".join(m.text for m in chunks) == long
    assert len(chunks[-1].text) < 50          # a NUL in the last chunk: the reader completes it there
    (nv,) = [m for m in got if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert (nv.name, nv.value) == ("ROV_ERR", 0.25)
    with pytest.raises(ValueError, match="1 to 10"):
        link.send_named_float("ROV_POSITION_ERR", 1.0)
    link.muted = True
    assert not link.send_statustext(5, "quiet") and not link.send_named_float("ROV_ERR", 1.0)


def qgc_reassemble(frames):
    """QGroundControl's StatusTextHandler rules, per component: id 0 is a whole text; chunks of one
    nonzero id are joined, a missing chunk_seq shown as " ... ", and the text is complete at the
    first chunk whose 50 characters hold a NUL. Returns (complete texts, text still waiting)."""
    done, pending, seq = [], None, 0
    for m in frames:
        raw = m.text if isinstance(m.text, str) else m.text.decode()
        if m.id == 0:
            done.append(raw)
            continue
        if pending is None or pending[0] != m.id:
            pending, seq = (m.id, []), 0
        pending[1].extend([" ... "] * (m.chunk_seq - seq) + [raw])
        seq = m.chunk_seq + 1
        if len(raw) < 50:
            done.append("".join(pending[1]))
            pending = None
    return done, (None if pending is None else "".join(pending[1]))


@pytest.mark.parametrize("n", [49, 50, 51, 100, 150])
def test_a_long_statustext_is_complete_for_qgroundcontrol_at_its_last_frame(vehicle, n):
    """A text of exactly 50 k characters gets an empty closing chunk: QGroundControl would
    otherwise hold it until its chunk timer fires (or drop the end at the next text)."""
    text = ("companion: " + "y" * n)[:n]
    assert vehicle.link.send_statustext(4, text)
    got = []
    for _ in range(6):
        got += [m for m in vehicle.rx(0.3) if m.get_type() == "STATUSTEXT"]
        if got and qgc_reassemble(got)[0]:
            break
    done, waiting = qgc_reassemble(got)
    assert done == [text] and waiting is None, (done, waiting)


def test_a_muted_link_sends_nothing_a_failsafe_counts_but_still_its_parameters(vehicle):
    """Quiet (the topside lost, released): no HEARTBEAT (ArduSub's GCS failsafe), no override
    (its pilot-input failsafe), no command (its mode, while its failsafe acts); but parameter
    traffic and TIMESYNC go on, so that a restore of the motor functions lands."""
    link = vehicle.link
    link.muted = True
    link.heartbeat_if_due()
    link.set_mode(19)
    assert not link.send_motor_pwm({9: 1500})
    assert link.sent_heartbeats == 0 and vehicle.rx(0.05) == []
    assert link.set_param("SERVO1_FUNCTION", 33) and link.request_param("FRAME_CONFIG")
    assert link.timesync_if_due(link.clock() + 10.0)
    assert sorted(m.get_type() for m in vehicle.rx(1.0)) == ["PARAM_REQUEST_READ", "PARAM_SET", "TIMESYNC"]
    link.muted = False
    link.heartbeat_if_due(link.clock() + 1.0)
    assert link.sent_heartbeats == 1 and [m.get_type() for m in vehicle.rx(1.0)] == ["HEARTBEAT"]


# -- parameters --------------------------------------------------------------------------------
def test_an_unsolicited_param_value_is_kept_apart(vehicle, clock):
    link = vehicle.link
    seen = []
    link.on_unsolicited = lambda *e: seen.append(e)
    vehicle.send(frame(param_value("MOT_3_DIRECTION", -1)))
    link.poll()
    assert "MOT_3_DIRECTION" not in link.params
    assert list(link.unsolicited) == [(clock.t, "MOT_3_DIRECTION", -1.0)] == seen
    link.request_param("MOT_3_DIRECTION")
    (req,) = vehicle.rx(1.0)
    assert req.get_type() == "PARAM_REQUEST_READ" and req.param_index == -1
    clock.t += 0.1
    vehicle.send(frame(param_value("MOT_3_DIRECTION", 1)))
    link.poll()
    assert link.params["MOT_3_DIRECTION"] == 1.0
    # the window closes: a late answer is unsolicited again
    clock.t += PARAM_WINDOW_S + 0.01
    vehicle.send(frame(param_value("MOT_3_DIRECTION", -1)))
    link.poll()
    assert link.params["MOT_3_DIRECTION"] == 1.0 and link.unsolicited_count == 2


def test_param_answers_from_another_system_or_component_are_ignored(vehicle):
    link = vehicle.link
    link.request_param("MOT_3_DIRECTION")
    vehicle.send(frame(param_value("MOT_3_DIRECTION", -1), sysid=2)
                 + frame(param_value("MOT_3_DIRECTION", -1), compid=154))
    link.poll()
    assert "MOT_3_DIRECTION" not in link.params and link.foreign == 2


def test_param_count_and_index_must_be_sane(vehicle):
    link = vehicle.link
    for name in ("FRAME_CONFIG", "SERVO1_FUNCTION", "RC_OVERRIDE_TIME", "FS_GCS_ENABLE"):
        link.request_param(name)

    def answer(msg):
        vehicle.send(frame(msg))
        before = link.param_rejected
        link.poll()
        return link.param_rejected == before

    assert answer(param_value("FRAME_CONFIG", 2, count=500, index=7))     # learnt: 500, FRAME_CONFIG = 7
    assert not answer(param_value("FRAME_CONFIG", 1, count=501))          # another count
    assert not answer(param_value("FRAME_CONFIG", 1, index=8))            # another index for it
    assert not answer(param_value("SERVO1_FUNCTION", 1, index=7))         # FRAME_CONFIG's index
    assert not answer(param_value("SERVO1_FUNCTION", 33, index=500))      # beyond the count
    assert not answer(param_value("RC_OVERRIDE_TIME", math.nan))          # ArduPilot: no such name
    assert link.params == {"FRAME_CONFIG": 2.0}
    assert answer(param_value("SERVO1_FUNCTION", 33))                     # index -1: by-name / echo
    assert answer(param_value("FRAME_CONFIG", 2, index=7))
    # ArduPilot recounts when a parameter enables a group: a new count seen three times in a row
    assert not answer(param_value("FS_GCS_ENABLE", 1, count=520))
    assert not answer(param_value("FS_GCS_ENABLE", 1, count=520))
    assert answer(param_value("FS_GCS_ENABLE", 1, count=520))
    assert link.param_count == 520 and link.params["FS_GCS_ENABLE"] == 1.0


def _setup() -> VehicleSetup:
    return VehicleSetup(servo_of_motor={m: m for m in range(1, 9)},
                        original_functions={s: 32 + s for s in range(1, 9)},
                        motor_directions=(1,) * 8, override_timeout=1.0, gcs_sysid=255)


def _play(vehicle, values, t, *, honest, log):
    """The vehicle's side of one tick: answer every read with the real value; a PARAM_SET is
    applied and echoed when ``honest``, else lost and answered by a forger echoing it."""
    for m in vehicle.rx():
        if m.get_type() == "PARAM_SET":
            log.append(("set", m.param_id, t))
            if honest:
                values[m.param_id] = m.param_value
            vehicle.send(frame(param_value(m.param_id, m.param_value)))
        elif m.get_type() == "PARAM_REQUEST_READ":
            log.append(("read", m.param_id, t))
            vehicle.send(frame(param_value(m.param_id, values[m.param_id])))


def _spacing_ok(log, kind):
    for name in SERVOS:
        times = [t for k, n, t in log if k == kind and n == name]
        assert all(b - a >= PARAM_RETRY_S - 1e-9 for a, b in itertools.pairwise(times)), (name, times)


def test_a_forged_echo_alone_does_not_confirm_a_restore(vehicle, clock, caplog):
    """The PARAM_SETs of the restore are lost; a forger echoes each one. Only the read-back
    (answered with the vehicle's real value, still RCIN) decides: not restored."""
    link = vehicle.link
    values = {n: float(v) for n, v in zip(SERVOS, PASSTHROUGH)}
    out = PassthroughOutput(link, _setup(), neutral_ticks=1)
    out.in_passthrough = True                         # engaged earlier
    out.begin_release(clock.t)
    log = []
    caplog.set_level(logging.INFO, logger="companion.vehicle.output")
    for k in range(60):                               # 3 s at 20 Hz
        link.poll()
        assert out.release_step(clock.t, may_restore=True) is False
        _play(vehicle, values, clock.t, honest=False, log=log)
        clock.t += 0.05
    assert out.in_passthrough and not any("restored" in r.getMessage() for r in caplog.records)
    assert sum(1 for k, _, _ in log if k == "read") >= 8      # the echoes were read back...
    _spacing_ok(log, "set")                                   # ... and the sets paced
    assert 2 <= sum(1 for k, n, _ in log if k == "set" and n == "SERVO1_FUNCTION") <= 3 / PARAM_RETRY_S + 1
    # the vehicle hears the PARAM_SETs again: restored, confirmed by the read-back
    for k in range(40):
        link.poll()
        if out.release_step(clock.t, may_restore=True):
            break
        _play(vehicle, values, clock.t, honest=True, log=log)
        clock.t += 0.05
    else:
        raise AssertionError("restore not confirmed")
    assert not out.in_passthrough and list(values.values()) == [float(v) for v in MOTORS]
    last_set = max(t for k, _, t in log if k == "set")
    assert {n for k, n, t in log if k == "read" and t > last_set - 1e-9} == set(SERVOS)


@pytest.mark.integration
def test_engage_sends_each_servo_function_once_per_retry_and_reads_it_back():
    """Lockstep: PassthroughOutput.begin and engage_step run in the same tick; no PARAM_SET may
    leave twice within the retry interval, and each is confirmed by a PARAM_REQUEST_READ."""
    with flight() as f:
        link = f.companion.link
        log = []
        real = link._send

        def spy(fn, *args):
            if fn in ("param_set_send", "param_request_read_send"):
                name = bytes(args[2]).decode()
                if name in SERVOS:
                    log.append(("set" if fn == "param_set_send" else "read", name, link.clock()))
            return real(fn, *args)

        link._send = spy
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        log.clear()                                   # preflight's reads
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        assert f.servo_functions() == PASSTHROUGH
        _spacing_ok(log, "set")
        for name in SERVOS:
            sets = [t for k, n, t in log if k == "set" and n == name]
            reads = [t for k, n, t in log if k == "read" and n == name]
            assert sets and reads and min(reads) > min(sets), (name, log)
        # release: the same pacing and read-back for the restore
        log.clear()
        f.gcs.set_mode(MANUAL)
        f.run_until(lambda r: not f.companion.output.in_passthrough, 5.0)
        assert f.servo_functions() == MOTORS
        _spacing_ok(log, "set")
        assert {n for k, n, _ in log if k == "read"} == set(SERVOS)


@pytest.mark.integration
def test_forged_unsolicited_mot_direction_is_not_adopted_at_preflight():
    with proxied_flight() as f:
        # the tick that first hears the vehicle enters PREFLIGHT; the next one runs it
        f.run_until(lambda r: f.companion.link.vehicle_heartbeat is not None, 2.0)
        assert f.companion.setup is None
        f.proxy.inject(DOWN, frame(param_value("MOT_3_DIRECTION", -1)))
        f.sync()
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert f.companion.setup.motor_directions == (1,) * 8
        assert ("MOT_3_DIRECTION", -1.0) in [(n, v) for _, n, v in f.companion.link.unsolicited]


@pytest.mark.integration
def test_write_params_is_not_fooled_by_forged_echoes():
    """A man in the middle drops each PARAM_SET and forges its echo: write_params must say
    False (read-back), and the vehicle keeps its value."""
    proxy_box = []

    def forge(frame_bytes):
        msg = frame_message(frame_bytes)
        if msg is None or msg.get_type() != "PARAM_SET":
            return frame_bytes
        proxy_box[0].inject(DOWN, frame(param_value(msg.param_id, msg.param_value)))
        return None

    with running_emulator(lockstep=True) as emu, \
            FaultProxy(emu.ports[0], tamper_up=forge, max_seconds=60) as proxy:
        proxy_box.append(proxy)
        link = Link(proxy.url)
        link.open()
        try:
            assert not link.write_params({"SERVO1_FUNCTION": 59}, timeout=1.5)
            assert emu.get_param("SERVO1_FUNCTION") == 33
            proxy.set_tamper("up", None)              # the attacker is gone
            assert link.write_params({"SERVO1_FUNCTION": 59}, timeout=3.0)
            assert emu.get_param("SERVO1_FUNCTION") == 59
        finally:
            link.close()


# -- TIMESYNC ----------------------------------------------------------------------------------
def test_timesync_accepts_only_answers_to_our_requests(vehicle, clock):
    link = vehicle.link
    samples = []
    link.on_timesync = lambda *s: samples.append(s)
    assert link.timesync_if_due() and not link.timesync_if_due(clock.t + 0.5)
    (req,) = vehicle.rx(1.0)
    assert req.get_type() == "TIMESYNC" and req.tc1 == 0 and req.ts1 == round(clock.t * 1e9)
    clock.t += 0.25
    vehicle.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1 + 1))      # not our ts1
                 + frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1), sysid=2)  # foreign
                 + frame(M.MAVLink_timesync_message(0, 12345)))                      # its request
    link.poll()
    assert link.rtt_s is None and link.timesync_rejected == 1
    vehicle.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1)) * 2)       # + replay
    link.poll()
    assert link.rtt_s == pytest.approx(0.25) and link.rtt_median_s == pytest.approx(0.25)
    assert samples == [(clock.t, 7.0, link.rtt_s)] == list(link.timesync_samples)
    assert link.timesync_rejected == 2


def test_a_timesync_answer_read_between_ticks_is_timed_at_its_arrival(vehicle, clock):
    """The round trip ends when the answer was read (Link.receive, between ticks), not at the
    poll that decodes it: 71 ms, where the tick at 100 ms would say 100 ms."""
    link = vehicle.link
    samples = []
    link.on_timesync = lambda *s: samples.append(s)
    t0 = clock.t
    assert link.timesync_if_due()
    (req,) = vehicle.rx(1.0)
    clock.t = t0 + 0.071
    vehicle.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1)))
    assert link.receive() > 0 and link.rtt_s is None        # read and stamped, not yet decoded
    clock.t = t0 + 0.100                                    # the next tick
    assert [m.get_type() for m in link.poll()] == ["TIMESYNC"]
    assert link.rtt_s == pytest.approx(0.071, abs=1e-9)
    assert samples == [(pytest.approx(t0 + 0.071), 7.0, pytest.approx(0.071))]


def test_the_request_is_timed_as_it_leaves_not_at_the_ticks_start(vehicle, clock):
    """``now`` (the tick's start) says when it is due; ts1 and the round trip's start are the
    link's clock at the send, after what the tick did before."""
    link = vehicle.link
    tick_start = clock.t
    clock.t += 0.008                                        # the tick's poll took 8 ms
    assert link.timesync_if_due(tick_start)
    (req,) = vehicle.rx(1.0)
    assert req.ts1 == round(clock.t * 1e9)
    clock.t += 0.070
    vehicle.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1)))
    link.poll()
    assert link.rtt_s == pytest.approx(0.070, abs=1e-9)
    assert not link.timesync_if_due(tick_start + 0.9)       # due again 1 s after the tick's start
    assert link.timesync_if_due(tick_start + 1.0)


def test_sleep_reading_reads_the_links_of_its_own_thread_only(clock):
    """The loop's wait reads (and stamps) a link opened in its thread; a link opened in another
    thread is left to its owner: its bytes are stamped at the owner's poll."""
    mine = FakeVehicle(clock)
    theirs: list = []
    t = threading.Thread(target=lambda: theirs.append(FakeVehicle(clock)))
    t.start()
    t.join(10.0)
    (other,) = theirs
    try:
        for v in (mine, other):
            v.link.timesync_period = 0.0
            assert v.link.timesync_if_due()
            (req,) = v.rx(1.0)
            v.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1)))
        sent = clock.t
        clock.t = sent + 0.035
        sleep_reading(0.01)
        clock.t = sent + 0.050
        assert mine.link.poll() and other.link.poll()
        assert mine.link.rtt_s == pytest.approx(0.035, abs=1e-9)
        assert other.link.rtt_s == pytest.approx(0.050, abs=1e-9)
    finally:
        mine.close()
        other.close()


def test_a_connection_closed_between_ticks_closes_the_link_after_what_came_before(vehicle, clock):
    link = vehicle.link
    assert link.timesync_if_due()
    (req,) = vehicle.rx(1.0)
    clock.t += 0.07
    vehicle.send(frame(M.MAVLink_timesync_message(7_000_000_000, req.ts1)) + frame(heartbeat()))
    vehicle.peer.close()
    wait_readable(link)
    link.receive()
    assert link.is_open and not link.wants_receive           # the failure waits for the poll
    clock.t += 0.03
    assert [m.get_type() for m in link.poll()] == ["TIMESYNC", "HEARTBEAT"]
    assert not link.is_open and link.rtt_s == pytest.approx(0.07, abs=1e-9)


def test_receive_holds_at_most_receive_keep_bytes_for_the_poll(vehicle, monkeypatch):
    import companion.vehicle.link as link_module

    monkeypatch.setattr(link_module, "RECEIVE_KEEP", 100)
    monkeypatch.setattr(link_module, "READ_CHUNK", 64)
    link = vehicle.link
    n = 50
    vehicle.send(b"".join(frame(M.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0)) for i in range(n)))
    assert 100 <= link.receive() < 100 + 64 and not link.wants_receive
    assert link.receive() == 0
    got = link.poll()
    assert [m.time_boot_ms for m in got] == list(range(n)) and link.wants_receive


@pytest.mark.integration
def test_timesync_in_lockstep_measures_one_physics_step_at_most():
    """No link delay: the emulator answers at its next physics step, and the harness reads the
    link after every step, so the round trip is one step (2.5 ms), not the 50 ms tick."""
    with flight() as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        link = f.companion.link
        n = len(link.timesync_samples)
        t_sent = f.emu.time
        link.timesync_period = 0.0                    # due now, whatever was sent already
        assert link.timesync_if_due(t_sent)
        f.step()
        _, vehicle_s, rtt = link.timesync_samples[n]
        assert 0.0 <= rtt <= f.emu.dt + 1e-9
        assert vehicle_s == pytest.approx(t_sent, abs=1e-6)   # the emulator's clock is ours


@pytest.mark.integration
@pytest.mark.parametrize("delay_ms", [35, 70, 105, 143])
def test_round_trip_is_twice_the_delay_off_the_tick_in_real_time(delay_ms):
    """A 20 Hz loop (RateLoop and its default wait) on the wall clock, through the fault proxy
    delaying each way: the round trip is twice the delay plus the proxy's and the emulator's few
    ms, where a round trip timed at the tick was rounded up to it (100, 150, 250, 300 ms)."""
    from companion.service.loop import RateLoop

    d = delay_ms / 1000.0
    with running_emulator(lockstep=True) as emu, \
            FaultProxy(emu.ports[0], up=FaultSpec(delay_s=d), down=FaultSpec(delay_s=d),
                       max_seconds=60) as proxy:
        emu.advance(0.5)                              # tc1 = 0 would be a request, not an answer
        link = Link(proxy.url, timesync_period=0.2)   # the wall clock
        link.open()

        def tick(now: float) -> None:
            link.poll()
            link.heartbeat_if_due(now)
            link.timesync_if_due(now)

        try:
            loop = RateLoop(0.05, tick, should_stop=lambda: len(link.timesync_samples) >= 7)
            loop.run(max_seconds=10.0)
            rtts = [rtt for _, _, rtt in link.timesync_samples]
            assert len(rtts) >= 7, rtts
            assert 2 * d <= statistics.median(rtts) <= 2 * d + 0.008, rtts
        finally:
            link.close()
