"""The companion survives the emulator restarting, in lockstep.

The vehicle (rov-sitl, parameters kept in a file like ArduSub's EEPROM) goes away while the
companion is ACTIVE with the SERVO functions in passthrough and comes back on the same port. The
companion must release (neutral), reconnect, run preflight again (which finds and restores the
passthrough functions that survived the reboot) and must not take control again by itself, even
with the vehicle armed in the engage mode when it reconnects; a fresh engage works.
"""

import socket

import numpy as np
import pytest

from companion.service.companion import Companion
from companion.service.settings import load_companion_config
from companion.safety.supervisor import Mode
from sitl.harness.lockstep import DEEP_START
from sitl.emulator.core import Emulator
from sitl.harness.clients import MavClient, heartbeat_each_second

pytestmark = pytest.mark.integration   # drives the emulator, a subprocess or a simulation

GUIDED, MANUAL = 4, 19
MOTORS = list(range(33, 41))
PASSTHROUGH = list(range(59, 67))
PARAMS = {"FS_PILOT_INPUT": 0,     # no joystick in this test: no pilot-input failsafe
          "SCR_ENABLE": 0}         # no reboot guard (docs/reboot.md): the companion's own repair


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bench:
    """An emulator that can be restarted on the same ports, and a companion on a clock that keeps
    running across restarts (the emulator's simulated time starts again at 0)."""

    def __init__(self, params_file):
        self.ports = [free_port(), free_port()]
        self.params_file = params_file
        self.offset = 0.0
        self.down_time = 0.0
        self.emu: Emulator | None = None
        self.gcs: MavClient | None = None
        self.boot()
        cfg = load_companion_config("companion.yaml", connect=f"tcp:127.0.0.1:{self.ports[0]}")
        self.companion = Companion(cfg, clock=self.now)
        self.companion.prepare()
        self.reports = []
        self.thrusters = []

    def now(self) -> float:
        return self.offset + (self.emu.time if self.emu is not None else self.down_time)

    def boot(self):
        self.offset += self.down_time          # the companion's clock never goes back
        self.down_time = 0.0
        self.emu = Emulator(listen=[f"tcp:127.0.0.1:{p}" for p in self.ports], lockstep=True,
                            params_file=self.params_file, params=PARAMS, x0=DEEP_START)
        self.emu.start()
        self.gcs = MavClient(self.ports[1], source_system=250)
        self.topside = MavClient(self.ports[1], source_system=255, source_component=190)

    def crash(self):
        """The vehicle goes away (its sockets close)."""
        self.gcs.close()
        self.topside.close()
        self.offset += self.emu.time
        self.down_time = 0.0
        self.emu.stop()
        self.emu = None

    def step(self, n=1):
        period = self.companion.cfg.period
        for _ in range(n):
            if self.emu is not None:
                heartbeat_each_second(self.topside, self.emu.time, period)   # QGroundControl
                self.emu.advance(period)
            else:
                self.down_time += period
            rep = self.companion.tick(self.now())
            self.reports.append(rep)
            self.thrusters.append(None if self.emu is None else self.emu.snapshot().thruster_pwm.copy())
        return rep

    def run_until(self, pred, seconds):
        for _ in range(int(round(seconds / self.companion.cfg.period))):
            rep = self.step()
            if pred(rep):
                return rep
        raise AssertionError(f"not reached in {seconds} s (mode {self.companion.supervisor.mode.value})")

    def functions(self):
        return [int(self.emu.get_param(f"SERVO{s}_FUNCTION")) for s in range(1, 9)]

    def close(self):
        self.companion.link.close()
        if self.gcs is not None:
            self.gcs.close()
            self.topside.close()
        if self.emu is not None:
            self.emu.stop()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path / "sub.params")
    try:
        yield b
    finally:
        b.close()


def engage(b):
    b.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    b.gcs.arm()
    b.gcs.set_mode(GUIDED)
    b.run_until(lambda r: r.mode is Mode.ACTIVE and b.companion.output.ready, 3.0)
    b.step(20)
    assert b.functions() == PASSTHROUGH and b.companion.supervisor.mode is Mode.ACTIVE


def test_emulator_restart_reconnect_preflight_no_resume_then_fresh_engage(bench):
    b = bench
    engage(b)
    assert not np.all(b.thrusters[-1] == 1500)
    start = len(b.reports)
    b.crash()
    rep = b.run_until(lambda r: r.mode is Mode.WAIT_LINK, 1.0)
    assert b.companion.supervisor.release_cause == "heartbeat lost"
    assert len(b.reports) - start <= 2                       # the closed socket is seen at once
    b.step(10)                                               # 0.5 s down
    # the vehicle reboots: passthrough functions survived in its parameter file
    b.boot()
    assert b.functions() == PASSTHROUGH
    snap = b.emu.snapshot()
    assert not snap.armed and set(snap.thruster_pwm.tolist()) <= {0.0, 1500.0}
    # the pilot arms and selects the engage mode before the companion is back
    b.gcs.arm()
    b.gcs.set_mode(GUIDED)
    rec_start = len(b.reports)
    b.run_until(lambda r: r.mode is Mode.STANDBY, 6.0)
    assert b.companion.counters.reconnects == 2
    assert b.functions() == MOTORS                           # preflight restored them
    preflights = [t for t in b.companion.supervisor.transitions if t[1] is Mode.PREFLIGHT]
    assert len(preflights) == 2
    b.step(int(3.0 / b.companion.cfg.period))                # armed, fresh telemetry
    assert all(r.mode is not Mode.ACTIVE for r in b.reports[start:])
    assert all(r.pwm is None or np.all(r.pwm == 1500) for r in b.reports[start:])
    assert all(p is None or set(p.tolist()) <= {0.0, 1500.0} for p in b.thrusters[rec_start:])
    # preflight's repair put the vehicle in MANUAL before it gave ArduSub the motors back
    assert b.emu.snapshot().armed and b.emu.snapshot().mode == MANUAL
    # a fresh engage (the pilot leaves and re-selects the engage mode) works
    b.gcs.set_mode(MANUAL)
    b.step(25)
    b.gcs.set_mode(GUIDED)
    b.run_until(lambda r: r.mode is Mode.ACTIVE and b.companion.output.ready, 3.0)
    b.step(20)
    assert b.companion.supervisor.mode is Mode.ACTIVE and b.functions() == PASSTHROUGH
    assert not np.all(b.thrusters[-1] == 1500)


def test_restart_while_standby_does_not_engage_and_vehicle_down_is_bounded(bench):
    b = bench
    b.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    b.crash()
    b.step(int(5.0 / b.companion.cfg.period))                # 5 s with nobody listening
    assert b.companion.supervisor.mode is Mode.WAIT_LINK
    assert not b.companion.link.is_open
    b.boot()
    b.gcs.arm()
    b.gcs.set_mode(GUIDED)
    b.run_until(lambda r: r.mode is Mode.STANDBY, 6.0)
    b.step(40)
    assert b.companion.supervisor.mode is Mode.STANDBY
    assert all(r.pwm is None or np.all(r.pwm == 1500) for r in b.reports)
