"""rov-sitl over loopback with a plain pymavlink client, in lockstep (deterministic, no sleeps).

What a GCS or the companion sees: ArduSub's heartbeat, arming, modes, parameters, the MANUAL
mixer, RC passthrough and its quirks, failsafes, stream rates, robustness against bad input.
"""

import os
import socket
import threading

import numpy as np
import pytest

from sitl.emulator.core import MSG_IDS
from sitl.world.sensors import earth_velocity
from sitl.emulator.server import mavlink2
from sitl.harness.clients import RELEASE_HIGH, MavClient, running_emulator

pytestmark = pytest.mark.integration   # drives the emulator, a subprocess or a simulation

PASSTHROUGH = {f"SERVO{n}_FUNCTION": 58 + n for n in range(1, 9)} | {"SCR_ENABLE": 0}   # SERVO1..8 -> RCIN9..16 [4], no reboot guard
NEUTRAL_9_16 = {ch: 1500 for ch in range(9, 17)}


@pytest.fixture
def emu():
    with running_emulator(lockstep=True) as e:
        yield e


@pytest.fixture
def gcs(emu):
    with MavClient(emu.ports[0]) as c:
        yield c


def fly(emu, send, seconds, every=0.1):
    """Advance lockstep time, calling ``send()`` every ``every`` s (a pilot or a companion)."""
    for _ in range(int(round(seconds / every))):
        send()
        emu.advance(every)


def last(gcs, mtype):
    """The newest message of ``mtype`` received so far (after draining the socket)."""
    m_last = None
    while True:
        m = gcs.conn.recv_match(type=mtype, blocking=False)
        if m is None:
            return m_last
        m_last = m


