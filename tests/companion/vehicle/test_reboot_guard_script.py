"""The reboot guard script ships with the package and speaks the companion's numbers.

Lua cannot import them, so each constant the script writes is checked against the one source
in Python (companion.vehicle.ardusub, companion.vehicle.preflight). What it does on the real
firmware: tests/sitl/bench/test_reboot_firmware.py; in rov-sitl: tests/sitl/emulator/test_reboot_guard.py.
"""

import re
from importlib import resources

from companion.vehicle.ardusub import MOTOR_FUNCTION_BASE, N_MOTORS, RCIN_FUNCTION_BASE
from companion.vehicle.preflight import GUARD_PARAMS

SCRIPT = resources.files("companion.vehicle") / "lua" / "rov_reboot_guard.lua"


def constant(text: str, name: str) -> int:
    m = re.search(rf"^local {name} = (\d+)", text, re.M)
    assert m, name
    return int(m.group(1))


def test_the_script_is_package_data_with_a_header_saying_what_it_needs():
    text = SCRIPT.read_text()
    head = text.split("]]", 1)[0]
    for need in ("SCR_ENABLE = 1", "reboot", "APM/scripts", "scripts/", "RGUARD_ENABLE", "docs/reboot.md"):
        assert need in head, need


def test_the_script_maps_the_functions_the_companion_writes():
    text = SCRIPT.read_text()
    assert constant(text, "MOTOR_BASE") == MOTOR_FUNCTION_BASE
    assert constant(text, "RCIN_BASE") == RCIN_FUNCTION_BASE
    assert constant(text, "N_OUTPUTS") == N_MOTORS
    assert constant(text, "FRAME_VECTORED_6DOF") == 2     # preflight's FRAME_CONFIG


def test_the_parameter_preflight_looks_for_is_the_one_the_script_adds():
    text = SCRIPT.read_text()
    prefix = re.search(r'param:add_table\(TABLE_KEY, "(\w+)"', text).group(1)
    name = re.search(r'param:add_param\(TABLE_KEY, 1, "(\w+)"', text).group(1)
    assert ("SCR_ENABLE", prefix + name) == GUARD_PARAMS
    assert len(prefix + name) <= 16
