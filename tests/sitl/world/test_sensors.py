"""Sensor profiles of rov-sitl (issue 14): ``ideal`` is today's perfect telemetry, bit for bit;
``realistic`` gives DVL-like position fixes (rate, noise, drift, dropouts), attitude and depth
noise, link latency with jitter in both directions and first-order thruster lag, all seeded and
deterministic in lockstep. Lockstep only, no sleeps: a MavClient's COMMAND_ACK of the lockstep
advance (31010) is the sync point (everything sent before it is in the socket before it)."""

import dataclasses
import math

import numpy as np
import pytest
import yaml

from companion.config import ConfigError, config_dir
from sitl.emulator import cli
from sitl.emulator.core import (MAV_CMD_LOCKSTEP_ADVANCE, MSG_IDS, PositionFixes, SensorProfile,
                           load_sitl_config, sensor_profile)
from sitl.harness.clients import MavClient, running_emulator

DT = 0.0025                       # physics step of config/sitl.yaml (400 Hz)
PASSTHROUGH = {f"SERVO{n}_FUNCTION": 58 + n for n in range(1, 9)} | {"SCR_ENABLE": 0}  # no reboot guard
REALISTIC = sensor_profile(load_sitl_config(), "realistic")


def with_profile(**fields):
    """The shipped config plus a profile "test" with ``fields``."""
    cfg = load_sitl_config()
    prof = SensorProfile(name="test", **fields)
    return dataclasses.replace(cfg, sensor_profiles=cfg.sensor_profiles + (("test", prof),))


def advance(gcs, seconds):
    """Lockstep over MAVLink: everything the vehicle sent until ``seconds`` later, in order."""
    gcs.mav.command_long_send(1, 1, MAV_CMD_LOCKSTEP_ADVANCE, 0, seconds, 0, 0, 0, 0, 0, 0)
    seen = []
    while True:
        m = gcs.conn.recv_match(blocking=True, timeout=10)
        assert m is not None, "no lockstep ACK"
        if m.get_srcSystem() != 1:
            continue
        if m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_LOCKSTEP_ADVANCE:
            return seen
        seen.append(m)


def of(msgs, mtype):
    return [m for m in msgs if m.get_type() == mtype]


def fast(gcs, *names, hz=50):
    for n in names:
        assert gcs.set_message_interval(MSG_IDS[n], hz).result == 0


def record(seconds=2.0, chunk=0.25, override_at=0.5, **kwargs):
    """The raw bytes of everything a client receives in a scripted lockstep run (an override
    sent at ``override_at``), and the emulator's final snapshot."""
    out = []
    with running_emulator(lockstep=True, x0=[0, 0, 2, 0, 0, 0.3, 0.2, 0, 0, 0, 0, 0.4],
                          **kwargs) as emu, MavClient(emu.ports[0]) as gcs:
        fast(gcs, "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SCALED_PRESSURE2")
        t = 0.0
        while t < seconds - 1e-9:
            if abs(t - override_at) < 1e-9:
                gcs.override({3: 1600, 4: 1550})
            out += [bytes(m.get_msgbuf()) for m in advance(gcs, chunk)]
            t += chunk
        return out, emu.snapshot()


# -- ideal: today's behaviour ------------------------------------------------------------------
@pytest.mark.integration
def test_ideal_is_the_default_and_bit_identical(tmp_path):
    # a config without any profile keys (the sitl.yaml of before), no option, and --sensors ideal
    data = yaml.safe_load((config_dir() / "sitl.yaml").read_text())
    del data["sensors"]["profile"], data["sensors"]["profiles"]
    old = tmp_path / "sitl.yaml"
    for k in ("vehicle", "conditions"):
        data[k] = str(config_dir() / data[k])
    old.write_text(yaml.safe_dump(data, sort_keys=False))   # streams keep their order
    before, s0 = record(config=str(old))
    default, s1 = record()
    ideal, s2 = record(sensors="ideal")
    assert len(before) > 400
    assert before == default == ideal
    assert np.array_equal(s0.x, s1.x) and np.array_equal(s1.x, s2.x)
    assert load_sitl_config().sensor_profile == "ideal" and sensor_profile(load_sitl_config()) \
        == SensorProfile()