# -- identity, arming, modes ---------------------------------------------------------------------
def test_sees_a_submarine_heartbeat(emu, gcs):
    hb = gcs.wait_lockstep(emu, "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status) == \
        (12, 3, 81, 19, 3)                                      # ArduSub SITL [8]
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.get_msgbuf()[0] == 0xFD                           # MAVLink 2 frame


def test_arms_and_disarms_with_ack(emu, gcs):
    ack = gcs.arm()
    assert ack.result == 0 and ack.target_system == 255
    hb = gcs.wait_lockstep(emu, "HEARTBEAT", lambda m: m.base_mode & 128)
    assert (hb.base_mode, hb.system_status) == (209, 4)
    assert emu.snapshot().armed
    assert gcs.disarm().result == 0
    hb = gcs.wait_lockstep(emu, "HEARTBEAT")
    assert hb.base_mode == 81 and not emu.snapshot().armed


def test_sets_modes(emu, gcs):
    assert gcs.set_mode(4).result == 0                          # GUIDED
    hb = gcs.wait_lockstep(emu, "HEARTBEAT", lambda m: m.custom_mode == 4)
    assert hb.base_mode == 81 | 8                               # GUIDED_ENABLED [5]
    gcs.mav.set_mode_send(1, 1, 2)                              # SET_MODE ALT_HOLD
    ack = gcs.wait("COMMAND_ACK", lambda m: m.command == 11)    # ArduPilot acks with id 11
    assert ack.result == 0
    assert gcs.wait_lockstep(emu, "HEARTBEAT", lambda m: m.custom_mode == 2)
    assert gcs.set_mode(5).result == 4                          # no such mode: FAILED
    assert gcs.set_mode(19).result == 0 and emu.snapshot().mode_name == "MANUAL"


def test_commands_for_another_system_are_not_handled(emu, gcs):
    gcs.mav.command_long_send(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)   # arm system 7
    gcs.mav.param_request_read_send(1, 1, b"FRAME_CONFIG", -1)      # handled in order after it
    assert gcs.wait(["COMMAND_ACK", "PARAM_VALUE"]).get_type() == "PARAM_VALUE"
    assert not emu.snapshot().armed
    assert gcs.command(31337).result == 3                       # unknown command: UNSUPPORTED


# -- parameters ----------------------------------------------------------------------------------
def test_reads_sets_and_rereads_params(emu, gcs):
    assert gcs.get_param("SERVO13_FUNCTION") == 0
    assert gcs.get_param("MOT_1_DIRECTION") == 1 and gcs.get_param("FRAME_CONFIG") == 2
    assert gcs.set_param("SERVO13_FUNCTION", 63) == 63
    assert gcs.get_param("SERVO13_FUNCTION") == 63
    assert emu.get_param("SERVO13_FUNCTION") == 63


def test_param_list_is_complete(emu, gcs):
    gcs.mav.param_request_list_send(1, 1)
    seen = {}
    while True:
        m = gcs.wait("PARAM_VALUE")
        seen[m.param_index] = m.param_id
        if len(seen) == m.param_count:
            break
    assert set(seen) == set(range(len(emu.params)))
    assert "SYSID_MYGCS" in seen.values() and "SR0_EXTRA1" in seen.values()


def test_profile_47_names_on_the_wire():
    with running_emulator(lockstep=True, profile="4.7") as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.get_param("MAV_GCS_SYSID") == 255
        assert gcs.get_param("MAV1_EXTRA1") == 10
        gcs.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        gcs.mav.param_request_read_send(1, 1, b"MAV_SYSID", -1)
        assert gcs.wait("PARAM_VALUE").param_id == "MAV_SYSID"   # the 4.5 name is unknown


def test_params_persist_across_restarts(tmp_path):
    f = tmp_path / "sub.params"
    with running_emulator(lockstep=True, params_file=f) as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.set_param("MOT_3_DIRECTION", -1) == -1
    with running_emulator(lockstep=True, params_file=f) as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.get_param("MOT_3_DIRECTION") == -1
        assert emu.physical_directions[2] == -1


# -- motion: MANUAL mixer and passthrough -------------------------------------------------------
def test_manual_forward_input_moves_forward(emu, gcs):
    gcs.arm()
    fly(emu, lambda: gcs.manual_control(x=500), 3.0)
    servo = last(gcs, "SERVO_OUTPUT_RAW")
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == \
        [1400, 1400, 1600, 1600]                                # observed on ArduSub SITL [8]
    x = emu.snapshot().x
    assert x[0] > 0.3 and abs(x[1]) < 0.05 and abs(x[5]) < 0.05 and abs(x[2] - 1.0) < 0.05


def test_passthrough_channel_13_moves_down_while_disarmed(emu, gcs):
    for name, value in PASSTHROUGH.items():
        gcs.set_param(name, value)
    pwm = {**NEUTRAL_9_16, 13: 1700}                     # thruster 5 (SERVO5 = RCIN13)
    fly(emu, lambda: gcs.override(pwm), 2.0)
    snap = emu.snapshot()
    assert not snap.armed                                       # passthrough ignores arming [8]
    assert snap.servo[4] == 1700 and list(snap.servo[:4]) == [1500] * 4
    assert snap.x[2] > 1.1                                      # deeper: motor 5 pushes down [1]
    servo = last(gcs, "SERVO_OUTPUT_RAW")
    assert servo.servo5_raw == 1700
    assert gcs.wait_lockstep(emu, "HEARTBEAT").base_mode == 81  # still disarmed


@pytest.mark.parametrize("sysid", [1, 200, 254])
def test_overrides_from_other_systems_are_ignored(emu, sysid):
    emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])
    with MavClient(emu.ports[0], source_system=sysid) as other:
        fly(emu, lambda: other.override({**NEUTRAL_9_16, 13: 1700}), 1.0)
    snap = emu.snapshot()
    assert snap.servo[4] == 0 and abs(snap.x[2] - 1.0) < 1e-6


def test_passthrough_goes_to_zero_after_override_time(emu, gcs):
    emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])
    emu.call(lambda e: e.params.set("RC_OVERRIDE_TIME", 3.0, save=False))   # ArduSub's default
    gcs.override({**NEUTRAL_9_16, 13: 1700})
    emu.advance(2.9)
    assert emu.snapshot().servo[4] == 1700
    emu.advance(0.2)                                            # past RC_OVERRIDE_TIME 3 s
    assert list(emu.snapshot().servo[:8]) == [0] * 8            # no pulse, as ArduSub [8]
    gcs.override({13: 1700})
    emu.advance(0.1)
    gcs.override({13: RELEASE_HIGH})                            # 65534 releases at once
    emu.advance(0.01)
    assert emu.snapshot().servo[4] == 0


