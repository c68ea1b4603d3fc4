"""Security (docs/ardusub.md section 10): MAVLink 2 signing on both sides, the key file, and who may command whom.

With signing on, unsigned and wrongly signed frames are refused and counted by the emulator
(commands, overrides) and by the companion (telemetry); a tampering or replaying man in the
middle (the fault proxy) is refused. Without signing, the companion still listens only to its
target system/component and the emulator takes overrides only from SYSID_MYGCS.
"""

import logging
import os

import numpy as np
import pytest

from companion.config import ConfigError
from companion.vehicle.link import Link
from companion.vehicle.signing import SigningKey, load_key, write_key_file
from companion.safety.supervisor import Mode
from sitl.link_faults.proxy import DOWN, UP, FaultSpec, bad_telemetry, build_frame, proxied_flight
from sitl.emulator.server import mavlink2
from sitl.harness.clients import MavClient, running_emulator

GUIDED, MANUAL = 4, 19
# left in passthrough at boot: a vehicle without the reboot guard (SCR_ENABLE 0)
PASSTHROUGH = {f"SERVO{s}_FUNCTION": 58 + s for s in range(1, 9)} | {"SCR_ENABLE": 0}


@pytest.fixture
def key(tmp_path):
    return write_key_file(tmp_path / "signing.key")


@pytest.fixture
def other_key(tmp_path):
    return write_key_file(tmp_path / "other.key")


# -- the key file -------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o606])
def test_key_readable_by_others_is_refused_in_one_line(tmp_path, mode):
    p = tmp_path / "k"
    write_key_file(p)
    secret = p.read_text().strip()
    os.chmod(p, mode)
    with pytest.raises(ConfigError) as info:
        load_key(p)
    msg = str(info.value)
    assert str(p) in msg and f"{mode:04o}" in msg and "chmod 600" in msg
    assert "\n" not in msg and secret not in msg


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_key_file_formats(tmp_path, mode):
    hexkey = tmp_path / "hex"
    hexkey.write_text("ab" * 32 + "\n")
    os.chmod(hexkey, mode)
    assert load_key(hexkey).secret == bytes([0xAB] * 32)
    phrase = tmp_path / "phrase"
    phrase.write_text("correct horse battery\n")
    os.chmod(phrase, mode)
    import hashlib
    assert load_key(phrase).secret == hashlib.sha256(b"correct horse battery").digest()


