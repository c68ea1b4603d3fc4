"""The README's rehearsal (section "Rehearse on the emulator"): ``rov-sitl`` with realistic
sensors, a current and ArduSub 4.7's names, ``rov-companion run`` pointed at it, and the scripted
pilot (``python -m sitl.harness.pilot``) with its joystick on, as QGroundControl flies. Judged
at the vehicle: the pilot's script ends 0 (the companion engaged, flew its ``--fly`` seconds and
handed back on MANUAL), the thrusters were driven while it flew, and the vehicle ends disarmed in
MANUAL with its outputs back on Motor1..8."""

import re
import subprocess
import sys

import pytest

from companion.vehicle.ardusub import MANUAL, motor_function
from sitl.harness.clients import running_emulator
from sitl.harness.lockstep import DEEP_START


@pytest.mark.integration
def test_the_rehearsal_flies_with_the_joystick_on_and_hands_back_to_the_pilot():
    with running_emulator(listen=["tcp:127.0.0.1:0", "tcp:127.0.0.1:0"], sensors="realistic",
                          scenario="current", profile="4.7", x0=DEEP_START) as emu:
        comp = subprocess.Popen([sys.executable, "-m", "companion.service.cli", "run", "--connect",
                                 f"tcp:127.0.0.1:{emu.ports[0]}", "--status-period", "0"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        try:
            pilot = subprocess.run([sys.executable, "-m", "sitl.harness.pilot", "--port", str(emu.ports[1]),
                                    "--fly", "8", "--wait", "120", "--joystick"],
                                   stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=180)
            snap = emu.snapshot()
            functions = [emu.call(lambda e, i=i: e.params.get(f"SERVO{i}_FUNCTION")) for i in range(1, 9)]
        finally:
            comp.terminate()
            _, err = comp.communicate(timeout=30)
    assert pilot.returncode == 0, pilot.stdout + pilot.stderr + err[-3000:]
    assert "the companion flies" in pilot.stdout
    assert re.search(r"believed error \d+\.\d+ m", pilot.stdout), pilot.stdout
    assert "STATUSTEXT: companion: " in pilot.stdout      # its STATUSTEXT reached the GCS
    assert snap.mode == MANUAL and not snap.armed
    assert functions == [motor_function(m) for m in range(1, 9)]
    assert comp.returncode == 0 and "Traceback" not in err, err[-3000:]
