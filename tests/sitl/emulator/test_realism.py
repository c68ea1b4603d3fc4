"""rov-sitl against real ArduSub 4.7 SITL (V4.7.0-dev 90700977, docs/ardusub.md section 8) where the
companion depends on it: the water surface, the EKF origin (position only
after it), GUIDED refused without position, MAV_CMD_GET_HOME_POSITION, SYS_STATUS health bits,
4.7 parameter defaults and the pilot-input failsafe. Numbers marked "real" were observed on the
binary; lockstep only, no sleeps."""

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.emulator.ardusub import MODES, sys_status_flags
from sitl.emulator.commands import MAV_CMD_LOCKSTEP_ADVANCE
from sitl.emulator.core import load_sitl_config
from sitl.emulator.params import MAV_PARAM_TYPE, ParamStore, load_profile
from sitl.world.plant import Plant, buoyancy_wrench, submerged_fraction
from sitl.harness.clients import MavClient, running_emulator

PASSTHROUGH = {f"SERVO{n}_FUNCTION": 58 + n for n in range(1, 9)} | {"SCR_ENABLE": 0}  # no reboot guard
ORIGIN_DELAY = 40.0          # real ArduSub 4.7 SITL: first LOCAL_POSITION_NED ~41 s after boot
GEOFENCE = 0x100000


def config(**changes):
    return dataclasses.replace(load_sitl_config(), **changes)


def until_ack(gcs, cmd=510, *params):
    """Send COMMAND_LONG ``cmd`` and return (everything received before its ACK, the ACK):
    on TCP that is everything the emulator sent up to now (the sync point, no sleeps)."""
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(1, 1, cmd, 0, *p)
    seen = []
    while True:
        m = gcs.wait(["COMMAND_ACK", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HOME_POSITION",
                      "STATUSTEXT", "SYS_STATUS", "HEARTBEAT", "SCALED_PRESSURE2", "VFR_HUD"])
        if m.get_type() == "COMMAND_ACK" and m.command == cmd:
            return seen, m
        seen.append(m)


def of(msgs, mtype):
    return [m for m in msgs if m.get_type() == mtype]


# -- 1. the water surface --------------------------------------------------------------------------
def test_submerged_fraction_and_buoyancy_wrench(vehicle):
    assert submerged_fraction(-0.1, 0.0, 0.254) == 0.0
    assert submerged_fraction(0.0, 0.0, 0.254) == 0.0
    assert submerged_fraction(0.127, 0.0, 0.254) == pytest.approx(0.5)
    assert submerged_fraction(0.3, 0.0, 0.254) == 1.0
    assert submerged_fraction(0.01, 0.0, 0.0) == 1.0 and submerged_fraction(-0.01, 0.0, 0.0) == 0.0
    g_b = buoyancy_wrench(vehicle, np.zeros(6))
    assert g_b[2] == pytest.approx(vehicle.B) and np.allclose(g_b[:2], 0.0)