@pytest.mark.integration
def test_ideal_telemetry_is_the_true_state_now():
    with running_emulator(lockstep=True, x0=[1, 2, 3, 0.1, -0.1, 0.3, 0.2, 0, 0, 0, 0, 0.4]) as emu, \
            MavClient(emu.ports[0]) as gcs:
        fast(gcs, "ATTITUDE", "LOCAL_POSITION_NED")
        msgs = advance(gcs, 0.5)
        x = emu.snapshot().x
    att, lpn = of(msgs, "ATTITUDE")[-1], of(msgs, "LOCAL_POSITION_NED")[-1]
    assert att.time_boot_ms == lpn.time_boot_ms == 500                 # sent when built
    assert [att.roll, att.pitch, att.yawspeed] == pytest.approx([x[3], x[4], x[11]], abs=1e-6)
    assert [lpn.x, lpn.y, lpn.z] == pytest.approx(list(x[0:3]), abs=1e-5)


# -- realistic: a simulated minute at rest ------------------------------------------------------
@pytest.fixture(scope="module")
def minute():
    """60 simulated s of realistic telemetry at 50 Hz, the vehicle at rest 1 m deep."""
    x0 = [0, 0, 1.0] + [0.0] * 9
    with running_emulator(lockstep=True, sensors="realistic", seed=3, x0=x0) as emu, \
            MavClient(emu.ports[0]) as gcs:
        fast(gcs, "ATTITUDE", "LOCAL_POSITION_NED", "SCALED_PRESSURE2")
        msgs = []
        for _ in range(60):
            msgs += advance(gcs, 1.0)
        fixes = emu.call(lambda e: e._fixes)
        assert np.array_equal(emu.snapshot().x, np.array(x0))           # truly at rest
        yield msgs, fixes, emu.cfg


def _fix_sequence(lpn):
    """(times, N E positions, velocities) of each distinct fix, in order."""
    t, p, v = [], [], []
    for m in lpn:
        if not p or (m.x, m.y) != tuple(p[-1]):
            t.append(m.time_boot_ms / 1000.0)
            p.append((m.x, m.y))
            v.append((m.vx, m.vy, m.vz))
    return np.array(t), np.array(p), np.array(v)


@pytest.mark.integration
def test_realistic_position_rate_noise_drift_and_dropouts(minute):
    msgs, fixes, _ = minute
    lpn = of(msgs, "LOCAL_POSITION_NED")
    assert len(lpn) == pytest.approx(50 * 60, rel=0.02)          # held at the stream rate
    t, p, v = _fix_sequence(lpn)
    gaps = np.diff(t)
    regular = gaps < 0.3
    # rate: a fix every 0.2 s while tracking; every fix the model took was reported
    assert np.median(gaps) == pytest.approx(0.2, abs=0.021)
    # t = 0, 0.2, ... 60; the fix at 60 s is still on the link (telemetry latency)
    assert len(t) == fixes.fixes - 1 and fixes.fixes + fixes.missed == 301
    tracking = 60.0 - sum(gaps[~regular]) + 0.2 * np.sum(~regular)
    assert len(t) / tracking == pytest.approx(5.0, rel=0.03)
    # dropouts: the long gaps are the model's dropouts (this seed has some in the minute)
    drops = [d for d in fixes.dropouts if d[0] < 60.0]
    assert len(drops) >= 1 and np.sum(~regular) >= 1
    for start, end in drops:
        assert not np.any((t > start + 1e-3) & (t < end - 1e-3))      # no fix inside one
    for i in np.flatnonzero(~regular):                                # each long gap has one
        assert any(s < t[i + 1] and e > t[i] for s, e in drops)
    # white noise from consecutive fix differences: cov(d_k, d_k+1) = -sigma^2
    d = np.diff(p, axis=0)
    pair = regular[:-1] & regular[1:]
    sigma2 = -np.mean(d[:-1][pair] * d[1:][pair])
    assert math.sqrt(sigma2) == pytest.approx(REALISTIC.position_noise_m, rel=0.2)
    # velocity noise (truth 0)
    assert np.std(v) == pytest.approx(REALISTIC.velocity_noise_m_s, rel=0.1)
    assert abs(np.mean(v)) < 0.002
    # drift: the error wanders, within what a 0.005 m/sqrt(s) random walk allows in a minute
    err_end = np.mean(p[-10:], axis=0)
    assert np.all(np.abs(err_end) < 5 * REALISTIC.position_drift_m_sqrt_s * math.sqrt(60) + 0.02)
    assert np.allclose(err_end, fixes.drift, atol=4 * REALISTIC.position_noise_m / math.sqrt(10)
                       + 4 * REALISTIC.position_drift_m_sqrt_s * math.sqrt(2.0))


