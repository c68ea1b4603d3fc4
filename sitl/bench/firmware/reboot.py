"""ArduSub reboots with its thrusters in passthrough, with and without the reboot guard (issue 23.6).

Runs *inside* the loopback-only namespace of the real ArduSub SITL (``run.sh exec python -m
sitl.bench.firmware.reboot``), started with ``WIPE=0`` and companion/vehicle/lua/rov_reboot_guard.lua
in its ``scripts/`` folder, scripting off (SCR_ENABLE 0, ArduSub's default). As the pilot
(:class:`sitl.bench.firmware.driver.Pilot` on SERIAL1) it:

1. arms in MANUAL and writes SERVO1..8_FUNCTION = RCIN9..16 as the companion does on engage;
2. reboots armed (forced MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, as a watchdog reset): without scripting
   ArduSub boots with the functions still RCIN9..16; armed in MANUAL, the joystick moves nothing;
3. sets SCR_ENABLE = 1 (the outputs still in passthrough) and reboots armed again: the guard puts
   Motor1..8 back at boot, and the joystick drives the thrusters;
4. disarmed, writes RCIN9..16 again: the guard gives Motor1..8 back after its 5 s disarmed.

The measurement is what the pilot sees: PARAM_VALUE (ArduPilot sends it to every link when the
script saves a parameter), SERVO_OUTPUT_RAW, STATUSTEXT. One JSON object is written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from companion.vehicle.ardusub import MANUAL, PWM_NEUTRAL
from sitl.bench.firmware.driver import MOTOR_FN, RCIN_FN, Pilot, ScenarioError

FORWARD = (600, 0, 500, 0)        # MANUAL_CONTROL x, y, z (500 = neutral), r: forward at 60 %
MOVED_US = 50                     # a thruster output this far from neutral is thrust


def functions(p: Pilot) -> list[int | None]:
    vals = [p.read_param(n) for n in MOTOR_FN]
    return [None if v is None else int(v) for v in vals]


def write(p: Pilot, values: dict[str, int], timeout: float = 5.0) -> bool:
    """PARAM_SET each and wait for the echoes, as the companion's ParamWrite does before read-back."""
    for name, v in values.items():
        p.params.pop(name, None)
        p.set_param(name, v)
    return p.wait(lambda: all(p.params.get(n) == float(v) for n, v in values.items()), timeout)


def first_answers(p: Pilot, timeout: float = 10.0) -> tuple[int | None, float | None]:
    """SERVO1_FUNCTION as first read after a boot, and when it was first read as Motor1 (the
    guard saves all eight in one go): an upper bound of boot to restored (the script's own
    STATUSTEXT, "at boot +N ms", is exact, but is lost when it leaves before the link is back)."""
    first, end = None, time.monotonic() + timeout
    while time.monotonic() < end:
        v = p.read_param("SERVO1_FUNCTION", timeout=0.6)
        if v is None:
            continue
        first = int(v) if first is None else first
        if int(v) == MOTOR_FN["SERVO1_FUNCTION"]:
            return first, time.monotonic()
    return first, None


def arm_manual(p: Pilot, attempts: int = 5) -> bool:
    for _ in range(attempts):            # just after boot ArduSub may refuse the first arm
        p.set_mode(MANUAL)
        p.arm()
        if p.wait(lambda: p.armed and p.mode == MANUAL, 2.0):
            return True
    return False


def joystick_thrust(p: Pilot, seconds: float = 1.5) -> int:
    """Forward stick for ``seconds``: the largest distance from neutral (us) of any motor output
    that has a pulse (0 us = no pulse: a thruster ESC stops)."""
    p.sticks = FORWARD
    t0 = time.monotonic()
    p.wait(lambda: False, seconds)
    p.sticks = None
    outs = [pwm for t, pwm in list(p.servo) if t >= t0 + 0.5]
    return max((abs(v - PWM_NEUTRAL) for pwm in outs for v in pwm if v), default=0)


def run(port: int) -> dict[str, Any]:
    t_start = time.monotonic()
    p = Pilot(f"tcp:127.0.0.1:{port}")
    out: dict[str, Any] = {}
    try:
        out["scr_enable_at_start"] = p.read_param("SCR_ENABLE")
        # 1. engaged as the companion leaves it: armed, RCIN9..16
        if not arm_manual(p):
            raise ScenarioError("the vehicle did not arm in MANUAL")
        if not write(p, RCIN_FN):
            raise ScenarioError("SERVO1..8_FUNCTION = RCIN9..16 not echoed")
        # 2. a reboot without the guard
        t_cmd = time.monotonic()
        t_boot = p.reboot()
        before = {"boot_s": round(t_boot - t_cmd, 2), "functions": functions(p),
                  "restore_event": p.restore_event(t_cmd) is not None}
        before["armed"] = arm_manual(p)
        before["joystick_us"] = joystick_thrust(p) if before["armed"] else None
        out["without_guard"] = before
        # 3. scripting on (needs a reboot), the outputs still in passthrough, rebooted armed
        if not write(p, {"SCR_ENABLE": 1}):
            raise ScenarioError("SCR_ENABLE = 1 not echoed")
        t_cmd = time.monotonic()
        t_boot = p.reboot()
        t_link = time.monotonic()
        first, t_motor = first_answers(p)
        after: dict[str, Any] = {
            "boot_s": round(t_boot - t_cmd, 2), "link_back_after_boot_s": round(t_link - t_boot, 2),
            "first_answer": first,
            "motor_seen_after_boot_s": None if t_motor is None else round(t_motor - t_boot, 2),
            "guard_param": p.read_param("RGUARD_ENABLE"),
            "functions": functions(p)}
        after["armed"] = arm_manual(p)
        after["joystick_us"] = joystick_thrust(p) if after["armed"] else None
        out["with_guard"] = after
        # 4. disarmed with the outputs in passthrough (a companion that died and never restored)
        p.arm(False)
        p.wait(lambda: not p.armed, 3.0)
        t_set = time.monotonic()
        if not write(p, RCIN_FN):
            raise ScenarioError("SERVO1..8_FUNCTION = RCIN9..16 (disarmed) not echoed")
        ev = p.wait(lambda: p.restore_event(t_set + 0.2) is not None, 10.0) and p.restore_event(t_set + 0.2)
        out["disarmed"] = {"restored_after_s": round(ev[0] - t_set, 2) if ev else None,
                           "armed_at_restore": ev[1] if ev else None, "functions": functions(p)}
    except ScenarioError as exc:
        out["error"] = str(exc)
    finally:
        out["texts"] = [txt for _, txt in p.texts if txt.startswith("RGUARD")]
        out["wall_s"] = round(time.monotonic() - t_start, 1)
        p.sticks = None
        p.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.bench.firmware.reboot")
    ap.add_argument("--port", type=int, default=5762, help="SERIAL1 of the SITL instance (5762 + 10 I)")
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args(argv)
    res = run(args.port)
    args.json.write_text(json.dumps(res, indent=2))
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