def test_under_water_the_surface_changes_nothing(vehicle):
    x0 = np.array([0, 0, 2.0, 0.1, -0.1, 0.3, 0.3, 0.1, -0.05, 0.1, 0.0, -0.2])
    tau = np.array([5.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    free = Plant(vehicle, physics_dt=0.0025, x0=x0)
    with_surface = Plant(vehicle, physics_dt=0.0025, x0=x0, surface_z=0.0)
    for _ in range(400):
        free.step(tau)
        with_surface.step(tau)
    assert with_surface.x[2] > 0.254                         # stayed fully submerged
    assert np.array_equal(free.x, with_surface.x)


def test_out_of_the_water_only_weight_remains(vehicle):
    # neutrally buoyant (B = W): under water it hangs still; in the air it falls at W / (m - Zwd)
    dt = 0.0025
    air = Plant(vehicle, physics_dt=dt, x0=np.r_[0, 0, -1.0, np.zeros(9)], surface_z=0.0)
    water = Plant(vehicle, physics_dt=dt, x0=np.r_[0, 0, 1.0, np.zeros(9)], surface_z=0.0)
    air.step(np.zeros(6))
    water.step(np.zeros(6))
    m33 = (vehicle.M_RB + vehicle.M_A)[2, 2]
    assert air.x[8] / dt == pytest.approx(vehicle.W / m33, rel=1e-3)    # w_dot, down
    assert abs(water.x[8]) < 1e-9
    # half out: half the buoyancy
    half = Plant(vehicle, physics_dt=dt, x0=np.r_[0, 0, 0.127, np.zeros(9)], surface_z=0.0,
                 hull_height=0.254)
    half.step(np.zeros(6))
    assert half.x[8] / dt == pytest.approx(0.5 * vehicle.W / m33, rel=1e-3)


@pytest.mark.integration
def test_depth_telemetry_reads_the_surface_above_it():
    x0 = [0.0, 0.0, -0.6] + [0.0] * 9                       # 0.6 m in the air, falling
    with running_emulator(lockstep=True, x0=x0) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.set_message_interval(32, 50)
        emu.advance(0.2)
        msgs, _ = until_ack(gcs)
        assert emu.snapshot().x[2] < -0.2                   # still in the air
        lpn = of(msgs, "LOCAL_POSITION_NED")
        assert lpn and all(m.z == 0.0 and m.vz == 0.0 for m in lpn)
        assert all(m.relative_alt == 0 for m in of(msgs, "GLOBAL_POSITION_INT"))
        assert all(m.alt == 0.0 for m in of(msgs, "VFR_HUD"))
        assert all(m.press_abs == pytest.approx(1013.25) for m in of(msgs, "SCALED_PRESSURE2"))
        emu.advance(1.5)                                    # it falls in and sinks a little
        msgs, _ = until_ack(gcs)
        z = emu.snapshot().x[2]
        assert z > 0.0
        assert of(msgs, "LOCAL_POSITION_NED")[-1].z == pytest.approx(z, abs=0.05)


@pytest.mark.integration
def test_thrusters_out_of_the_water_give_no_thrust():
    x0 = [0.0, 0.0, -2.0] + [0.0] * 9                       # every thruster in the air
    with running_emulator(lockstep=True, x0=x0, params=PASSTHROUGH) as emu, \
            MavClient(emu.ports[0]) as gcs:
        gcs.override({ch: 1700 for ch in range(9, 17)})
        until_ack(gcs)
        emu.advance(0.05)
        s = emu.snapshot()
        assert list(s.thruster_pwm) == [1700.0] * 8         # commanded, but
        assert np.allclose(s.tau, 0.0)                      # no thrust in the air
    with running_emulator(lockstep=True, params=PASSTHROUGH) as emu, \
            MavClient(emu.ports[0]) as gcs:                  # 1 m down: the same pulses push
        gcs.override({ch: 1700 for ch in range(9, 17)})
        until_ack(gcs)
        emu.advance(0.05)
        assert np.linalg.norm(emu.snapshot().tau) > 10.0


# -- 2. position only after the EKF origin ------------------------------------------------------------
@pytest.fixture
def late():
    """An emulator whose EKF gets its origin ORIGIN_DELAY simulated seconds after boot."""
    with running_emulator(lockstep=True, profile="4.7",
                          config=config(ekf_origin_delay_s=ORIGIN_DELAY)) as emu, \
            MavClient(emu.ports[0]) as gcs:
        yield emu, gcs


@pytest.mark.integration
def test_no_local_position_before_the_origin(late):
    emu, gcs = late
    emu.advance(ORIGIN_DELAY - 0.5)
    msgs, _ = until_ack(gcs)
    assert not of(msgs, "LOCAL_POSITION_NED") and not of(msgs, "HOME_POSITION")
    gpi = of(msgs, "GLOBAL_POSITION_INT")
    assert gpi and all((m.lat, m.lon, m.alt, m.vx, m.vy, m.vz) == (0,) * 6 for m in gpi)   # real
    assert gpi[-1].relative_alt == pytest.approx(-1000, abs=20)     # from the depth sensor
    emu.advance(1.0)
    msgs, _ = until_ack(gcs)
    lpn = of(msgs, "LOCAL_POSITION_NED")
    assert lpn and lpn[-1].z == pytest.approx(emu.snapshot().x[2], abs=0.01)
    assert of(msgs, "HOME_POSITION")                        # home set with the origin
    assert any("origin" in m.text for m in of(msgs, "STATUSTEXT"))
    assert of(msgs, "GLOBAL_POSITION_INT")[-1].lat != 0


@pytest.mark.integration
def test_a_reboot_loses_the_origin_for_the_delay_again(late):
    emu, gcs = late
    emu.advance(ORIGIN_DELAY + 0.5)
    assert emu.origin_set
    assert gcs.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == 0
    emu.advance(emu.cfg.reboot_s)                           # the boot itself
    assert not emu.origin_set and gcs.command(mavlink.MAV_CMD_GET_HOME_POSITION).result == 4
    emu.advance(ORIGIN_DELAY - emu.cfg.reboot_s + 0.1)
    assert emu.origin_set


@pytest.mark.integration
def test_a_reboot_is_silent_then_its_clock_starts_again_and_stream_requests_are_forgotten():
    """As ArduSub: during the boot nothing is sent or heard; then time_boot_ms counts from the
    reboot, the vehicle is disarmed, and the streams are at their SRn_ rates again."""
    def attitudes_until_ack(gcs):
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 0, 0, 0, 0, 0, 0, 0)
        n = 0
        while gcs.wait(["ATTITUDE", "COMMAND_ACK"]).get_type() == "ATTITUDE":
            n += 1
        return n

    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 50.0).result == 0
        emu.advance(30.0)
        attitudes_until_ack(gcs)
        before = gcs.wait_lockstep(emu, "ATTITUDE").time_boot_ms
        assert before >= 30_000
        assert gcs.arm(force=True).result == 0 and emu.sub.armed
        # armed, ArduPilot reboots only when forced (as a watchdog reset would)
        reboot = mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        assert gcs.command(reboot, 1).result == mavlink.MAV_RESULT_FAILED and emu.sub.armed
        t_cmd = emu.time
        assert gcs.command(reboot, 1, 0, 0, 0, 0, mavlink.REBOOT_SHUTDOWN_CONDITIONS_FORCE).result == 0
        # from the ACK on, nothing but the simulator's own clock answers (lockstep over MAVLink)
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        gcs.mav.command_long_send(1, 1, MAV_CMD_LOCKSTEP_ADVANCE, 0, emu.cfg.reboot_s - 0.1, 0, 0, 0, 0, 0, 0)
        heard = []
        while (m := gcs.wait(["COMMAND_ACK", "HEARTBEAT", "ATTITUDE", "STATUSTEXT", "PARAM_VALUE",
                              "LOCAL_POSITION_NED", "SYS_STATUS"])).get_type() != "COMMAND_ACK":
            heard.append(m.get_type())
        assert m.command == MAV_CMD_LOCKSTEP_ADVANCE and heard == []     # silent, the arm unheard
        emu.advance(0.4)
        att = gcs.wait_lockstep(emu, "ATTITUDE")
        assert (emu.cfg.reboot_s - 0.05) * 1000 <= att.time_boot_ms <= (emu.time - t_cmd) * 1000 + 1
        assert not emu.sub.armed                             # the arm sent during the boot went unheard
        attitudes_until_ack(gcs)
        emu.advance(2.0)
        n = attitudes_until_ack(gcs)
        assert 0 < n <= 2.0 * emu.params.get("SR0_EXTRA1") + 2     # not the 100 asked for