@pytest.mark.integration
def test_realistic_attitude_and_depth_noise(minute):
    msgs, _, cfg = minute
    att = of(msgs, "ATTITUDE")
    assert len(att) == pytest.approx(3000, rel=0.02)
    angles = np.array([[m.roll, m.pitch, m.yaw] for m in att])
    rates = np.array([[m.rollspeed, m.pitchspeed, m.yawspeed] for m in att])
    assert np.std(angles, axis=0) == pytest.approx([REALISTIC.attitude_noise_rad] * 3, rel=0.1)
    assert np.std(rates, axis=0) == pytest.approx([REALISTIC.rate_noise_rad_s] * 3, rel=0.1)
    # depth from the pressure sensor: z and SCALED_PRESSURE2 (truth 1 m)
    z = np.array([m.z for m in of(msgs, "LOCAL_POSITION_NED")]) - 1.0
    sp2 = of(msgs, "SCALED_PRESSURE2")
    depth = np.array([(m.press_abs * 100.0 - cfg.atmosphere_pa) / (cfg.density * cfg.gravity)
                      for m in sp2]) - 1.0
    for series in (z, depth):
        assert np.std(series) == pytest.approx(REALISTIC.depth_noise_m, rel=0.1)
        assert abs(np.mean(series)) < 0.001
    # z is not held at the DVL rate: a fresh pressure sample in every message
    assert len(set(z.tolist())) > 0.95 * len(z)


@pytest.mark.integration
def test_position_fix_statistics_over_two_hours():
    """The model alone, over 2 simulated hours: dropouts are Poisson, noise and drift as given."""
    fx = PositionFixes(REALISTIC, np.random.default_rng(11))
    x = np.zeros(12)
    n = int(2 * 3600 * REALISTIC.position_rate_hz)
    noise, drift_steps, vel, last = [], [], [], None
    for k in range(n + 1):
        if fx.update(k / REALISTIC.position_rate_hz, x):
            noise.append(fx.pos - fx.drift)
            vel.append(fx.vel)
            if last is not None:
                drift_steps.append(fx.drift - last)
            last = fx.drift.copy()
    assert fx.fixes + fx.missed == n + 1
    assert np.std(noise) == pytest.approx(REALISTIC.position_noise_m, rel=0.05)
    assert np.std(vel) == pytest.approx(REALISTIC.velocity_noise_m_s, rel=0.05)
    q = REALISTIC.position_drift_m_sqrt_s * math.sqrt(1.0 / REALISTIC.position_rate_hz)
    assert np.std(drift_steps) == pytest.approx(q, rel=0.05)
    drops = np.array(fx.dropouts)
    lengths = drops[:, 1] - drops[:, 0]
    waits = drops[1:, 0] - drops[:-1, 1]                       # tracking time between dropouts
    cycle = 1.0 / REALISTIC.dropout_per_s + REALISTIC.dropout_mean_s
    assert len(drops) == pytest.approx(2 * 3600 / cycle, rel=0.25)
    assert np.mean(lengths) == pytest.approx(REALISTIC.dropout_mean_s, rel=0.25)
    assert np.mean(waits) == pytest.approx(1.0 / REALISTIC.dropout_per_s, rel=0.25)
    for s in (lengths, waits):                                   # exponential: std = mean
        assert np.std(s) / np.mean(s) == pytest.approx(1.0, abs=0.25)
    assert fx.missed / (n + 1) == pytest.approx(REALISTIC.dropout_mean_s / cycle, rel=0.3)