@pytest.mark.parametrize("content", ["", "short", "ab" * 31, "two\nlines of text"])
def test_bad_key_contents_are_one_line_errors(tmp_path, content):
    p = tmp_path / "k"
    p.write_text(content)
    os.chmod(p, 0o600)
    with pytest.raises(ConfigError) as info:
        load_key(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_missing_key_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_key(tmp_path / "nope.key")


def test_cli_bad_key_file_exits_2_without_the_key(tmp_path, capsys):
    from companion.service.cli import main

    p = tmp_path / "k"
    write_key_file(p)
    os.chmod(p, 0o644)
    assert main(["run", "--connect", "tcp:127.0.0.1:9", "--signing-key", str(p), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mode 0644" in err and p.read_text().strip() not in err


@pytest.mark.integration
def test_key_is_never_logged(key, caplog):
    caplog.set_level(logging.DEBUG)
    assert key.secret.hex() not in repr(key) and key.secret.hex() not in str(key)
    with running_emulator(lockstep=True, signing_key=key) as emu:
        link = Link(f"tcp:127.0.0.1:{emu.ports[0]}", signing_key=key.source)
        link.open()
        assert link.wait(lambda: link.vehicle_heartbeat is not None, 5.0)
        link.close()
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "signing on" in text
    assert key.secret.hex() not in text and repr(key.secret) not in text


# -- the emulator refuses ----------------------------------------------------------------------
def _signed_client(port, key: SigningKey | None, **kw):
    c = MavClient(port, heartbeat=False, **kw)
    if key is not None:
        c.conn.setup_signing(key.secret, sign_outgoing=True)
    return c


@pytest.mark.integration
def test_emulator_refuses_unsigned_and_wrongly_signed_commands(key, other_key):
    with running_emulator(lockstep=True, signing_key=key,
                          params={"FS_PILOT_INPUT": 0, **PASSTHROUGH}) as emu:
        with _signed_client(emu.ports[0], None) as plain, \
                _signed_client(emu.ports[0], other_key, source_system=254) as forger:
            for c in (plain, forger):
                c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)    # arm
                c.override({13: 1700})
                with pytest.raises(AssertionError):
                    c.wait("COMMAND_ACK", timeout=0.3)
            emu.advance(0.5)
            assert not emu.snapshot().armed and emu.snapshot().servo[4] == 0
            refused = emu.signing_refused
            assert refused["unsigned"] >= 2 and refused["bad_signature"] >= 2
        with _signed_client(emu.ports[0], key) as good:
            assert good.arm().result == 0
            good.override({13: 1700})
            emu.advance(0.1)
            snap = emu.snapshot()
            assert snap.armed and snap.servo[4] == 1700


# -- the companion with signing ------------------------------------------------------------------
def _engage(f, signed_gcs_key=None):
    if signed_gcs_key is not None:
        f.gcs.conn.setup_signing(signed_gcs_key.secret, sign_outgoing=True)
    f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    f.gcs.arm()
    f.gcs.set_mode(GUIDED)
    f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)


@pytest.mark.integration
def test_signed_companion_flies_a_signed_vehicle(key):
    with proxied_flight(emulator=dict(signing_key=key), signing_key=key.source) as f:  # link.signing_key
        assert f.companion.link.signing_key == key
        _engage(f, key)
        f.step(40)
        assert f.companion.supervisor.mode is Mode.ACTIVE
        assert f.companion.link.refused == (0, 0)
        assert f.emu.signing_refused == {"unsigned": 0, "bad_signature": 0}
        assert max(np.abs(np.array(f.thruster_pwm[-10:]) - 1500).max(axis=1)) > 20


@pytest.mark.integration
@pytest.mark.parametrize("vehicle_key", ["none", "other"])
def test_companion_refuses_unsigned_or_wrongly_signed_vehicle(key, other_key, vehicle_key):
    emu_key = None if vehicle_key == "none" else other_key
    with proxied_flight(emulator=dict(signing_key=emu_key)) as f:
        f.companion.link.signing_key = key
        f.step(int(2.0 / f.period))
        assert f.companion.supervisor.mode is Mode.WAIT_LINK
        assert f.companion.link.vehicle_heartbeat is None and not f.companion.gates.has_position
        unsigned, bad = f.companion.link.refused
        assert (unsigned if vehicle_key == "none" else bad) > 50
        if emu_key is not None:     # and the vehicle refused the companion's frames
            assert f.emu.signing_refused["bad_signature"] > 0


@pytest.mark.integration
def test_tampering_proxy_is_refused_and_the_companion_fails_safe(key):
    tamper = bad_telemetry("jump", "LOCAL_POSITION_NED", offset=20.0)
    tamper.active = False
    with proxied_flight(emulator=dict(signing_key=key), tamper_down=tamper) as f:
        f.companion.link.signing_key = key
        _engage(f, key)
        f.step(10)
        truth = f.emu.snapshot().x[:3]
        tamper.active = True
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 1.0)
        assert f.companion.supervisor.release_cause == "stale telemetry"
        f.step(20)
        assert tamper.count > 10 and f.companion.link.refused[0] >= tamper.count - 2
        # the forged positions never reached the estimate
        assert np.linalg.norm(f.companion.gates.position[:3] - truth) < 2.0
        assert all(r.pwm is None or np.all(r.pwm == 1500) for r in f.reports
                   if r.mode is not Mode.ACTIVE)


