"""Preflight refuses an unsafe vehicle with the one-line fix."""

import pytest

from companion.vehicle.link import LinkError, parse_endpoint
from companion.vehicle.preflight import PreflightError, check_vehicle


def heavy(**over):
    p = {"FRAME_CONFIG": 2, "RC_OVERRIDE_TIME": 1.0, "FS_GCS_ENABLE": 2, "SYSID_MYGCS": 255}
    p.update({f"SERVO{n}_FUNCTION": 32 + n for n in range(1, 9)})
    p.update({f"MOT_{n}_DIRECTION": 1 for n in range(1, 9)})
    p.update(over)
    return p


def test_heavy_passes():
    setup = check_vehicle(heavy(MOT_3_DIRECTION=-1))
    assert setup.motor_directions == (1, 1, -1, 1, 1, 1, 1, 1)
    assert setup.servo_of_motor == {m: m for m in range(1, 9)}
    assert setup.warnings == ()


def test_47_names():
    p = heavy()
    del p["SYSID_MYGCS"]
    p["MAV_GCS_SYSID"] = 255
    assert check_vehicle(p).gcs_sysid == 255


@pytest.mark.parametrize("over,fix", [
    (dict(FRAME_CONFIG=1), "set FRAME_CONFIG = 2"),
    (dict(SYSID_MYGCS=254), "set SYSID_MYGCS = 255"),
    (dict(RC_OVERRIDE_TIME=0), "set RC_OVERRIDE_TIME = 1"),
    (dict(RC_OVERRIDE_TIME=-1), "set RC_OVERRIDE_TIME = 1"),
    (dict(RC_OVERRIDE_TIME=3.0), "set RC_OVERRIDE_TIME = 1"),     # ArduSub's default: too long
    (dict(RC_OVERRIDE_TIME=10.0), "set RC_OVERRIDE_TIME = 1"),
    (dict(MOT_5_DIRECTION=0), "set MOT_5_DIRECTION to 1 or -1"),
    (dict(SERVO4_FUNCTION=1), "set SERVO4_FUNCTION = 36"),
    (dict(SERVO2_FUNCTION=33), "set SERVO2_FUNCTION = 34"),
])
def test_refusals_name_the_fix(over, fix):
    with pytest.raises(PreflightError) as info:
        check_vehicle(heavy(**over))
    assert fix in str(info.value) and "\n" not in str(info.value)


def test_the_override_time_maximum_is_configurable():
    assert check_vehicle(heavy(RC_OVERRIDE_TIME=3.0), max_override_timeout=3.0).override_timeout == 3.0
    with pytest.raises(PreflightError, match="longer than output.max_override_time = 0.5 s"):
        check_vehicle(heavy(RC_OVERRIDE_TIME=1.0), max_override_timeout=0.5)


def test_left_in_passthrough_is_recovered():
    setup = check_vehicle(heavy(SERVO1_FUNCTION=59, SERVO2_FUNCTION=60))
    assert setup.original_functions[1] == 33 and setup.original_functions[2] == 34
    assert len(setup.warnings) == 2


@pytest.mark.parametrize("url", ["tcp:127.0.0.1:5760", "udpin:127.0.0.1:14550", "/dev/ttyACM0,115200"])
def test_endpoint_ok(url):
    assert parse_endpoint(url) == url


@pytest.mark.parametrize("url", ["127.0.0.1:5760", "tcp:127.0.0.1", "http://x", "tcp:127.0.0.1:99999", ""])
def test_endpoint_bad(url):
    with pytest.raises(LinkError, match="must be|port"):
        parse_endpoint(url)


@pytest.mark.parametrize("fs_gcs", [3, 4])
def test_a_depth_hold_or_surface_failsafe_that_a_disarm_would_preempt_is_one_warning(fs_gcs):
    """Issue 23.6: ArduSub's defaults (FS_PILOT_INPUT 2, FS_PILOT_TIMEOUT 3 s, FS_GCS_TIMEOUT 5 s)
    with FS_GCS_ENABLE 3 (depth hold) or 4 (surface): after a tether cut the vehicle disarms at
    about 8 s, before the GCS failsafe at about 10 s, so the operator's choice never acts."""
    setup = check_vehicle(heavy(FS_GCS_ENABLE=fs_gcs, FS_PILOT_INPUT=2, FS_PILOT_TIMEOUT=3.0,
                                FS_GCS_TIMEOUT=5.0))
    (w,) = setup.warnings
    assert "\n" not in w and f"FS_GCS_ENABLE = {fs_gcs}" in w and "FS_PILOT_INPUT = 2 disarms first" in w
    assert "set FS_PILOT_INPUT = 1" in w


@pytest.mark.parametrize("over", [
    dict(FS_GCS_ENABLE=3, FS_PILOT_INPUT=1, FS_PILOT_TIMEOUT=3.0, FS_GCS_TIMEOUT=5.0),   # warn only
    dict(FS_GCS_ENABLE=3, FS_PILOT_INPUT=2, FS_PILOT_TIMEOUT=8.0, FS_GCS_TIMEOUT=5.0),   # GCS first
    dict(FS_GCS_ENABLE=2, FS_PILOT_INPUT=2, FS_PILOT_TIMEOUT=3.0, FS_GCS_TIMEOUT=5.0),   # both disarm
    dict(FS_GCS_ENABLE=4),                                                                # not read
])
def test_failsafes_that_agree_give_no_warning(over):
    assert check_vehicle(heavy(**over)).warnings == ()


@pytest.mark.parametrize("over,says", [
    (dict(SCR_ENABLE=0), "SCR_ENABLE = 0: no reboot guard"),
    (dict(SCR_ENABLE=0, RGUARD_ENABLE=1), "SCR_ENABLE = 0: no reboot guard"),   # installed, scripting off
    (dict(SCR_ENABLE=1), "no RGUARD_ENABLE: the reboot guard is not installed"),  # or not started yet
    (dict(SCR_ENABLE=1, RGUARD_ENABLE=0), "set RGUARD_ENABLE = 1"),
])
def test_a_vehicle_without_the_reboot_guard_is_one_warning_not_a_refusal(over, says):
    """Issue 23.6: ArduSub stores the passthrough functions, so without the guard script a reboot
    while engaged boots with the thrusters on RC 9-16 (docs/reboot.md). A warning: boards
    without scripting (1 MB flash) must still fly, and the companion restores once it is back."""
    (w,) = check_vehicle(heavy(**over)).warnings
    assert says in w and "\n" not in w
    assert w.startswith("SCR_ENABLE = 0") == (over["SCR_ENABLE"] == 0)
    if over["SCR_ENABLE"] == 0 or "RGUARD_ENABLE" not in over:
        assert "rov_reboot_guard.lua" in w


@pytest.mark.parametrize("over,output", [
    (dict(SCR_ENABLE=1, RGUARD_ENABLE=1), "passthrough"),   # the guard runs
    (dict(), "passthrough"),                                # SCR_ENABLE not read: no scripting, or lost
    (dict(SCR_ENABLE=0), "mixer"),                          # the mixer never touches SERVOn_FUNCTION
])
def test_no_reboot_guard_warning_where_it_is_running_or_not_needed(over, output):
    assert check_vehicle(heavy(**over), output=output).warnings == ()
