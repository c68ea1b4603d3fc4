"""rov-sitl internals: message scheduling, pacing, the parser's robustness, and the simulated
world (disturbance scenarios, seeds, thruster lag, sensor latency and noise). Fake clocks and
lockstep only."""

import dataclasses
import os

import numpy as np
import pytest

from companion.config import ConfigError
from sitl.emulator.core import load_sitl_config
from sitl.emulator.server import NetConfig, Peer, RealTimePacer, StreamScheduler, mavlink2, parse_endpoint
from sitl.harness.clients import running_emulator

PASSTHROUGH = {f"SERVO{n}_FUNCTION": 58 + n for n in range(1, 9)} | {"SCR_ENABLE": 0}  # no reboot guard


# -- scheduling and pacing -------------------------------------------------------------------------
def emissions(s: StreamScheduler, msg_id: int, t_end: float, dt: float = 0.0025) -> list[float]:
    out = []
    for k in range(int(round(t_end / dt)) + 1):
        if msg_id in s.due(k * dt):
            out.append(round(k * dt, 6))
    return out


def test_scheduler_rates_overrides_and_defaults():
    s = StreamScheduler({30: 0.1, 32: None}, min_interval=0.0025)
    assert len(emissions(s, 30, 0.9975)) == 10                    # 10 Hz
    assert emissions(s, 32, 1.0) == []                            # off by default
    assert s.set_interval_us(32, 20000, 1.0)
    assert len([t for t in emissions(s, 32, 2.0) if 1.0 <= t < 2.0]) == 50
    assert s.set_interval_us(30, 100, 0.0) and s.interval(30) == 0.0025   # clamped to one step
    assert s.set_interval_us(30, -1, 0.0) and s.interval(30) is None
    assert s.set_interval_us(30, 0, 0.0) and s.interval(30) == 0.1       # default again
    assert not s.set_interval_us(999, 20000, 0.0)


def test_scheduler_does_not_burst_after_a_stall():
    s = StreamScheduler({30: 0.02}, min_interval=0.0025)
    assert s.due(0.0) == [30]
    assert s.due(1.0) == [30] and s.due(1.0025) == []             # one message, not 50


def test_pacer_skips_ahead_after_a_stall():
    now = [100.0]
    p = RealTimePacer(0.0025, 2.0, max_lag=0.25, clock=lambda: now[0])
    assert p.wait(0) == pytest.approx(0.00125)                    # 2 x real time
    now[0] += 0.1
    assert p.wait(10) < 0 and p.slips == 0                        # behind, catching up
    now[0] += 1.0
    assert p.wait(10) == 0.0 and p.slips == 1                     # too far behind: skip
    assert p.wait(11) == pytest.approx(0.00125)                   # then on schedule again


@pytest.mark.parametrize("text, kind, port", [("tcp:127.0.0.1:5760", "tcp", 5760),
                                               ("udp:127.0.0.1:0", "udp", 0),
                                               ("udpin:localhost:14551", "udp", 14551)])
def test_parse_endpoint(text, kind, port):
    ep = parse_endpoint(text)
    assert (ep.kind, ep.port) == (kind, port)


@pytest.mark.parametrize("text", ["tcp:127.0.0.1", "serial:/dev/x:1", "tcp:127.0.0.1:70000"])
def test_bad_endpoint_is_one_line(text):
    with pytest.raises(ConfigError, match="--listen"):
        parse_endpoint(text)


def test_parser_survives_garbage_and_keeps_decoding():
    peer = Peer(None, "test", 1, NetConfig())  # type: ignore[arg-type]
    frame = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink2.MAVLink(None, 255))
    rng = np.random.default_rng(3)
    for _ in range(20):
        peer.feed(rng.bytes(int(rng.integers(1, 3000))))
    got = peer.feed(b"\x00" * 300 + frame + frame[:5]) + peer.feed(frame[5:] + frame)
    assert [m.get_type() for m in got][-2:] == ["HEARTBEAT", "HEARTBEAT"]
    assert peer.bad > 0


def test_output_buffer_is_bounded():
    peer = Peer(None, "test", 1, NetConfig(tx_buffer_bytes=4096))  # type: ignore[arg-type]
    msg = mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)   # 40 bytes
    for _ in range(1000):
        peer.send(msg)
    assert len(peer.out) <= 4096 and peer.dropped > 850


# -- the world ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_current_scenario_drifts_the_vehicle():
    with running_emulator(lockstep=True, scenario="current") as emu:   # eq. (40): [0.3 0.1 0.1]
        emu.advance(5.0)
        x = emu.snapshot().x
    assert x[0] > 0.3 and x[1] > 0.05 and x[0] > 2 * x[1]


@pytest.mark.integration
def test_random_scenario_is_seeded():
    finals = []
    for seed in (1, 1, 2):
        with running_emulator(lockstep=True, scenario="random", seed=seed) as emu:
            emu.advance(1.0)
            finals.append(emu.snapshot().x)
    assert np.array_equal(finals[0], finals[1]) and not np.allclose(finals[0], finals[2])


@pytest.mark.integration
def test_unknown_scenario_is_one_line():
    with pytest.raises(ConfigError, match="unknown condition 'storm'"):
        running_emulator(scenario="storm").__enter__()


def _thrust_response(lag: float) -> tuple[float, float]:
    cfg = dataclasses.replace(load_sitl_config(), thruster_lag_s=lag)
    with running_emulator(lockstep=True, config=cfg, params={"RC_OVERRIDE_TIME": -1}) as emu:
        emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])
        chans = [65535] * 8 + [1500, 1500, 1500, 1500, 1700, 1700, 1700, 1700] + [0, 0]
        emu.call(lambda e: e.sub.rc_override(255, chans, e.time))
        emu.advance(0.1)
        early = emu.snapshot().tau[2]
        emu.advance(5.0)
        return early, emu.snapshot().tau[2]


@pytest.mark.integration
def test_thruster_lag_is_first_order_and_off_by_default():
    early0, final0 = _thrust_response(0.0)
    early, final = _thrust_response(0.5)
    assert final0 > 10 and early0 == pytest.approx(final0)       # no lag: at once
    assert final == pytest.approx(final0, rel=1e-3)
    assert early == pytest.approx(final0 * (1 - np.exp(-0.1 / 0.5)), rel=0.05)


@pytest.mark.integration
def test_sensor_latency_and_noise():
    cfg = dataclasses.replace(load_sitl_config(), latency_s=0.2)
    with running_emulator(lockstep=True, config=cfg, x0=[0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.5]) as emu:
        emu.advance(0.5)
        before = emu.snapshot().x
        emu.advance(0.2)
        assert np.allclose(emu.call(lambda e: e._sensed()), before)   # 0.2 s old
    noisy = dataclasses.replace(load_sitl_config(), noise=(0.01, 0.0, 0.05, 0.0, 0.0))
    sensed = []
    for _ in range(2):
        with running_emulator(lockstep=True, config=noisy, seed=5) as emu:
            emu.advance(0.1)
            sensed.append(emu.call(lambda e: e._sensed()))
            truth = emu.snapshot().x
    assert np.array_equal(sensed[0], sensed[1])                  # seeded
    assert not np.allclose(sensed[0][:6], truth[:6]) and np.allclose(sensed[0][6:], truth[6:])


@pytest.mark.integration
def test_noise_free_by_default():
    with running_emulator(lockstep=True) as emu:
        emu.advance(0.1)
        assert np.array_equal(emu.call(lambda e: e._sensed()), emu.snapshot().x)
    assert os.environ.get("MAVLINK20") == "1"