@pytest.mark.integration
def test_replayed_frames_are_refused(key):
    with proxied_flight(emulator=dict(signing_key=key), down=FaultSpec(duplicate=1.0, seed=3)) as f:
        f.companion.link.signing_key = key
        _engage(f, key)
        f.step(20)
        dup = f.proxy.stats(DOWN).duplicated
        assert f.companion.supervisor.mode is Mode.ACTIVE
        assert dup > 50 and f.companion.link.refused[1] >= dup - 5    # replays: bad signature


# -- who is obeyed -----------------------------------------------------------------------------
@pytest.mark.integration
def test_companion_ignores_other_systems_and_components():
    with proxied_flight() as f:
        _engage(f)
        before = f.companion.link.foreign
        att = f.companion.gates.att.accepted
        for sysid, compid in ((2, 1), (1, 154), (255, 1)):
            for seq in range(5):
                # roll 1.4 rad (in range, above max_tilt) and a disarmed vehicle heartbeat
                a = mavlink2.MAVLink_attitude_message(10**7 + seq, 1.4, 0, 0, 0, 0, 0)
                hb = mavlink2.MAVLink_heartbeat_message(12, 3, 81, 19, 3, 3)
                enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
                f.proxy.inject(DOWN, bytes(a.pack(enc)) + bytes(hb.pack(enc)))
            f.step()
        f.step(5)
        assert f.companion.link.foreign - before >= 30
        assert f.companion.supervisor.mode is Mode.ACTIVE and f.companion.armed
        assert abs(f.companion.gates.attitude[0]) < 0.2
        assert f.companion.gates.att.accepted > att


@pytest.mark.integration
def test_emulator_takes_manual_control_and_overrides_only_from_sysid_mygcs():
    with running_emulator(lockstep=True, params={"FS_PILOT_INPUT": 0, "SYSID_MYGCS": 200}) as emu:
        with MavClient(emu.ports[0], source_system=255) as c255, \
                MavClient(emu.ports[0], source_system=200) as c200:
            c255.arm()
            for _ in range(10):
                c255.manual_control(x=500)          # not SYSID_MYGCS (200 here): ignored
                emu.advance(0.05)
            assert list(emu.snapshot().thruster_pwm[:4]) == [1500] * 4
            for _ in range(10):
                c200.manual_control(x=500)
                emu.advance(0.05)
            assert list(emu.snapshot().thruster_pwm[:4]) != [1500] * 4


@pytest.mark.integration
def test_frame_for_another_target_is_not_executed():
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.mav.command_long_send(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)   # arm system 7
        raw = build_frame(76, bytes(33), sysid=255, compid=190, crc_ok=False)  # broken CRC
        gcs.conn.write(raw)
        emu.advance(0.3)
        assert not emu.snapshot().armed


# -- a forged or far-future frame changes no signing state (issue 13) ---------------------------
FOREVER = 2**48 - 1          #: the largest signing timestamp: a forgery with it locked links out


def _encoder(key: SigningKey, sysid: int = 1, compid: int = 1, link_id: int = 0):
    from companion.vehicle.signing import apply_signing
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    apply_signing(enc, key, link_id=link_id)
    return enc


def _signed(enc, msg, timestamp: int | None = None, forge: bool = False) -> bytes:
    """``msg`` packed and signed by ``enc``, stamped ``timestamp``; ``forge``: random signature."""
    saved = enc.signing.timestamp
    if timestamp is not None:
        enc.signing.timestamp = timestamp
    raw = bytearray(msg.pack(enc))
    if timestamp is not None:
        enc.signing.timestamp = saved
    if forge:
        sig = bytes(raw[-6:])
        while bytes(raw[-6:]) == sig:
            raw[-6:] = os.urandom(6)
    return bytes(raw)


def _hb():
    return mavlink2.MAVLink_heartbeat_message(12, 3, 81, 19, 3, 3)


def _receiver(key: SigningKey):
    from companion.vehicle.signing import apply_signing
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    apply_signing(rx, key, sign_outgoing=False)
    return rx


def _parse(rx, raw: bytes) -> list[str]:
    return [m.get_type() for m in rx.parse_buffer(raw) or []]