def test_override_timeout_and_disarm_bring_mixer_outputs_to_1500(emu, gcs):
    gcs.set_param("FS_PILOT_INPUT", 0)
    gcs.set_param("RC_OVERRIDE_TIME", 3.0)                      # ArduSub's default
    gcs.arm()
    gcs.override({5: 1700})                                     # forward stick, channel 5
    emu.advance(0.1)
    assert list(emu.snapshot().servo[:4]) == [1300, 1300, 1700, 1700]
    emu.advance(3.0)                                            # RC_OVERRIDE_TIME expires
    snap = emu.snapshot()
    assert snap.armed and list(snap.servo[:8]) == [1500] * 8
    gcs.override({5: 1700})
    emu.advance(0.1)
    assert list(emu.snapshot().servo[:4]) != [1500] * 4
    gcs.disarm()
    emu.advance(0.01)
    assert list(emu.snapshot().servo[:8]) == [1500] * 8


def test_mot_direction_shows_a_companion_that_ignores_it():
    """A physically reversed motor 3 (MOT_3_DIRECTION = -1): ArduSub's MANUAL mixer applies it;
    the same forward PWM sent through passthrough, MOT_3_DIRECTION ignored, pushes motor 3 the
    wrong way: the vehicle turns and makes less headway."""
    forward = {9: 1400, 10: 1400, 11: 1600, 12: 1600, 13: 1500, 14: 1500, 15: 1500, 16: 1500}
    result = {}
    for d3 in (1, -1):
        with running_emulator(lockstep=True, params={"MOT_3_DIRECTION": d3}) as emu, \
                MavClient(emu.ports[0]) as gcs:
            gcs.arm()
            fly(emu, lambda: gcs.manual_control(x=500), 2.0)
            manual = emu.snapshot()
            emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])
            emu.call(lambda e: e.plant.__setattr__("x", np.r_[0, 0, 1.0, np.zeros(9)]))
            fly(emu, lambda: gcs.override(forward), 2.0)
            result[d3] = (manual, emu.snapshot())
    (m_ok, p_ok), (m_rev, p_rev) = result[1], result[-1]
    assert list(m_rev.servo[:4]) == [1400, 1400, 1400, 1600]    # the mixer flips motor 3
    assert list(p_rev.servo[:4]) == [1400, 1400, 1600, 1600]    # passthrough does not
    # straight ahead (the same headway but for the pack the first 2 s drained, sitl/world/battery.py)
    assert p_ok.x[0] == pytest.approx(m_ok.x[0], rel=1e-4) and abs(p_ok.x[5]) < 1e-9
    # reversed: MANUAL pushes motor 3 forward (its weaker reverse side of the asymmetric T200 [3],
    # so it drifts a little); the naive passthrough pushes it backwards
    assert m_rev.x[0] > 0.8 * m_ok.x[0]
    assert p_rev.x[0] < 0.65 * m_ok.x[0] and abs(p_rev.x[5]) > 1.5 * abs(m_rev.x[5])


def test_two_clients_see_the_same_vehicle(emu, gcs):
    with MavClient(emu.ports[0], source_system=254) as other:
        gcs.arm()
        for c in (gcs, other):
            assert c.wait_lockstep(emu, "HEARTBEAT", lambda m: m.base_mode & 128)


# -- failsafes ----------------------------------------------------------------------------------
def test_pilot_input_failsafe_disarms(emu, gcs):
    gcs.arm()
    text = gcs.wait_lockstep(emu, "STATUSTEXT", lambda m: "Lost manual control" in m.text)
    assert text.severity == 2 and not emu.snapshot().armed
    assert 2.9 <= emu.time <= 3.2                                 # FS_PILOT_TIMEOUT 3 s
    assert gcs.wait_lockstep(emu, "HEARTBEAT").system_status == 5


def test_gcs_failsafe_disarms_when_heartbeats_stop(emu, gcs):
    gcs.set_param("FS_PILOT_INPUT", 0)
    gcs.arm()
    fly(emu, gcs.heartbeat, 2.0, every=1.0)
    assert emu.snapshot().armed
    text = gcs.wait_lockstep(emu, "STATUSTEXT", lambda m: "heartbeat lost" in m.text)
    assert text.text == "MYGCS: 255, heartbeat lost" and not emu.snapshot().armed