@pytest.mark.integration
def test_silent_dropouts_stop_local_position_only():
    cfg = with_profile(position_rate_hz=5.0, dropout_per_s=0.5, dropout_mean_s=1.0,
                       dropout_silent=True)
    with running_emulator(lockstep=True, config=cfg, sensors="test", seed=1) as emu, \
            MavClient(emu.ports[0]) as gcs:
        fast(gcs, "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
        msgs = advance(gcs, 10.0)
        fixes = emu.call(lambda e: e._fixes)
    assert fixes.missed > 5
    t = np.array([m.time_boot_ms for m in of(msgs, "LOCAL_POSITION_NED")]) / 1000.0
    assert 0 < len(t) < 500 - 5 * 10 and np.max(np.diff(t)) >= 0.4
    assert len(of(msgs, "GLOBAL_POSITION_INT")) == pytest.approx(500, abs=2)


# -- latency, both ways -----------------------------------------------------------------------
def _arrival_latencies(emu, gcs, seconds):
    """One physics step per advance: the latency (s) of each ATTITUDE, arrival - build time."""
    step0 = emu.snapshot().steps
    out = []
    for i in range(1, round(seconds / DT) + 1):
        for m in of(advance(gcs, DT), "ATTITUDE"):
            built = round(m.time_boot_ms / 1000.0 / DT)   # time_boot_ms truncates: < 1 step
            out.append((step0 + i - built) * DT)
    return np.array(out)


@pytest.mark.integration
def test_telemetry_latency_measured_by_a_client_is_the_configured_one():
    cfg = with_profile(telemetry_latency_s=0.04)
    with running_emulator(lockstep=True, config=cfg, sensors="test") as emu, \
            MavClient(emu.ports[0]) as gcs:
        fast(gcs, "ATTITUDE")
        lat = _arrival_latencies(emu, gcs, 0.6)
    assert len(lat) >= 25 and np.allclose(lat, 0.04, atol=1e-9)
    with running_emulator(lockstep=True, sensors="realistic", seed=4) as emu, \
            MavClient(emu.ports[0]) as gcs:
        fast(gcs, "ATTITUDE")
        lat = _arrival_latencies(emu, gcs, 1.0)
    lo, j = REALISTIC.telemetry_latency_s, REALISTIC.jitter_s
    assert len(lat) >= 45
    assert np.all(lat >= lo - 1e-9) and np.all(lat <= lo + j + 2 * DT)
    assert np.mean(lat) == pytest.approx(lo + j / 2, abs=0.003) and np.std(lat) > j / 6


def _override_applied_after(sensors, cfg=None):
    """Simulated s from an override's arrival until the vehicle uses it."""
    kw = {"config": cfg} if cfg is not None else {}
    with running_emulator(lockstep=True, sensors=sensors, **kw) as emu, \
            MavClient(emu.ports[0]) as gcs:
        advance(gcs, 0.1)
        gcs.override({3: 1650})
        gcs.set_message_interval(MSG_IDS["ATTITUDE"], 50)   # sync: the override has arrived
        s0 = emu.snapshot().steps
        for i in range(1, 200):
            emu.advance(DT)
            if emu.snapshot().rc_in[2] == 1650:
                return (i - 1) * DT + 0.0
            assert emu.snapshot().steps == s0 + i
    raise AssertionError("override never applied")


@pytest.mark.integration
def test_command_latency_applies_overrides_late():
    assert _override_applied_after("ideal") == 0.0
    assert _override_applied_after("test", with_profile(command_latency_s=0.05)) \
        == pytest.approx(0.05, abs=1e-9)
    late = _override_applied_after("realistic")
    assert REALISTIC.command_latency_s - 1e-9 <= late <= REALISTIC.command_latency_s \
        + REALISTIC.jitter_s + DT


# -- thrusters ------------------------------------------------------------------------------
@pytest.mark.integration
def test_realistic_thruster_lag_time_constant():
    with running_emulator(lockstep=True, sensors="realistic", params={"RC_OVERRIDE_TIME": -1}) as emu:
        emu.call(lambda e: [e.params.set(k, v, save=False) for k, v in PASSTHROUGH.items()])
        chans = [65535] * 8 + [1500, 1500, 1500, 1500, 1700, 1700, 1700, 1700] + [0, 0]
        emu.call(lambda e: e.sub.rc_override(255, chans, e.time))   # straight in: no link delay
        tau = []
        for _ in range(400):
            emu.advance(DT)
            tau.append(emu.snapshot().tau[2])
        emu.advance(2.0)
        final = emu.snapshot().tau[2]
    tau = np.array(tau)
    assert final > 10
    tc = REALISTIC.thruster_time_constant_s
    t63 = (np.argmax(tau >= (1 - math.exp(-1)) * final) + 1) * DT
    assert t63 == pytest.approx(tc, abs=2 * DT)
    assert tau[round(0.2 / DT) - 1] == pytest.approx(final * (1 - math.exp(-0.2 / tc)), rel=0.03)


# -- determinism and errors -----------------------------------------------------------------------
@pytest.mark.integration
def test_realistic_is_seeded_and_deterministic():
    a, sa = record(sensors="realistic", seed=7)
    b, sb = record(sensors="realistic", seed=7)
    c, _ = record(sensors="realistic", seed=8)
    ideal, _ = record()
    assert a == b and np.array_equal(sa.x, sb.x)
    assert a != c and a != ideal


@pytest.mark.integration
def test_unknown_profile_is_one_line():
    with pytest.raises(ConfigError, match=r"--sensors 'bogus': unknown sensor profile \(known: "
                                          r"ideal, realistic") as info:
        running_emulator(sensors="bogus").__enter__()
    assert "\n" not in str(info.value)


def test_rov_sitl_sensors_bogus_exits_2_with_one_line(capsys):
    assert cli.main(["--sensors", "bogus", "--listen", "tcp:127.0.0.1:0", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("rov-sitl: error: --sensors 'bogus'")


def _bad(tmp_path, mutate):
    data = yaml.safe_load((config_dir() / "sitl.yaml").read_text())
    mutate(data["sensors"])
    p = tmp_path / "sitl.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize("mutate, field", [
    (lambda s: s.__setitem__("profile", "bogus"), "sensors.profile"),
    (lambda s: s["profiles"]["realistic"]["position"].__setitem__("rate_hz", -1),
     "sensors.profiles.realistic.position.rate_hz"),
    (lambda s: s["profiles"]["realistic"]["link"].__setitem__("latency", 0.1),
     "sensors.profiles.realistic.link.latency"),
    (lambda s: s["profiles"]["realistic"].__setitem__("gps", {}), "sensors.profiles.realistic.gps"),
    (lambda s: s["profiles"]["realistic"]["position"].__setitem__("dropout", "maybe"),
     "sensors.profiles.realistic.position.dropout"),
    (lambda s: s["profiles"]["realistic"]["position"].__setitem__("rate_hz", 0),
     "sensors.profiles.realistic.position.dropout_per_s"),
    (lambda s: s["profiles"].__setitem__("odd", 3), "sensors.profiles.odd"),
])
def test_bad_profile_config_is_one_line(tmp_path, mutate, field):
    p = _bad(tmp_path, mutate)
    with pytest.raises(ConfigError) as info:
        load_sitl_config(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg and field in msg