@pytest.mark.integration
def test_delay_zero_has_position_at_once():
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        assert emu.origin_set and gcs.command(mavlink.MAV_CMD_GET_HOME_POSITION).result == 0
        assert gcs.wait_lockstep(emu, "LOCAL_POSITION_NED", max_time=0.5)


# -- 3. GUIDED needs a position estimate ------------------------------------------------------------
@pytest.mark.integration
def test_guided_refused_without_position_as_ardusub(late):
    emu, gcs = late
    for mode, name in ((4, "GUIDED"), (16, "POSHOLD"), (3, "AUTO"), (7, "CIRCLE")):
        gcs.mav.command_long_send(1, 1, 176, 0, 1, mode, 0, 0, 0, 0, 0)
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == 176).result == 4      # FAILED, real
        text = gcs.wait("STATUSTEXT")                        # after the ACK, as on the real one
        assert (text.severity, text.text) == (4, f"Mode change failed: {name} requires position")
        assert emu.snapshot().mode_name == "MANUAL"
    gcs.mav.set_mode_send(1, 1, 4)                          # SET_MODE: the text, no ACK (4.7 real)
    assert gcs.wait("STATUSTEXT").text == "Mode change failed: GUIDED requires position"
    msgs, _ = until_ack(gcs)
    assert not [m for m in of(msgs, "COMMAND_ACK") if m.command == 11]
    assert emu.snapshot().mode_name == "MANUAL"
    assert gcs.set_mode(2).result == 0                      # ALT_HOLD needs depth only
    assert gcs.arm().result == 0
    assert gcs.set_mode(4).result == 4                      # armed: refused as well
    emu.advance(ORIGIN_DELAY)
    assert gcs.set_mode(4).result == 0 and emu.snapshot().mode_name == "GUIDED"


