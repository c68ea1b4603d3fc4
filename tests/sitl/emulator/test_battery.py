"""rov-sitl's battery over MAVLink: SYS_STATUS and BATTERY_STATUS report the emulated pack, its
voltage drops under thrust, and the truth plant's thrust is the T200's at that voltage."""

import dataclasses

import numpy as np
import pytest

from companion.thrust.allocation import pwm_to_wrench
from companion.thrust.thrusters import T200Curve
from companion.vehicle.battery import battery_status_volts, sys_status_volts
from sitl.emulator.core import Emulator, load_sitl_config
from sitl.harness.clients import MavClient, running_emulator

MANUAL = 19


def config(**battery):
    cfg = load_sitl_config()
    return dataclasses.replace(cfg, battery=dataclasses.replace(cfg.battery, **battery))


def test_the_plant_takes_the_thrust_at_the_voltage_it_reports():
    emu = Emulator(config=config(charge=0.0), listen=["tcp:127.0.0.1:0"], lockstep=True)
    pwm = np.array([1700.0] * 4 + [1500.0] * 4)
    tau = emu.call(lambda e: (e._step(), e.battery.step(e.dt, pwm), e._tau_cmd)[-1])
    assert emu.snapshot().battery_v == pytest.approx(emu.battery.voltage)
    assert 12.5 < emu.battery.voltage < 13.1
    curve = emu.battery.curve()
    # the emulator's own step, with these pulses, uses the curve at the reported voltage
    assert np.allclose(pwm_to_wrench(pwm, emu.thrusters, emu.physical_directions, curve),
                       pwm_to_wrench(pwm, dataclasses.replace(emu.thrusters, voltage=curve.voltage),
                                     emu.physical_directions))
    assert curve.max_forward < T200Curve.load(16.0).max_forward
    assert np.allclose(tau, 0.0)          # disarmed: ArduSub sends neutral


@pytest.mark.integration
def test_the_reported_voltage_drops_under_thrust():
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        rest_bs = battery_status_volts(gcs.wait_lockstep(emu, "BATTERY_STATUS"))
        rest_ss = sys_status_volts(gcs.wait_lockstep(emu, "SYS_STATUS"))
        assert rest_bs == pytest.approx(emu.battery.voltage, abs=0.002)
        assert rest_ss == pytest.approx(rest_bs, abs=0.002)
        assert rest_bs > 16.7
        gcs.set_mode(MANUAL)
        gcs.arm()
        for _ in range(10):                     # full down-throttle for 1 s (sticks at the rate)
            gcs.manual_control(z=0)
            gcs.advance(0.1)
        loaded = sys_status_volts(gcs.wait_lockstep(emu, "SYS_STATUS", step=0.05))
        gcs.manual_control(z=0)
        snap = emu.snapshot()
        assert max(abs(p - 1500) for p in snap.thruster_pwm) >= 200
        assert emu.battery.current > 10.0
        assert loaded < rest_bs - 0.2
        r = emu.cfg.battery.internal_resistance_ohm
        assert rest_bs - loaded == pytest.approx(r * (emu.battery.current - emu.cfg.battery.hotel_current_a), abs=0.05)
        status = gcs.wait_lockstep(emu, "BATTERY_STATUS")
        assert status.current_battery > 1000 and status.current_consumed >= 0
