"""rov-companion as an operator uses it: CLI errors, restore-vehicle, SIGTERM, no position, Rerun."""

import contextlib
import dataclasses
import signal
import subprocess
import sys
import threading

import pytest

from companion.service.cli import main
from companion.safety.supervisor import Mode
from sitl.emulator.core import load_sitl_config
from sitl.harness.lockstep import DEEP_START, flight
from sitl.harness.clients import MavClient, running_emulator, topside

MOTORS = list(range(33, 41))


def test_bad_connection_string_is_one_line(capsys):
    assert main(["run", "--connect", "localhost:5760"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rov-companion: error: connection 'localhost:5760': must be tcp:HOST:PORT")
    assert "\n" not in err


def test_bad_config_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "companion.yaml"
    cfg.write_text("loop: {rate_hz: 5000}\nlink: {connect: 'tcp:127.0.0.1:5760'}\n")
    assert main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert "loop.rate_hz" in err and "[1, 200]" in err and "\n" not in err


@pytest.mark.integration
def test_restore_vehicle_puts_motor_functions_back(capsys):
    with running_emulator(params=PASSTHROUGH_PARAMS) as emu:
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        assert main(["restore-vehicle", "--connect", url, "--timeout", "10"]) == 0
        assert [int(emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)] == MOTORS
        assert "restored SERVO1_FUNCTION=33" in capsys.readouterr().out
        assert main(["restore-vehicle", "--connect", url, "--timeout", "10"]) == 0
        assert "nothing to restore" in capsys.readouterr().out


def test_restore_vehicle_without_vehicle_fails_cleanly(capsys):
    from sitl.harness.process import free_port

    rc = main(["restore-vehicle", "--connect", f"tcp:127.0.0.1:{free_port()}", "--timeout", "1"])
    assert rc in (1, 2)
    assert "rov-companion: error:" in capsys.readouterr().err


@pytest.mark.integration
def test_sigterm_releases_and_restores():
    """A real rov-companion process, engaged and thrusting, gets SIGTERM: neutral, functions back.

    The pilot arms once the companion is in STANDBY (its log says so). There is no joystick in
    this test, so ArduSub's pilot-input failsafe (FS_PILOT_INPUT) is off: with it on, the idle
    vehicle would refuse to arm or disarm after FS_PILOT_TIMEOUT, as it should.
    """
    with running_emulator(params={"FS_PILOT_INPUT": 0}, x0=DEEP_START) as emu, \
            MavClient(emu.ports[0], source_system=250) as gcs, topside(emu.ports[0]):
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        proc = subprocess.Popen([sys.executable, "-m", "companion.service.cli", "run", "--connect", url,
                                 "--engage-now", "--status-period", "0", "--preset", "paper"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        standby, engaged = threading.Event(), threading.Event()

        def read() -> None:
            for line in proc.stderr:
                lines.append(line)
                if "-> STANDBY" in line:
                    standby.set()
                if "mission started" in line:
                    engaged.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            assert standby.wait(60), "".join(lines)[-2000:]
            assert gcs.arm().result == 0
            assert engaged.wait(20), "".join(lines)[-2000:]
            gcs.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw != 1500, timeout=10)
            assert int(emu.get_param("SERVO1_FUNCTION")) == 59
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            reader.join(timeout=10)
        err = "".join(lines)
        assert proc.returncode == 0, err[-2000:]
        assert [int(emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)] == MOTORS
        assert "stop requested" in err and "SERVO functions restored" in err


@pytest.mark.integration
def test_no_position_source_refuses_engage(caplog):
    cfg = dataclasses.replace(load_sitl_config(), ekf_origin_delay_s=600.0)
    with flight(engage_now=True, emulator=dict(config=cfg, params={"FS_PILOT_INPUT": 0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.step(int(4 / f.period))
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert not f.companion.gates.has_position
        assert "engage still waits for a position source" in caplog.text


@pytest.mark.integration
def test_rerun_recording_written(tmp_path):
    from companion.ui.telemetry import RerunTelemetry

    path = tmp_path / "flight.rrd"
    with flight(engage_now=True) as f:
        f.companion.telemetry = RerunTelemetry.from_spec(["save", str(path)])
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.run_until(lambda r: r.mode is Mode.ACTIVE and r.result is not None, 3.0)
        f.step(20)
        f.companion.telemetry.close()
    assert path.exists() and path.stat().st_size > 10_000


def test_rerun_bad_spec():
    from companion.config import ConfigError
    from companion.ui.telemetry import RerunTelemetry

    with pytest.raises(ConfigError, match="must be 'spawn', 'save FILE.rrd' or 'connect"):
        RerunTelemetry.from_spec(["save"])


# the motors left in passthrough by a crash, on a vehicle without the reboot guard (with it, the
# emulator's boot restores them itself: tests/sitl/emulator/test_reboot_guard.py)
PASSTHROUGH_FUNCTIONS = [58 + s for s in range(1, 9)]
PASSTHROUGH_PARAMS = {f"SERVO{s}_FUNCTION": f for s, f in enumerate(PASSTHROUGH_FUNCTIONS, 1)} | {"SCR_ENABLE": 0}
GUIDED, MANUAL = 4, 19


def _record_function_changes(emu):
    """(name, vehicle mode, armed) at every SERVOn_FUNCTION write the emulator takes."""
    seen = []
    real_set = emu.params.set

    def set_and_record(name, value, **kw):
        if name.endswith("_FUNCTION"):
            seen.append((name, emu.sub.mode, emu.sub.armed))
        return real_set(name, value, **kw)

    emu.params.set = set_and_record
    return seen


@contextlib.contextmanager
def _armed_in_guided_after_a_crash():
    """A vehicle whose companion died engaged: motors in passthrough, armed in GUIDED."""
    with running_emulator(params={**PASSTHROUGH_PARAMS, "FS_PILOT_INPUT": 0}) as emu, \
            MavClient(emu.ports[0], source_system=250) as gcs:
        gcs.wait("HEARTBEAT")
        assert gcs.arm().result == 0
        gcs.set_mode(GUIDED)
        gcs.wait("HEARTBEAT", lambda m: m.custom_mode == GUIDED, timeout=5)
        yield emu


@pytest.mark.integration
def test_restore_vehicle_puts_an_armed_guided_vehicle_in_manual_first(capsys):
    """After a kill -9 the vehicle is armed in GUIDED with the motors in passthrough. GUIDED
    would fly them to its stale target: MANUAL is asked for and confirmed before any restore."""
    with _armed_in_guided_after_a_crash() as emu:
        seen = _record_function_changes(emu)
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        assert main(["restore-vehicle", "--connect", url, "--timeout", "10"]) == 0
        assert [int(emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)] == MOTORS
        assert seen and all(mode == MANUAL for _, mode, _ in seen), seen
        assert emu.sub.armed and emu.sub.mode == MANUAL


@pytest.mark.integration
def test_restore_vehicle_refuses_when_the_vehicle_stays_in_guided(capsys):
    with _armed_in_guided_after_a_crash() as emu:
        real = emu.sub.set_mode
        emu.sub.set_mode = lambda mode, now, reason="GCS": False if mode == MANUAL else real(mode, now, reason)
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        assert main(["restore-vehicle", "--connect", url, "--timeout", "4"]) == 1
        err = capsys.readouterr().err
        assert "armed in GUIDED and did not switch to MANUAL" in err
        assert [int(emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)] == PASSTHROUGH_FUNCTIONS


@pytest.mark.integration
def test_restore_vehicle_disarmed_needs_no_mode_change(capsys):
    with running_emulator(params=PASSTHROUGH_PARAMS) as emu:
        seen = _record_function_changes(emu)
        url = f"tcp:127.0.0.1:{emu.ports[0]}"
        assert main(["restore-vehicle", "--connect", url, "--timeout", "10"]) == 0
        assert seen and all(not armed for _, _, armed in seen)