def test_forged_frame_from_the_end_of_time_changes_nothing(key):
    from companion.vehicle.signing import refused_counts
    enc, rx = _encoder(key), _receiver(key)
    for _ in range(5):
        assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    streams, own = dict(rx.signing.stream_timestamps), rx.signing.timestamp
    assert list(streams) == [(0, 1, 1)]
    forged = _signed(enc, _hb(), timestamp=FOREVER, forge=True)
    assert _parse(rx, forged) == ["BAD_DATA"]
    assert rx.signing.stream_timestamps == streams and rx.signing.timestamp == own
    assert refused_counts(rx) == (0, 1)
    for _ in range(5):                       # the genuine stream goes on
        assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    assert rx.signing.stream_timestamps[(0, 1, 1)] == enc.signing.timestamp - 1
    assert refused_counts(rx) == (0, 1)
    # a forgery opening a new stream leaves no trace either, and replays are still refused
    assert _parse(rx, _signed(_encoder(key, sysid=7), _hb(), timestamp=FOREVER, forge=True)) \
        == ["BAD_DATA"]
    assert list(rx.signing.stream_timestamps) == [(0, 1, 1)]
    frame = _signed(enc, _hb())
    assert _parse(rx, frame + frame) == ["HEARTBEAT", "BAD_DATA"]
    assert refused_counts(rx) == (0, 3)


def test_a_known_stream_may_not_stamp_faster_than_time_passes(key):
    """Issue 23.2: "too far ahead" is judged against the stream's own first frame and monotonic
    time since, never against the wall clock."""
    from companion.vehicle.signing import MAX_AHEAD_S, refused_counts
    enc, rx = _encoder(key), _receiver(key)
    assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    streams, own = dict(rx.signing.stream_timestamps), rx.signing.timestamp
    first = streams[(0, 1, 1)]
    future = first + int((MAX_AHEAD_S + 60.0) * 100_000)
    assert _parse(rx, _signed(enc, _hb(), timestamp=future)) == ["BAD_DATA"]
    assert rx.signing.stream_timestamps == streams and rx.signing.timestamp == own
    assert refused_counts(rx) == (0, 1)
    assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    # within the bound of its own elapsed time: accepted, and it raises our timestamp
    ahead = first + int((MAX_AHEAD_S - 30.0) * 100_000)
    assert _parse(rx, _signed(enc, _hb(), timestamp=ahead)) == ["HEARTBEAT"]
    assert rx.signing.stream_timestamps[(0, 1, 1)] == ahead and rx.signing.timestamp == ahead


def test_a_peer_whose_clock_runs_ten_minutes_ahead_is_heard(key):
    """A topside PC whose clock is 10 min fast opens its stream 10 min ahead of ours: accepted
    (it was refused against our wall clock, and the pilot's GCS went unheard)."""
    from companion.vehicle.signing import refused_counts
    rx = _receiver(key)
    ahead = rx.signing.timestamp + 600 * 100_000
    topside = _encoder(key, sysid=255, compid=190)
    for k in range(5):
        assert _parse(rx, _signed(topside, _hb(), timestamp=ahead + k)) == ["HEARTBEAT"]
    assert refused_counts(rx) == (0, 0) and rx.signing.timestamp == ahead + 4
    # a clock more than a day off is not a clock: refused, and nothing changes
    own = rx.signing.timestamp
    far = own + 2 * 86400 * 100_000
    assert _parse(rx, _signed(_encoder(key, compid=2), _hb(), timestamp=far)) == ["BAD_DATA"]
    assert rx.signing.timestamp == own and (0, 1, 2) not in rx.signing.stream_timestamps


