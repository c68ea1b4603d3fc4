"""The battery voltage judge (companion.vehicle.battery): what ArduSub reports, read as MAVLink
defines it; garbage ignored; the judged voltage smoothed and moved with a hysteresis."""

import logging
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.config import ConfigError, resolve
from companion.vehicle.battery import (UINT16_MAX, BatteryJudge, battery_status_volts,
                                       load_battery_monitor, sys_status_volts)


def battery_status(cells, battery_id=0, ext=(0, 0, 0, 0)):
    cells = list(cells) + [UINT16_MAX] * (10 - len(cells))
    return M.MAVLink_battery_status_message(battery_id, M.MAV_BATTERY_FUNCTION_ALL,
                                            M.MAV_BATTERY_TYPE_LION, 0x7FFF, cells, 1000, 0, -1,
                                            80, voltages_ext=list(ext))


def sys_status(mv):
    return M.MAVLink_sys_status_message(0, 0, 0, 0, mv, -1, -1, 0, 0, 0, 0, 0, 0)


@pytest.fixture
def cfg():
    return load_battery_monitor()


def confirmed(cfg, volts=16.0, t0=0.0):
    """A judge whose link has confirmed ``volts``."""
    j = BatteryJudge(cfg)
    for k in range(cfg.confirm_samples):
        j.sample(t0 + 0.5 * k, volts)
    assert j.smoothed == pytest.approx(volts)
    return j


def test_the_pack_voltage_is_cell_0_of_a_pack_only_monitor_or_the_sum_of_the_cells():
    assert battery_status_volts(battery_status([15432])) == pytest.approx(15.432)
    assert battery_status_volts(battery_status([4100, 4050, 4000, 3950])) == pytest.approx(16.1)
    # above 65534 mV the remainder follows in cell 1 (MAVLink common.xml)
    assert battery_status_volts(battery_status([65534, 4466])) == pytest.approx(70.0)
    assert battery_status_volts(battery_status([4000] * 10, ext=(4000, 4000, 0, 0))) == pytest.approx(48.0)


def test_missing_or_other_batteries_give_no_voltage():
    assert battery_status_volts(battery_status([])) is None              # every cell UINT16_MAX
    assert battery_status_volts(battery_status([15000], battery_id=1)) is None
    assert sys_status_volts(sys_status(0)) is None                       # ArduPilot: no monitor
    assert sys_status_volts(sys_status(UINT16_MAX)) is None              # MAVLink: not sent
    assert sys_status_volts(sys_status(14800)) == pytest.approx(14.8)


def test_the_monitor_settings_come_from_the_vehicle_file(cfg):
    assert cfg.initial_v == 16.0 and cfg.range_v == (10.0, 20.0)
    assert 0.1 <= cfg.hysteresis_v <= 0.2 and cfg.time_constant_s > 0 and cfg.confirm_samples > 1


def test_the_first_voltage_of_a_link_needs_consistent_samples(cfg):
    j = BatteryJudge(cfg)
    for k in range(cfg.confirm_samples - 1):
        assert not j.sample(0.5 * k, 13.0)
        assert j.voltage == 16.0
    assert j.sample(10.0, 13.0)
    assert j.voltage == pytest.approx(13.0) and j.changes == 1


@pytest.mark.parametrize("garbage", [None, math.nan, math.inf, -math.inf, 0.0, -16.0, 9.0, 21.0,
                                     65.535, "16", b"16", object()])
def test_garbage_voltages_never_move_the_bounds(cfg, garbage):
    j = confirmed(cfg, 15.0)
    before = (j.voltage, j.smoothed)
    for k in range(3 * cfg.confirm_samples):
        assert not j.sample(10.0 + k, garbage)
    assert (j.voltage, j.smoothed) == before
    assert sum(j.rejected.values()) == 3 * cfg.confirm_samples


def test_a_wild_jump_is_ignored_and_logged_once(cfg, caplog):
    j = confirmed(cfg, 15.0)
    with caplog.at_level(logging.WARNING, logger="companion.vehicle.battery"):
        for k in range(20):       # a glitch every other sample never confirms itself
            j.sample(10.0 + k, 19.5 if k % 2 else 15.0)
    assert j.voltage == 15.0 and j.smoothed == pytest.approx(15.0)
    assert j.rejected == {"jump": 10}
    assert len([r for r in caplog.records if "ignored" in r.getMessage()]) == 1


def test_a_confirmed_step_is_followed_smoothly(cfg):
    j = confirmed(cfg, 16.0)
    for k in range(cfg.confirm_samples):
        j.sample(10.0 + 0.5 * k, 14.0)
    assert j.rejected["jump"] == cfg.confirm_samples - 1
    assert 14.0 < j.smoothed < 16.0           # low-passed, not adopted at once
    for k in range(200):
        j.sample(20.0 + 0.5 * k, 14.0)
    assert j.voltage == pytest.approx(14.0, abs=cfg.hysteresis_v)


def test_a_brief_sag_under_load_does_not_re_bound(cfg):
    j = confirmed(cfg, 16.0)
    t = 2.0
    for volts, seconds in ((16.0, 10.0), (15.0, 1.0), (16.0, 10.0)):   # a 1 s thrust burst, 4 Hz
        for _ in range(int(seconds * 4)):
            t += 0.25
            assert not j.sample(t, volts)
    assert j.changes == 0 and j.voltage == 16.0


def test_a_sustained_sag_does_re_bound(cfg):
    j = confirmed(cfg, 16.0)
    moved = [j.sample(2.0 + 0.25 * k, 15.0) for k in range(4 * 30)]   # 30 s under load
    assert any(moved) and j.voltage < 15.3


def test_a_slow_drain_moves_the_voltage_in_hysteresis_steps(cfg):
    j = confirmed(cfg, 16.8)
    volts, moves = [], []
    for k in range(2000):                      # 16.8 -> 13.8 V over 1000 s, 2 Hz
        v = 16.8 - 3.0 * k / 2000
        if j.sample(10.0 + 0.5 * k, v):
            moves.append(j.voltage)
        volts.append(j.voltage)
    assert j.voltage < 14.2
    assert all(abs(b - a) >= cfg.hysteresis_v for a, b in zip([16.8] + moves, moves))
    assert len(moves) <= 3.0 / cfg.hysteresis_v + 1


def test_a_new_link_must_confirm_its_voltage_again_but_keeps_the_last_good_meanwhile(cfg):
    j = confirmed(cfg, 14.0)
    for k in range(100):
        j.sample(10.0 + k, 14.0)
    j.forget()
    assert j.voltage == pytest.approx(14.0, abs=cfg.hysteresis_v) and j.smoothed is None
    j.sample(200.0, 16.5)
    assert j.voltage == pytest.approx(14.0, abs=cfg.hysteresis_v)


def test_a_bad_monitor_setting_is_one_config_line(tmp_path):
    vehicle = resolve("vehicle/bluerov2_heavy.yaml")
    src = vehicle.read_text().replace("curve: ../thrusters/t200.yaml",
                                      f"curve: {vehicle.parent.parent / 'thrusters/t200.yaml'}")
    p = tmp_path / "v.yaml"
    p.write_text(src.replace("hysteresis_v: 0.15", "hysteresis_v: -1"))
    with pytest.raises(ConfigError, match="hysteresis_v") as e:
        load_battery_monitor(str(p))
    assert "\n" not in str(e.value)
