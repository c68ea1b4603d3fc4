"""The reboot guard as rov-sitl models it (companion/vehicle/lua/rov_reboot_guard.lua at boot):
with scripting on, a boot gives Motor m back on every output left at RCIN(8 + m); without it
ArduSub boots with the thrusters in passthrough, as the real firmware does (docs/reboot.md)."""

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.vehicle.ardusub import motor_function, passthrough_function
from sitl.emulator.ardusub import MODES, ArduSub
from sitl.emulator.params import ParamStore, load_profile
from sitl.harness.clients import MavClient, running_emulator

MOTORS = [motor_function(m) for m in range(1, 9)]


def make_sub(version: str = "4.5", **params: float) -> ArduSub:
    return ArduSub(ParamStore(load_profile(version), overrides=params))


def functions(sub: ArduSub) -> list[int]:
    return [int(sub.params.get(f"SERVO{s}_FUNCTION")) for s in range(1, 9)]


def engage(sub: ArduSub, servo_of_motor: dict[int, int] | None = None) -> None:
    """What the companion writes on engage: RCIN(8 + m) on the output of motor m."""
    for m, s in (servo_of_motor or {m: m for m in range(1, 9)}).items():
        sub.params.set(f"SERVO{s}_FUNCTION", passthrough_function(m))


def test_scripting_is_off_by_default_as_on_ardusub():
    assert make_sub().params.get("SCR_ENABLE") == 0
    assert make_sub("4.7").params.get("SCR_ENABLE") == 0


def test_without_the_guard_a_reboot_keeps_the_thrusters_in_passthrough():
    sub = make_sub()
    engage(sub)
    sub.reboot(10.0)
    assert functions(sub) == [passthrough_function(m) for m in range(1, 9)]
    assert not any("RGUARD" in text for _, text in sub.texts)


@pytest.mark.parametrize("version", ["4.5", "4.7"])
def test_with_scripting_on_the_boot_gives_the_motors_back(version):
    sub = make_sub(version, SCR_ENABLE=1)
    sub.armed, sub.mode = True, MODES["GUIDED"]
    engage(sub)
    sub.reboot(10.0)
    assert functions(sub) == MOTORS
    assert not sub.armed and sub.mode == MODES["MANUAL"]
    assert (4, "RGUARD: Motor on SERVO 12345678 at boot") in sub.texts


def test_the_guard_acts_at_power_on_too():
    store = ParamStore(load_profile("4.5"), overrides={"SCR_ENABLE": 1, "SERVO3_FUNCTION": passthrough_function(3)})
    assert functions(ArduSub(store)) == MOTORS


def test_a_half_written_passthrough_is_completed():
    sub = make_sub(SCR_ENABLE=1)
    engage(sub, {1: 1, 2: 2, 3: 3})
    sub.reboot(1.0)
    assert functions(sub) == MOTORS


def test_motors_on_other_outputs_go_back_to_their_own_output():
    sub = make_sub(SCR_ENABLE=1, SERVO1_FUNCTION=motor_function(2), SERVO2_FUNCTION=motor_function(1))
    engage(sub, {2: 1, 1: 2} | {m: m for m in range(3, 9)})
    assert functions(sub)[:2] == [passthrough_function(2), passthrough_function(1)]
    sub.reboot(1.0)
    assert functions(sub) == [motor_function(2), motor_function(1)] + MOTORS[2:]


@pytest.mark.parametrize("over", [
    {"RGUARD_ENABLE": 0},                                       # the guard turned off
    {"FRAME_CONFIG": 1},                                        # not the Heavy
    {"SERVO7_FUNCTION": 1},                                     # an output that is not a motor
    {"SERVO8_FUNCTION": passthrough_function(1)},               # Motor1 would be on two outputs
])
def test_a_set_the_companion_did_not_write_is_left_alone(over):
    sub = make_sub(SCR_ENABLE=1)
    engage(sub, {m: m for m in range(1, 7)})
    for name, value in over.items():
        sub.params.set(name, value)
    before = functions(sub)
    sub.reboot(1.0)
    assert functions(sub) == before


@pytest.mark.integration
def test_over_mavlink_the_emulated_heavy_has_the_guard_and_a_reboot_restores():
    """config/sitl.yaml's vehicle is set up as the README says, guard included: PARAM_SET of
    RCIN9..16, MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, and SERVO1..8 read back as Motor1..8."""
    with running_emulator(lockstep=True) as emu, MavClient(emu.ports[0]) as gcs:
        assert gcs.get_param("SCR_ENABLE") == 1 and gcs.get_param("RGUARD_ENABLE") == 1
        for m in range(1, 9):
            assert gcs.set_param(f"SERVO{m}_FUNCTION", passthrough_function(m)) == passthrough_function(m)
        assert gcs.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == 0
        emu.advance(emu.cfg.reboot_s)                   # the boot: nothing answers
        assert [gcs.get_param(f"SERVO{m}_FUNCTION") for m in range(1, 9)] == MOTORS