# -- stream rates -----------------------------------------------------------------------------------
def count(emu, gcs, mtype, seconds):
    gcs.drain()
    n = 0
    for _ in range(int(seconds / 0.1)):
        emu.advance(0.1)
        while gcs.conn.recv_match(type=mtype, blocking=False) is not None:
            n += 1
    return n


def test_stream_rates_defaults_interval_and_data_stream(emu, gcs):
    att, lpos = MSG_IDS["ATTITUDE"], MSG_IDS["LOCAL_POSITION_NED"]
    assert abs(count(emu, gcs, "ATTITUDE", 2.0) - 20) <= 1        # default 10 Hz [8]
    assert abs(count(emu, gcs, "LOCAL_POSITION_NED", 2.0) - 6) <= 1   # default 3 Hz
    assert gcs.set_message_interval(att, 50).result == 0
    assert abs(count(emu, gcs, "ATTITUDE", 2.0) - 100) <= 1
    assert gcs.set_message_interval(lpos, -1).result == 0          # off
    assert count(emu, gcs, "LOCAL_POSITION_NED", 1.0) == 0
    gcs.mav.command_long_send(1, 1, 510, 0, att, 0, 0, 0, 0, 0, 0)   # GET_MESSAGE_INTERVAL
    assert gcs.wait("MESSAGE_INTERVAL").interval_us == 20000
    with MavClient(emu.ports[0]) as second:                      # persists for the next client [8]
        assert abs(count(emu, second, "ATTITUDE", 1.0) - 50) <= 1
    assert gcs.set_message_interval(att, 0).result == 0           # back to the default
    assert abs(count(emu, gcs, "ATTITUDE", 2.0) - 20) <= 1
    gcs.mav.request_data_stream_send(1, 1, 6, 5, 1)               # POSITION at 5 Hz
    emu.advance(0.01)
    assert gcs.get_param("SR0_POSITION") == 5
    assert abs(count(emu, gcs, "GLOBAL_POSITION_INT", 2.0) - 10) <= 1
    assert gcs.set_message_interval(999, 10).result == 4          # not streamed: FAILED


def test_telemetry_matches_the_true_state(emu, gcs):
    emu.call(lambda e: e.plant.__setattr__("x", np.r_[2.0, -1.0, 3.0, 0.1, -0.05, 2.0,
                                                      0.5, 0.0, 0.0, 0.0, 0.0, 0.2]))
    att = gcs.wait_lockstep(emu, "ATTITUDE")
    x = emu.snapshot().x
    # the message is at most one lockstep chunk (0.05 s) older than the snapshot
    assert att.yaw == pytest.approx(x[5], abs=0.015) and att.roll == pytest.approx(x[3], abs=0.01)
    pos = gcs.wait_lockstep(emu, "LOCAL_POSITION_NED")
    x = emu.snapshot().x
    assert pos.z == pytest.approx(x[2], abs=0.01)
    # earth-frame velocity (surge at yaw ~2 rad points north-west), not the body velocity
    v = earth_velocity(x)
    assert pos.vx < -0.1 and pos.vy > 0.2
    assert [pos.vx, pos.vy, pos.vz] == pytest.approx(list(v), abs=0.02)
    p2 = gcs.wait_lockstep(emu, "SCALED_PRESSURE2")
    depth = emu.snapshot().x[2]
    assert p2.press_abs == pytest.approx((101325 + 997 * 9.80665 * depth) / 100, abs=0.5)
    hud = gcs.wait_lockstep(emu, "VFR_HUD")
    assert hud.alt == pytest.approx(-emu.snapshot().x[2], abs=0.02)
    gpi = gcs.wait_lockstep(emu, "GLOBAL_POSITION_INT")
    assert gpi.lat > -35.363261e7 and gpi.relative_alt < 0      # north of the origin, below it


# -- lockstep over MAVLink, other endpoints ------------------------------------------------------
def test_lockstep_command_over_mavlink(emu, gcs):
    ack = gcs.advance(0.5)
    assert ack.result == 0 and emu.time == pytest.approx(0.5)
    assert gcs.advance(0.25).result == 0 and emu.time == pytest.approx(0.75)


