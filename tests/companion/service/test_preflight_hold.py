"""A preflight refusal under the service holds in PREFLIGHT (companion.service.refusal): the
process stays up, says the one-line fix (journal, STATUSTEXT, the page), and engages once the
parameter is fixed, instead of exiting 2 into systemd's restart loop."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import pytest

from companion.safety.supervisor import Mode
from companion.service.refusal import MIN_RETRY_S, RETRY_S, PreflightHold
from sitl.harness.clients import MavClient, running_emulator, topside
from sitl.harness.lockstep import DEEP_START, flight

FIX = "set RC_OVERRIDE_TIME = 1"


class Texts:
    def __init__(self):
        self.sent = []

    def text(self, severity, text):
        self.sent.append((severity, text))


class Params:
    def __init__(self):
        self.params = {"RC_OVERRIDE_TIME": -1.0, "FRAME_CONFIG": 2.0, "SCR_ENABLE": 1.0}


def test_a_held_refusal_retries_on_an_announcement_or_after_the_retry_period_and_is_said_once():
    hold, gcs, link = PreflightHold(), Texts(), Params()
    assert hold.due(0.0, 0)
    hold.refuse(0.0, f"preflight: {FIX}", 0, link, gcs)
    assert "RC_OVERRIDE_TIME" not in link.params and "SCR_ENABLE" in link.params   # asked afresh
    assert not hold.due(0.5, 1)                      # announced, but not within MIN_RETRY_S
    assert hold.due(MIN_RETRY_S, 1) and not hold.due(MIN_RETRY_S, 0)
    assert hold.due(RETRY_S, 0)
    hold.refuse(RETRY_S, f"preflight: {FIX}", 0, link, gcs)      # the same line: not said again yet
    assert gcs.sent == [(("ERROR"), f"preflight: {FIX}")] and hold.refusals == 2
    hold.passed(gcs)
    assert hold.line == "" and gcs.sent[-1] == ("NOTICE", "preflight passed")
    hold.passed(gcs)
    assert len(gcs.sent) == 2 and hold.due(RETRY_S + 0.1, 0)


@pytest.mark.integration
def test_a_refused_preflight_holds_says_the_fix_and_engages_once_the_parameter_is_fixed():
    with flight(emulator=dict(params={"RC_OVERRIDE_TIME": -1})) as f:
        comp = f.companion
        comp.stay_up_on_refusal = True                 # as rov-companion run builds it
        f.step(int(3.0 / f.period))
        assert comp.supervisor.mode is Mode.PREFLIGHT and FIX in comp.refusal.line
        assert FIX in comp.web.latest().state()["preflight_refused"]
        refusals = comp.refusal.refusals
        f.step(int(3.0 / f.period))                    # nothing changed: not read again yet
        assert comp.refusal.refusals == refusals
        f.emu.set_param("RC_OVERRIDE_TIME", 1)         # announced to every link, as a GCS's PARAM_SET
        f.run_until(lambda r: r.mode is Mode.STANDBY, MIN_RETRY_S + 2.0)
        assert comp.refusal.line == "" and comp.web.latest().state()["preflight_refused"] == ""
        f.engage()


@pytest.mark.integration
def test_rov_companion_run_stays_up_on_a_refusal_and_engages_after_the_fix():
    """The real process: today's exit 2 would have systemd restart it into the same refusal."""
    with running_emulator(params={"FS_PILOT_INPUT": 0, "RC_OVERRIDE_TIME": -1}, x0=DEEP_START) as emu, \
            MavClient(emu.ports[0], source_system=250) as gcs, topside(emu.ports[0]) as qgc:
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        proc = subprocess.Popen([sys.executable, "-m", "companion.service.cli", "run", "--connect", url,
                                 "--engage-now", "--status-period", "0", "--preset", "paper"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        refused, standby, engaged = threading.Event(), threading.Event(), threading.Event()

        def read() -> None:
            for line in proc.stderr:
                lines.append(line)
                if FIX in line and "staying in PREFLIGHT" in line:
                    refused.set()
                if "-> STANDBY" in line:
                    standby.set()
                if "mission started" in line:
                    engaged.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            assert refused.wait(60), "".join(lines)[-2000:]
            first = qgc.wait("STATUSTEXT", lambda m: m.text.startswith("companion: preflight"), timeout=10)
            chunks = [first.text]                    # over 50 characters: chunks of one id (MAVLink 2)
            while FIX not in "".join(chunks):
                chunks.append(qgc.wait("STATUSTEXT", lambda m: m.id == first.id, timeout=5).text)
            assert first.severity == 3 and first.id != 0
            assert proc.poll() is None and not standby.is_set()
            assert gcs.set_param("RC_OVERRIDE_TIME", 1) == 1
            assert standby.wait(RETRY_S + 5), "".join(lines)[-2000:]
            assert gcs.arm().result == 0
            assert engaged.wait(20), "".join(lines)[-2000:]
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            reader.join(timeout=10)
        err = "".join(lines)
        assert proc.returncode == 0, err[-2000:]
        assert "preflight passed after" in err and "Traceback" not in err