@pytest.mark.integration
def test_unknown_mode_text_and_set_mode_acks_per_profile():
    with running_emulator(lockstep=True, profile="4.7") as emu, MavClient(emu.ports[0]) as gcs:
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 55, 0, 0, 0, 0, 0)
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == 176).result == 4
        assert gcs.wait("STATUSTEXT").text == "No such mode 55"
        gcs.mav.set_mode_send(1, 1, 2)
        msgs, _ = until_ack(gcs)                            # 4.7: no COMMAND_ACK 11 (real)
        assert emu.snapshot().mode_name == "ALT_HOLD"
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.mav.set_mode_send(1, 1, 2)
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == 11).result == 0   # the 4.5 profile


# -- 4. MAV_CMD_GET_HOME_POSITION ---------------------------------------------------------------------
@pytest.mark.integration
def test_get_home_position(late):
    emu, gcs = late
    msgs, ack = until_ack(gcs, 410)
    assert ack.result == 4 and not of(msgs, "HOME_POSITION")         # no home yet: FAILED (real)
    msgs, ack = until_ack(gcs, 512, 242)                             # REQUEST_MESSAGE HOME_POSITION
    assert ack.result == 0 and not of(msgs, "HOME_POSITION")         # accepted, nothing (real)
    emu.advance(ORIGIN_DELAY)
    gcs.drain()
    msgs, ack = until_ack(gcs, 410)
    assert ack.result == 0
    home = of(msgs, "HOME_POSITION")[-1]                             # sent before the ACK (real)
    assert (home.x, home.y) == (0.0, 0.0) and home.z == pytest.approx(1.0)
    cfg = load_sitl_config()
    assert home.latitude == round(cfg.origin.lat_deg * 1e7)
    assert home.altitude == round((cfg.origin.alt_m - 1.0) * 1000)
    assert all(math.isnan(q) for q in home.q)
    gcs.mav.command_long_send(1, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
    assert gcs.wait("COMMAND_ACK", lambda m: m.command == 512).result == 0
    assert gcs.wait("HOME_POSITION").z == pytest.approx(1.0)
    # arming moves home to the vehicle and announces it (real)
    emu.call(lambda e: setattr(e.plant, "x", np.r_[2.0, -1.0, 3.0, e.plant.x[3:]]))
    gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    home = gcs.wait("HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((2.0, -1.0, 3.0))


# -- 5. SYS_STATUS as ArduSub sends it ----------------------------------------------------------------
REAL_SYS_STATUS = {    # (mode, armed, origin): (present, enabled, health), real ArduSub 4.7 SITL
    ("MANUAL", False, False): (322042927, 302095407, 319921199),
    ("MANUAL", False, True): (322042927, 304192559, 322018351),
    ("MANUAL", True, True): (322042927, 320969775, 322018351),
    ("STABILIZE", True, True): (322042927, 320969775, 322018351),
    ("ALT_HOLD", True, True): (322042927, 320994351, 322042927),
    ("GUIDED", True, True): (322042927, 320994351, 322042927),
    ("POSHOLD", True, True): (322042927, 320994351, 322042927),
    ("GUIDED", False, True): (322042927, 304217135, 322042927),
    ("SURFACE", False, True): (322042927, 304217135, 322042927),
    ("CIRCLE", False, True): (322042927, 304217135, 322042927),
    ("SURFTRAK", False, True): (322042927, 304192559, 322018351),
}


def test_sys_status_flags_are_the_real_ones():
    for (mode, armed, origin), real in REAL_SYS_STATUS.items():
        assert sys_status_flags(MODES[mode], armed, origin) == real, (mode, armed, origin)


@pytest.mark.integration
def test_sys_status_geofence_is_present_and_healthy(late):
    """MAVProxy's fence module says "fence breach" when the GEOFENCE bit is not healthy (its
    `healthy` starts True); rov-sitl used to send no GEOFENCE bit at all."""
    emu, gcs = late
    s = gcs.wait_lockstep(emu, "SYS_STATUS")
    assert (s.onboard_control_sensors_present, s.onboard_control_sensors_enabled,
            s.onboard_control_sensors_health) == REAL_SYS_STATUS[("MANUAL", False, False)]
    assert s.onboard_control_sensors_health & GEOFENCE
    assert not s.onboard_control_sensors_enabled & GEOFENCE
    emu.advance(ORIGIN_DELAY)
    gcs.arm()
    gcs.drain()
    s = gcs.wait_lockstep(emu, "SYS_STATUS")
    assert s.onboard_control_sensors_enabled == REAL_SYS_STATUS[("MANUAL", True, True)][1]


# -- 6. ArduSub 4.7 parameter defaults ------------------------------------------------------------
def test_47_defaults_are_the_real_binarys():
    p = load_profile("4.7")
    d = {s.name: s for s in p.specs}
    assert d["ARMING_CHECK"].default == 448 and d["ARMING_CHECK"].type == "INT32"
    assert d["SERVO10_FUNCTION"].default == 7 and d["SERVO10_FUNCTION"].type == "INT16"
    assert d["ACRO_YAW_P"].default == 3.375 and d["ACRO_YAW_P"].type == "FLOAT"
    base = {s.name: s for s in load_profile("4.5").specs}
    assert [s.name for s in p.specs] == list(base)          # same parameters, same indices
    changed = {n for n in d if d[n] != base[n]}
    assert changed == {"ARMING_CHECK", "SERVO10_FUNCTION", "ACRO_YAW_P"}


@pytest.mark.parametrize("version", ["4.5", "4.7"])
def test_profile_values_are_sane(version):
    p = load_profile(version)
    store = ParamStore(p)
    for s in p.specs:
        assert s.type in MAV_PARAM_TYPE and math.isfinite(s.default)
        if s.type != "FLOAT":
            assert s.default == int(s.default)
        assert store.get(s.name) == s.default               # stored as given (in range)
    assert len({p.wire_name(s.name) for s in p.specs}) == len(p.specs)
    assert store.get("SYSID_MYGCS") == 255 and store.get("FRAME_CONFIG") == 2
    assert [store.get(f"SERVO{n}_FUNCTION") for n in range(1, 10)] == list(range(33, 41)) + [59]


@pytest.mark.integration
def test_47_manual_yaw_scale_is_one_at_the_default():
    # ACRO_YAW_P / config.h ACRO_YAW_P = 1: r = +500 gives [1600, 1400, 1400, 1600] (real)
    with running_emulator(lockstep=True, profile="4.7") as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.get_param("ACRO_YAW_P") == pytest.approx(3.375)
        gcs.arm()
        gcs.manual_control(r=500)
        until_ack(gcs)
        emu.advance(0.05)
        assert list(emu.snapshot().servo[:4]) == [1600, 1400, 1400, 1600]


# -- 7. the pilot-input failsafe ------------------------------------------------------------------
@pytest.mark.integration
def test_pilot_input_timer_refreshed_only_by_manual_control_and_overrides():
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.arm()
        for k in range(10):                                  # 5 s of GCS heartbeats alone
            gcs.heartbeat()
            until_ack(gcs)
            emu.advance(0.5)
        assert emu.snapshot().failsafe_pilot and not emu.snapshot().armed   # they do not count
        gcs.arm()
        for k in range(10):                                  # overrides whose channels all "ignore"
            gcs.override({})
            until_ack(gcs)
            emu.advance(0.5)
        assert emu.snapshot().armed and not emu.snapshot().failsafe_pilot
        for k in range(10):                                  # MANUAL_CONTROL aimed elsewhere
            gcs.mav.manual_control_send(7, 0, 0, 500, 0, 0)
            until_ack(gcs)
            emu.advance(0.5)
        assert not emu.snapshot().armed


@pytest.mark.integration
def test_pilot_input_failsafe_timing_at_50_hz():
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.arm()
        emu.advance(0.0125)                                  # 5 steps: between two 50 Hz ticks
        gcs.manual_control()
        until_ack(gcs)
        t_input = emu.time
        emu.step_until(t_input + 3.0 - 0.0025)
        assert emu.snapshot().armed
        emu.step_until(t_input + 3.0 + 0.02)                # fires at the next 50 Hz tick
        assert not emu.snapshot().armed and emu.snapshot().failsafe_pilot


@pytest.mark.integration
def test_pilot_input_failsafe_off_in_sitl_mode():
    cfg = dataclasses.replace(load_sitl_config(), pilot_failsafe=False)
    with running_emulator(lockstep=True, config=cfg) as emu, MavClient(emu.ports[0]) as gcs:
        gcs.arm()
        emu.advance(10.0)
        assert emu.snapshot().armed and not emu.snapshot().failsafe_pilot


@pytest.mark.integration
def test_truth_log_records_the_true_state_at_50_hz_while_the_sensors_lie(tmp_path):
    """rov-sitl --truth: what a bench needs to judge a flight through the realistic profile
    (rov-demo): the plant's own state, not the DVL-like fixes the vehicle reports."""
    log = tmp_path / "truth.csv"
    with running_emulator(lockstep=True, sensors="realistic", truth_log=log, scenario="current") as emu, \
            MavClient(emu.ports[0], source_system=250) as gcs:
        gcs.set_message_interval(32, 50.0)                       # LOCAL_POSITION_NED
        emu.advance(2.0)
        snap = emu.snapshot()
        reported = None
        while (m := gcs.conn.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
            reported = m
    rows = np.loadtxt(log, delimiter=",", skiprows=1)
    assert rows.shape[1] == 7
    assert np.diff(rows[:, 0]) == pytest.approx(0.02)              # 50 Hz of vehicle time
    assert rows[-1, 0] == pytest.approx(snap.t, abs=0.02)
    last = rows[np.argmin(abs(rows[:, 0] - snap.t))]
    assert last[1:4] == pytest.approx(snap.x[:3], abs=0.01)       # the truth (current: drifting)
    assert reported is not None and abs(reported.x - last[1]) > 1e-4   # the fixes are not it


@pytest.mark.integration
def test_truth_log_in_a_missing_folder_is_one_config_error(tmp_path):
    from companion.config import ConfigError
    from sitl.emulator.core import Emulator

    with pytest.raises(ConfigError, match="--truth .*cannot write"):
        Emulator(truth_log=tmp_path / "no" / "truth.csv", listen=["tcp:127.0.0.1:0"])
