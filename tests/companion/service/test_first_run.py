"""First contact: an empty machine, a controller that is not built yet, ArduSub's failsafe disarm."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from companion.service.companion import Companion, disarm_cause
from companion.safety.supervisor import Mode
from sitl.harness.lockstep import flight

REPO = Path(__file__).resolve().parents[3]


@pytest.mark.integration
def test_demo_on_an_empty_home_compiles_before_arming(tmp_path):
    """The README's first command on a fresh machine: no ~/.cache, no ROV_CACHE_DIR. The
    controller is compiled (announced, with its expected time) before the vehicle is armed."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("ROV_CACHE_DIR", "XDG_CACHE_HOME")}
    env["HOME"] = str(home)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "sitl.demo", "--duration", "3", "--no-rerun",
                           "--out", str(out)], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=300)
    text = proc.stderr + proc.stdout
    assert proc.returncode == 0, text[-3000:]
    compile_line = proc.stderr.index("compiling the controller for this vehicle (first run, about")
    armed_line = proc.stdout.index("vehicle armed, engaging")
    assert compile_line >= 0 and armed_line >= 0
    # the fast path's C call (shift, QP data, HPIPM) and its reference function, compiled there
    cache = home / ".cache" / "rov-companion"
    assert list(cache.glob("rti_hpipm_data_direct*.so")) and list(cache.glob("rti_reference*.so"))
    assert "mean position error" in proc.stdout
    # a clean, successful first run: no warning but a loop overrun (the machine's load, which the
    # loop counts and skips; the demo's summary judges the flight)
    assert [ln for ln in text.splitlines() if "WARNING" in ln and "loop overrun" not in ln] == []
    assert "Traceback" not in text
    assert "\r" not in text                    # not a terminal: whole lines, no carriage returns
    assert (out / "demo.json").exists()
    # the second run finds the code in the cache and says nothing of compiling
    again = subprocess.run([sys.executable, "-m", "sitl.demo", "--duration", "1", "--no-rerun",
                            "--out", str(out)], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "compiling" not in again.stderr


class _SlowBuild:
    """Wraps Companion._make_controller so that the build blocks until the test lets it go."""

    def __init__(self, comp: Companion) -> None:
        self.go = threading.Event()
        self.entered = threading.Event()
        make = comp._make_controller

        def slow():
            self.entered.set()
            assert self.go.wait(60)
            return make()

        comp.build._make = slow


@pytest.mark.integration
def test_a_build_after_connecting_never_blocks_the_loop(caplog):
    """Not prepared before the link opened: the build runs beside the loop. Ticks go on
    (heartbeats, telemetry, neutral), engage waits for the build, then engages at once."""
    caplog.set_level(logging.INFO)
    with flight(engage_now=True, prepare=False, emulator=dict(params={"FS_PILOT_INPUT": 0})) as f:
        slow = _SlowBuild(f.companion)
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert slow.entered.wait(10)               # preflight started the build in a thread
        f.gcs.arm()
        sent_before = f.companion.link.sent_heartbeats
        f.step(int(3 / f.period))                  # 3 s of ticks while the build is blocked
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert f.companion.controller is None
        assert f.companion.link.sent_heartbeats >= sent_before + 2
        assert max(r.tick_ms for r in f.reports[-50:]) < 500     # the tick itself never waited
        assert "controller is still being built" in caplog.text
        slow.go.set()
        assert f.companion.build.wait(60)
        f.run_until(lambda r: r.mode is Mode.ACTIVE, 3.0)
        f.run_until(lambda r: r.pwm is not None and (r.pwm != 1500).any(), 3.0)


@pytest.mark.integration
def test_failsafe_disarm_is_reported_as_such(caplog):
    """The vehicle armed with no pilot input: ArduSub's pilot-input failsafe disarms it after
    FS_PILOT_TIMEOUT and says "Lost manual control"; the companion names the cause."""
    with flight(emulator=dict(params={"FS_PILOT_INPUT": 2, "FS_PILOT_TIMEOUT": 60.0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.run_until(lambda r: f.companion.armed, 2.0)
        assert f.companion.disarm_reason is None
        f.gcs.set_param("FS_PILOT_TIMEOUT", 1.0)      # no pilot input for longer than that
        f.run_until(lambda r: not f.companion.armed, 3.0)
        f.step(2)
        want = 'vehicle disarmed by ArduSub: pilot input failsafe ("Lost manual control")'
        assert f.companion.disarm_reason == want
        assert want in caplog.text


@pytest.mark.parametrize("texts, want", [
    ([(9.5, 2, "Lost manual control")], "pilot input failsafe"),
    ([(9.0, 4, "MYGCS: 255, heartbeat lost")], "GCS failsafe"),
    ([(9.9, 2, "Leak Detected")], "leak failsafe"),
    ([(2.0, 2, "Lost manual control")], "vehicle disarmed (by the pilot"),    # too old to explain
    ([(9.9, 6, "Disarming motors")], "vehicle disarmed (by the pilot"),
    ([], "vehicle disarmed (by the pilot"),
])
def test_disarm_cause_from_statustext(texts, want):
    assert want in disarm_cause(texts, now=10.0)


@pytest.mark.integration
def test_prepare_builds_the_thruster_watchs_compiled_fit_before_any_link():
    """The watch is made at preflight, with a link open; its compiled fit is built (compiled on
    a first run) by prepare, before any link, so that preflight only finds it."""
    from companion.service.settings import load_companion_config
    from companion.thrust import health
    cfg = load_companion_config("companion.yaml", connect="tcp:127.0.0.1:9")
    comp = Companion(cfg)
    health._compiled_fits.cache_clear()
    comp.prepare()
    assert comp.link.conn is None                         # nothing was opened
    built = health._compiled_fits.cache_info()
    assert built.currsize == 1 and built.misses == 1
    health.ThrusterHealth(comp.controller.allocator.B, cfg.period)   # what preflight makes
    assert health._compiled_fits.cache_info().hits == built.hits + 1