def test_udp_endpoint_and_gcs_output():
    gcs_in = mavlink2.MAVLink(None)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    with running_emulator(lockstep=True, listen=["udp:127.0.0.1:0"],
                          gcs=f"udp:127.0.0.1:{rx.getsockname()[1]}") as emu:
        with MavClient(0, connect=f"udpout:127.0.0.1:{emu.ports[0]}", heartbeat=False) as c:
            c.heartbeat()                                        # a UDP client announces itself
            assert c.wait_lockstep(emu, "HEARTBEAT").type == 12
            assert c.get_param("FRAME_CONFIG") == 2
        emu.advance(1.1)
        msgs = gcs_in.parse_buffer(rx.recv(65535)) or []
        assert any(m.get_type() == "HEARTBEAT" for m in msgs)   # streamed to the GCS port
    rx.close()


# -- robustness -------------------------------------------------------------------------------------
def test_garbage_and_broken_clients_do_not_crash_it(emu, gcs):
    frame = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink2.MAVLink(None, 255))
    for payload in (os.urandom(50000), b"\xfd" * 3000, frame[:7], frame + frame[:-3]):
        s = socket.create_connection(("127.0.0.1", emu.ports[0]))
        s.sendall(payload)
        s.close()                                               # gone mid-frame
    s = socket.create_connection(("127.0.0.1", emu.ports[0]))
    s.sendall(bytes([0xFD, 9, 0, 0, 1, 255, 0, 0x39, 0x30, 0x00]) + os.urandom(11))  # unknown id
    emu.advance(0.5)
    s.close()
    emu.advance(0.1)
    assert emu.running and emu.error is None
    assert gcs.get_param("FRAME_CONFIG") == 2                   # still answering
    assert emu.snapshot().clients == 1


def test_a_flooding_client_does_not_stall_the_physics(emu, gcs):
    stop = threading.Event()
    flood = socket.create_connection(("127.0.0.1", emu.ports[0]))
    flood.settimeout(5.0)
    req = mavlink2.MAVLink_param_request_list_message(1, 1).pack(mavlink2.MAVLink(None, 255))
    junk = (os.urandom(4000) + req * 20) * 4

    def pump():
        sent = 0
        while not stop.is_set() and sent < 50_000_000:
            try:
                flood.sendall(junk)
            except OSError:
                return
            sent += len(junk)

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        t0 = emu.time
        emu.advance(2.0)
        assert emu.time == pytest.approx(t0 + 2.0)
        assert gcs.get_param("SYSID_MYGCS") == 255
        assert gcs.wait_lockstep(emu, "ATTITUDE")
    finally:
        stop.set()
        flood.close()
        th.join(5.0)
    assert emu.running and emu.error is None


def test_gcs_housekeeping_requests(emu, gcs):
    """What QGroundControl / MAVProxy ask at connect: version, mission list, time sync."""
    ack = gcs.command(512, 148)                                   # REQUEST_MESSAGE AUTOPILOT_VERSION
    assert ack.result == 0
    ver = gcs.wait("AUTOPILOT_VERSION")
    assert ver.flight_sw_version >> 16 == 0x0405 and ver.capabilities & (1 << 13)   # MAVLink 2
    gcs.mav.mission_request_list_send(1, 1)
    assert gcs.wait("MISSION_COUNT").count == 1            # home, item 0 (ArduSub 4.7 SITL)
    gcs.mav.timesync_send(0, 12345)
    assert gcs.wait("TIMESYNC").ts1 == 12345
    assert gcs.command(512, 30).result == 0 and gcs.wait("ATTITUDE")   # one-off telemetry


def test_sysid_change_applies_at_reboot(emu, gcs):
    assert gcs.set_param("SYSID_THISMAV", 7) == 7
    assert gcs.wait_lockstep(emu, "HEARTBEAT").get_srcSystem() == 1     # not before a reboot
    gcs.vehicle = None                                                  # the ack may come as 1 or 7
    assert gcs.command(mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == 0
    hb = gcs.wait_lockstep(emu, "HEARTBEAT", lambda m: m.get_srcSystem() == 7)
    assert hb.custom_mode == 19 and hb.base_mode == 81
    assert gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7).result == 0   # now as 7
