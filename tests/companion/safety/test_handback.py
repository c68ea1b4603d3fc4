"""The motors go back to ArduSub only disarmed or in MANUAL, confirmed by the vehicle's heartbeat
(release, preflight's repair after a crash; restore-vehicle is in test_companion_cli)."""

import pytest

import numpy as np

from companion.safety.handback import handback_safe
from companion.safety.supervisor import Mode
from sitl.harness.lockstep import flight

GUIDED, MANUAL, STABILIZE = 4, 19, 0
MOTORS = list(range(33, 41))
PASSTHROUGH = list(range(59, 67))


def _refuse_manual(emu):
    real = emu.sub.set_mode

    def set_mode(mode, now, reason="GCS"):
        return False if mode == MANUAL else real(mode, now, reason)

    emu.sub.set_mode = set_mode
    return real


def test_handback_safe():
    assert handback_safe(False, GUIDED, MANUAL)
    assert handback_safe(True, MANUAL, MANUAL)
    assert not handback_safe(True, GUIDED, MANUAL)
    assert not handback_safe(None, None, MANUAL)


@pytest.mark.integration
def test_release_waits_for_manual_however_long_it_takes():
    """A fault while engaged: the vehicle is armed in GUIDED. If ArduSub does not take MANUAL,
    the thrusters stay at neutral and the SERVO functions stay in passthrough (no 2 s give-up);
    once MANUAL is confirmed the restore goes ahead."""
    with flight(emulator=dict(params={"FS_PILOT_INPUT": 0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        f.step(10)
        real = _refuse_manual(f.emu)
        f.companion._controller_ok = False          # a fault: release to FAILSAFE
        f.step(int(5.0 / f.period))
        assert f.companion.supervisor.mode is Mode.RELEASING
        assert f.servo_functions() == PASSTHROUGH
        assert f.emu.snapshot().mode == GUIDED
        assert all(p is None or np.all(p == 1500) for p in f.thruster_pwm[-90:])
        assert f.companion.safe_mode.requests >= 5
        f.emu.sub.set_mode = real                  # ArduSub takes MANUAL now
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 3.0)
        assert f.emu.snapshot().mode == MANUAL and f.servo_functions() == MOTORS


@pytest.mark.integration
def test_preflight_repair_after_a_crash_asks_for_manual_first():
    """The companion died engaged: armed in GUIDED, motors in passthrough. The next companion's
    preflight puts the vehicle in MANUAL before it restores the motors."""
    params = {f"SERVO{s}_FUNCTION": 58 + s for s in range(1, 9)} | {"FS_PILOT_INPUT": 0, "SCR_ENABLE": 0}
    with flight(emulator=dict(params=params)) as f:
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.emu.advance(0.5)
        assert f.emu.snapshot().armed and f.emu.snapshot().mode == GUIDED
        real = _refuse_manual(f.emu)
        f.step(int(3.0 / f.period))
        assert f.companion.supervisor.mode is Mode.PREFLIGHT
        assert f.servo_functions() == PASSTHROUGH              # not given to GUIDED
        f.emu.sub.set_mode = real
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert f.emu.snapshot().mode == MANUAL and f.servo_functions() == MOTORS


@pytest.mark.integration
def test_a_mission_that_leaves_the_water_is_refused_before_engage(caplog):
    """The relative sine climbs 10 m: engaged 1 m deep it would command the vehicle out of the
    water. The pilot's GUIDED is refused with one line saying what to change; nothing thrusts."""
    x0 = np.zeros(12)
    x0[2] = 1.0
    with flight(emulator=dict(x0=x0, params={"FS_PILOT_INPUT": 0})) as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.step(5)
        f.gcs.set_mode(GUIDED)
        f.step(int(2.0 / f.period))
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert f.servo_functions() == MOTORS
        refused = [r.getMessage() for r in caplog.records if "engage refused" in r.getMessage()]
        assert len(refused) == 1 and "sine climbs 10.0 m from 1.0 m" in refused[0], refused
        assert "start deeper than" in refused[0]


@pytest.mark.integration
def test_a_refusal_while_left_in_passthrough_never_ends_the_service(caplog):
    """A preflight refusal (here FRAME_CONFIG = 1, as a forged answer would say) while the SERVO
    functions are still in passthrough: the companion must not exit with them set; it keeps
    reading, and once the answers are right it restores them."""
    params = {f"SERVO{s}_FUNCTION": 58 + s for s in range(1, 9)} | {"SCR_ENABLE": 0}   # no reboot guard
    params["FRAME_CONFIG"] = 1
    with flight(emulator=dict(params=params)) as f:
        for _ in range(int(3.0 / f.period)):
            rep = f.step()                 # a PreflightError here would end rov-companion run
            assert rep.mode in (Mode.WAIT_LINK, Mode.PREFLIGHT)
        assert "not exiting, reading the parameters again" in caplog.text
        assert f.servo_functions() == PASSTHROUGH
        f.gcs.set_param("FRAME_CONFIG", 2)
        f.run_until(lambda r: r.mode is Mode.STANDBY, 10.0)
        assert f.servo_functions() == MOTORS         # disarmed: safe to hand back



@pytest.mark.integration
@pytest.mark.parametrize("reselect_after_ticks", [1, 2, 3, 4, 5, 6])
def test_a_guided_reselected_during_the_release_never_gets_the_motors(reselect_after_ticks):
    """Issue 23.3: the pilot selects ALT_HOLD, then GUIDED again within 200 ms. The companion
    releases (a pilot mode change); GUIDED, selected at any moment of that release, must not fly
    the motors: judged at the vehicle, ticks armed in GUIDED with the outputs back on Motor1..8 and
    a thruster off neutral. Before: 16 or more ticks (0.8 s), until the companion re-engaged by
    itself. Now the mode is known within a tick (HEARTBEAT at the loop rate while releasing), the
    restore waits for a safe mode, and a heartbeat after the restore confirms it again: a GUIDED
    selected at the very tick the restore lands has the motors for one round trip at most (the
    companion's MANUAL request on its way), which no companion can shorten. Nor does the companion
    engage again by itself."""
    ALT_HOLD = 2
    with flight(emulator=dict(params={"FS_PILOT_INPUT": 0})) as f:
        f.engage()
        engaged = sum(1 for t in f.companion.supervisor.transitions if t[1] is Mode.ACTIVE)
        seen = []

        def run(ticks):
            for _ in range(ticks):
                f.step()
                snap = f.emu.snapshot()
                seen.append((snap.armed and snap.mode == GUIDED and f.servo_functions() == MOTORS,
                             bool(np.any(snap.thruster_pwm != 1500))))

        f.gcs.set_mode(ALT_HOLD)
        run(reselect_after_ticks)
        assert f.companion.supervisor.mode is Mode.RELEASING    # re-selected while it runs
        f.gcs.set_mode(GUIDED)
        run(int(4.0 / f.period))
        flown = [i for i, (guided_has_motors, thrust) in enumerate(seen) if guided_has_motors and thrust]
        assert len(flown) <= 1, f"ArduSub's GUIDED had the motors at ticks {flown[:5]} of {len(seen)}"
        sup = f.companion.supervisor
        assert sum(1 for t in sup.transitions if t[1] is Mode.ACTIVE) == engaged, sup.transitions[-4:]