@pytest.mark.parametrize("step_s", [-3600.0, 3600.0])
def test_a_wall_clock_step_of_an_hour_changes_nothing(key, monkeypatch, step_s):
    """Issue 23.2: the companion's wall clock steps by an hour mid-flight (an NTP step). Frames
    from the vehicle, stamped by its own clock, are still accepted, and our own outgoing
    timestamp neither jumps back nor forward with the wall clock."""
    import time as _time

    from companion.vehicle.signing import refresh_timestamp
    enc, rx = _encoder(key), _receiver(key)
    tx = _encoder(key, sysid=255, compid=191)        # the companion's own outgoing side
    for _ in range(3):
        assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    refresh_timestamp(tx)
    before = tx.signing.timestamp
    real = _time.time
    monkeypatch.setattr(_time, "time", lambda: real() + step_s)
    for _ in range(20):
        assert _parse(rx, _signed(enc, _hb())) == ["HEARTBEAT"]
    refresh_timestamp(tx)
    assert before <= tx.signing.timestamp < before + 60 * 100_000


def test_a_restart_with_the_clock_an_hour_behind_catches_up_with_the_vehicle(key, monkeypatch):
    """restore-vehicle after the Pi's clock stepped back an hour: our new stream starts an hour
    behind the one ArduSub last accepted from us (ArduSub would refuse it as a replay). The
    vehicle's first frame, stamped at least that high, is accepted and raises ours past it."""
    import time as _time

    vehicle = _encoder(key)                       # stamped by the vehicle's (correct) clock
    real = _time.time
    monkeypatch.setattr(_time, "time", lambda: real() - 3600.0)
    companion = _receiver(key)                    # signing turned on with the clock an hour behind
    assert vehicle.signing.timestamp - companion.signing.timestamp > 3500 * 100_000
    assert _parse(companion, _signed(vehicle, _hb())) == ["HEARTBEAT"]
    assert companion.signing.timestamp >= vehicle.signing.timestamp - 1


def test_signing_check_is_bound_to_its_parser_only(key):
    plain = mavlink2.MAVLink(None)
    rx = _receiver(key)
    assert rx.check_signature.__func__ is not mavlink2.MAVLink.check_signature
    assert plain.check_signature.__func__ is mavlink2.MAVLink.check_signature


@pytest.mark.integration
def test_forged_frame_towards_the_companion_does_not_lock_out_the_vehicle(key):
    with proxied_flight(emulator=dict(signing_key=key), signing_key=key.source) as f:
        _engage(f, key)
        f.step(10)
        sig = f.companion.link.conn.mav.signing
        (stream,) = [k for k in sig.stream_timestamps if k[1:] == (1, 1)]
        own = sig.timestamp
        enc = _encoder(key, sysid=1, compid=1, link_id=stream[0])
        f.proxy.inject(DOWN, _signed(enc, _hb(), timestamp=FOREVER, forge=True))
        received = f.companion.link.received
        for _ in range(int(2.0 / f.period)):
            assert f.step().mode is Mode.ACTIVE
        assert not f.companion.supervisor.release_cause
        assert f.companion.link.refused == (0, 1)
        assert f.companion.link.received - received > 100
        assert sig.stream_timestamps[stream] < FOREVER and own <= sig.timestamp < FOREVER


@pytest.mark.integration
def test_forged_frame_towards_the_emulator_does_not_stop_the_overrides(key):
    with proxied_flight(emulator=dict(signing_key=key), signing_key=key.source) as f:
        _engage(f, key)
        f.step(10)
        link = f.companion.link
        enc = _encoder(key, sysid=link.source_system, compid=link.source_component)
        f.proxy.inject(UP, _signed(enc, _hb(), timestamp=FOREVER, forge=True))
        start = len(f.reports)
        for _ in range(int(2.0 / f.period)):
            assert f.step().mode is Mode.ACTIVE
        # every step the emulator's thrusters are the companion's previous command
        for i in range(start + 1, len(f.reports)):
            assert np.array_equal(f.thruster_pwm[i], f.reports[i - 1].pwm)
        assert max(np.abs(np.array(f.thruster_pwm[start:]) - 1500).max(axis=1)) > 20
        assert f.emu.signing_refused == {"unsigned": 0, "bad_signature": 1}
