"""The emulated pack (sitl.world.battery): sags with the T200 data's current, drains with the
charge drawn, and hands the plant the thrust curve at the voltage it reports."""

import pytest

from companion.thrust.thrusters import DEFAULT_CURVE, T200Curve
from sitl.emulator.core import load_sitl_config
from sitl.world.battery import VOLTAGE_STEP, Battery, BatteryModel


@pytest.fixture
def model():
    return load_sitl_config().battery


def test_a_full_pack_at_rest_reports_its_full_voltage_less_the_hotel_sag(model):
    b = Battery(model, DEFAULT_CURVE)
    assert b.voltage == pytest.approx(model.full_v - model.internal_resistance_ohm * model.hotel_current_a)


def test_the_voltage_drops_under_thrust_by_the_t200_current_times_the_resistance(model):
    b = Battery(model, DEFAULT_CURVE)
    rest = b.step(0.0025, [1500] * 8)
    amps = 4 * b.curve().current(1800)        # at the voltage before the step
    loaded = b.step(0.0025, [1800] * 4 + [1500] * 4)
    assert amps > 40.0                                    # ~12 A each in Blue Robotics' data
    assert rest - loaded == pytest.approx(model.internal_resistance_ohm * amps, rel=0.02)
    assert b.step(0.0025, [1500] * 8) == pytest.approx(rest, abs=1e-3)   # the sag recovers


def test_the_pack_drains_with_the_charge_drawn():
    m = BatteryModel(capacity_ah=0.2, internal_resistance_ohm=0.0, hotel_current_a=0.0)
    b = Battery(m, DEFAULT_CURVE)
    drawn = 0.0
    for _ in range(400 * 10):                             # 10 s with two thrusters at 1900 us
        b.step(0.0025, [1900, 1900] + [1500] * 6)
        drawn += b.current * 0.0025 / 3600
        assert 2 * 15.0 < b.current < 2 * 27.0            # the data: 24 A at 16 V, less lower
    assert b.consumed_ah == pytest.approx(drawn)
    assert b.charge == pytest.approx(1.0 - b.consumed_ah / m.capacity_ah)
    assert b.voltage == pytest.approx(m.empty_v + b.charge * (m.full_v - m.empty_v))
    assert b.voltage < m.full_v - 1.5


def test_no_pulse_and_neutral_draw_nothing():
    m = BatteryModel(hotel_current_a=0.0)
    b = Battery(m, DEFAULT_CURVE)
    b.step(1.0, [0.0] * 4 + [1500.0] * 4)
    assert b.current == 0.0 and b.charge == 1.0


def test_the_thrust_curve_is_the_one_at_the_reported_voltage_within_the_published_range():
    b = Battery(BatteryModel(charge=0.3), DEFAULT_CURVE)
    assert b.curve().voltage == pytest.approx(b.voltage, abs=VOLTAGE_STEP / 2 + 1e-9)
    assert b.curve().max_forward < T200Curve.load(16.0).max_forward
    flat = Battery(BatteryModel(full_v=9.0, empty_v=8.0), DEFAULT_CURVE)     # below the data
    assert flat.thrust_voltage() == 10.0


def test_a_wrong_battery_model_is_refused():
    with pytest.raises(ValueError, match="empty_v < full_v"):
        BatteryModel(full_v=13.0, empty_v=16.0)
