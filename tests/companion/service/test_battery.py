"""The battery voltage at run time: the session reads it from what ArduSub sends, the flight
re-bounds the allocation and the controller at the start of a tick, and over loopback the
companion flying rov-sitl follows the emulated pack."""

import dataclasses

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.service.flight import Flight
from companion.service.session import VehicleSession
from companion.service.settings import load_companion_config
from companion.thrust.allocation import Allocator
from companion.thrust.thrusters import load_thrusters
from companion.vehicle.battery import UINT16_MAX
from sitl.emulator.core import load_sitl_config
from sitl.harness.lockstep import flight


def decoded(msg, component=1):
    """``msg`` as it arrives from system 1, component ``component``."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=component)
    return mav.decode(bytearray(msg.pack(mav)))


def battery_status(mv, battery_id=0):
    return decoded(M.MAVLink_battery_status_message(
        battery_id, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LION, 0x7FFF,
        [mv] + [UINT16_MAX] * 9, 500, 0, -1, 50))


def sys_status(mv, component=1):
    return decoded(M.MAVLink_sys_status_message(0, 0, 0, 0, mv, -1, -1, 0, 0, 0, 0, 0, 0), component)


@pytest.fixture
def session(vehicle):
    return VehicleSession(load_companion_config("companion.yaml", connect="tcp:127.0.0.1:9"),
                          vehicle, clock=lambda: 0.0)


def test_the_session_reads_the_pack_voltage_from_battery_status_and_sys_status(session):
    for k in range(3):
        session.handle(battery_status(13500), 0.5 * k)
        session.handle(sys_status(13500), 0.5 * k + 0.25)
    assert session.battery.voltage == pytest.approx(13.5)


def test_garbage_and_foreign_voltages_leave_the_bounds_alone(session):
    for k in range(20):
        session.handle(sys_status(UINT16_MAX), k)
        session.handle(sys_status(0), k)
        session.handle(battery_status(25000), k)          # above the T200 data
        session.handle(battery_status(13000, battery_id=1), k)   # another battery
        session.handle(sys_status(13000, component=42), k)    # not the autopilot
    assert session.battery.voltage == 16.0 and session.battery.smoothed is None


class _Controller:
    def __init__(self):
        self.volts = []

    def set_voltage(self, v):
        self.volts.append(v)
        return v


def test_the_flight_re_bounds_allocation_and_controller_together(session, vehicle):
    thr = load_thrusters()
    f = Flight(session.cfg, vehicle, thr, session, counters=None)
    f.allocator, f.controller = Allocator(thr), _Controller()
    first = f.allocator
    assert not f.follow_battery() and f.allocator is first       # no report yet: 16 V
    for k in range(5):
        session.handle(sys_status(13000), 0.5 * k)
    assert f.follow_battery()
    assert f.allocator.cfg.voltage == pytest.approx(13.0) and f.controller.volts == [pytest.approx(13.0)]
    assert f.allocator.upper.max() < first.upper.max()
    assert not f.follow_battery() and len(f.controller.volts) == 1    # once per move


@pytest.mark.integration
def test_the_companion_flying_rov_sitl_follows_a_drained_pack():
    sitl = load_sitl_config()
    drained = dataclasses.replace(sitl, battery=dataclasses.replace(sitl.battery, charge=0.15))
    with flight(emulator={"config": drained}) as f:
        f.engage()
        f.step(int(5.0 / f.period))
        pack = f.emu.battery.voltage
        assert pack < 13.8
        comp = f.companion
        assert comp.session.battery.voltage == pytest.approx(pack, abs=0.25)
        alloc = comp.flight.allocator
        assert alloc.cfg.voltage == comp.session.battery.voltage
        assert alloc.upper.max() < Allocator(load_thrusters()).upper.max()
        # the PWM sent is the allocation's at that voltage
        r = f.reports[-1]
        if r.result is not None and r.result.f is None:
            pwm, _ = alloc.wrench_to_pwm(r.result.tau)
            assert np.array_equal(pwm, r.pwm)
        assert comp.counters.solver_failures == 0
