"""TakeoverWatch (companion/safety/takeover.py): what reaches the thrusters against what was commanded.

Offline tests run a small simulated vehicle on a fake clock: the companion commands channels
9-16 every control period (a new PWM every tick), each override reaches the vehicle after an
uplink latency, SERVO_OUTPUT_RAW and RC_CHANNELS are sampled at 10 Hz (with jitter) and reach
the companion after a downlink latency, and the companion reads them at its next tick (as the
service does: poll, then command). Faults are injected into the vehicle's channel state.
The last tests feed the monitor from the emulator's real telemetry in lockstep.
"""

from __future__ import annotations

import bisect
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from companion.safety.supervisor import Mode
from companion.safety.causes import Cause
from companion.vehicle.ardusub import GUIDED, MANUAL, motor_function
from companion.safety.takeover import (
    Finding,
    TakeoverWatch,
    manual_control_active,
    stick_input,
)
from sitl.emulator.ardusub import manual_control_to_rc
from sitl.emulator.core import load_sitl_config
from sitl.harness.lockstep import flight
from sitl.emulator.server import (
    mavlink2 as M,  # pymavlink's MAVLink 2 module (sets MAVLINK20 first)
)
from sitl.harness.clients import MavClient, running_emulator
import numpy as np
from sitl.link_faults.proxy import UP, proxied_flight

P = 0.05                     # control period (20 Hz)
T = 0.1                      # SERVO_OUTPUT_RAW / RC_CHANNELS period (10 Hz)
SERVOS = {m: m for m in range(1, 9)}                 # motor m on SERVOm
PASSTHROUGH = {s: 58 + s for s in range(1, 9)}       # SERVOm_FUNCTION = RCIN(8 + m)
MIXER = {s: 32 + s for s in range(1, 9)}             # Motor1..8
CH = range(9, 17)


@dataclass
class Run:
    found: Finding | None = None
    found_at: float | None = None
    verdicts: list[tuple[float, Finding | None]] = field(default_factory=list)
    samples: int = 0
    foreign_samples: int = 0
    first_foreign: float | None = None     # when the first report showing a foreign value was read


def simulate(mon: TakeoverWatch, duration: float, *, seed: int = 0,
             fault: Callable[[float, dict[int, int]], dict[int, int]] | None = None,
             outputs: Callable[[float, dict[int, int]], list[int]] | None = None,
             foreign: tuple[float, float, dict[int, int]] | None = None,
             frozen_after: float | None = None, silent: tuple[float, float] | None = None,
             streams: tuple[str, ...] = ("servo", "rc"), stop_at_finding: bool = False) -> Run:
    """Fly ``duration`` s of simulated time; the monitor is armed at t = 0.5 s.

    ``fault(g, channels)``: the vehicle's RC channels 9-16 at sample time g, altered;
    ``outputs(g, channels)``: servo1..16 from the channels (default: passthrough copy);
    ``foreign = (start, rate_hz, values)``: a second sender as the GCS system id overriding those
    channels from ``start`` at ``rate_hz`` (jittered), interleaved with ours by arrival time;
    ``frozen_after``: our overrides stop arriving from then on; ``silent = (t0, t1)``: no reports.
    """
    rng = random.Random(seed)
    n = round(duration / P)
    ticks = [k * P for k in range(n)]
    cmds: list[dict[int, int]] = []
    v = {ch: 1500 for ch in CH}
    for k in range(n):
        if k * P >= 0.5:          # engaged: a new PWM on every channel every tick
            v = {ch: min(1900, max(1100, v[ch] + rng.choice([-1, 1]) * rng.randint(3, 40)))
                 for ch in CH}
        cmds.append(dict(v))
    # our overrides at the vehicle: (arrival time, channels), arrivals in order (one TCP stream)
    arrivals: list[tuple[float, dict[int, int]]] = []
    last = 0.0
    for t, c in zip(ticks, cmds):
        if frozen_after is not None and t >= frozen_after:
            continue
        last = max(last, t + rng.uniform(0.01, 0.06))
        arrivals.append((last, c))
    if foreign is not None:
        start, rate, values = foreign
        t = start
        while t < duration:
            arrivals.append((t + rng.uniform(0.01, 0.06), dict(values)))
            t += 1.0 / rate * rng.uniform(0.7, 1.3)
    arrivals.sort(key=lambda a: a[0])
    times = [a[0] for a in arrivals]
    states: list[tuple[dict[int, int], bool]] = []      # the vehicle's channels after each arrival
    cur = {c: 1500 for c in CH}
    for _, frame in arrivals:
        cur = {**cur, **frame}                           # the last override of a channel wins
        states.append((cur, foreign is not None and frame is not None and frame == foreign[2]))

    def state(g: float) -> tuple[dict[int, int], bool]:
        """RC channels 9-16 at the vehicle at time g, and whether a foreign frame set them last."""
        i = bisect.bisect_right(times, g) - 1
        return states[i] if i >= 0 else ({c: 1500 for c in CH}, False)

    # report messages: (delivery time, kind, payload, foreign?)
    msgs: list[tuple[float, str, list[int], bool]] = []
    for kind, phase in (("servo", 0.013), ("rc", 0.061)):
        if kind not in streams:
            continue
        g, last_r = phase, 0.0
        while g < duration:
            gj = g + rng.uniform(-0.01, 0.01)
            if silent is None or not (silent[0] <= gj < silent[1]):
                ch, is_f = state(gj)
                if fault is not None:
                    ch = fault(gj, ch)
                if kind == "servo":
                    payload = outputs(gj, ch) if outputs else [ch[8 + s] if s <= 8 else 0
                                                             for s in range(1, 17)]
                else:
                    payload = [1500] * 8 + [ch[c] for c in CH] + [0, 0]
                last_r = max(last_r, gj + rng.uniform(0.01, 0.06))
                msgs.append((last_r, kind, payload, is_f))
            g += T
    msgs.sort(key=lambda m: m[0])

    run = Run()
    mi = 0
    for t, c in zip(ticks, cmds):
        while mi < len(msgs) and msgs[mi][0] <= t:        # the tick polls what has arrived
            _, kind, payload, is_f = msgs[mi]
            if t >= 0.5:
                run.samples += 1
                run.foreign_samples += is_f
                if is_f and run.first_foreign is None:
                    run.first_foreign = t
            (mon.on_servo_output if kind == "servo" else mon.on_rc_channels)(t, payload)
            mi += 1
        if abs(t - 0.5) < 1e-9:
            mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=t)
        verdict = mon.verdict(t)
        run.verdicts.append((t, verdict))
        if verdict is not None and run.found is None:
            run.found, run.found_at = verdict, t
            if stop_at_finding:
                break
        mon.commanded(t, c)
    return run


# -- a clean flight -------------------------------------------------------------------------------
@pytest.mark.integration
def test_clean_ten_minutes_of_changing_commands_give_no_finding():
    mon = TakeoverWatch(telemetry_hz=10.0)
    assert (mon.lag, mon.persist) == pytest.approx((0.25, 0.15))
    run = simulate(mon, 600.0, seed=1)
    assert run.samples > 11000                       # 10 Hz of each message for 10 minutes
    assert run.found is None, run.found


@pytest.mark.integration
def test_the_clean_flight_is_a_real_test_a_lag_too_short_finds_mismatches():
    # the same flight with lag shorter than the round trip: the check is really looking
    run = simulate(TakeoverWatch(telemetry_hz=10.0, lag=0.03), 20.0, seed=1)
    assert run.found is not None and run.found.cause == Cause.NOT_ARRIVING


# -- a second GCS ------------------------------------------------------------------------------------
FOREIGN_FRAME = {**{ch: 1500 + 30 * (ch - 9) for ch in CH}, 10: 2100}


@pytest.mark.integration
@pytest.mark.parametrize("streams", [("servo", "rc"), ("rc",), ("servo",)])
@pytest.mark.parametrize("seed", range(8))
def test_second_gcs_interleaving_is_found_within_lag_plus_persist(streams, seed):
    """A second sender as system 255 overrides 9-16 (2100 us on channel 10) at 20 Hz beside our
    20 Hz: whichever frame arrived last owns the thrusters, about half of the time."""
    mon = TakeoverWatch(telemetry_hz=10.0)
    start = 5.0
    run = simulate(mon, 15.0, seed=seed, foreign=(start, 20.0, FOREIGN_FRAME), streams=streams)
    assert run.found is not None and run.found.cause == Cause.FOREIGN_OVERRIDE, run.found
    assert run.found.channel in CH
    assert "never commanded" in run.found.why and "SYSID_MYGCS" in run.found.who
    # found at the first report that shows a foreign value ...
    assert run.found_at == run.first_foreign
    # ... which, with both reports streamed at 10 Hz (the service's setup), is within lag +
    # persist of the second GCS starting (40 seeds checked); with one stream, within 1 s
    bound = mon.lag + mon.persist if len(streams) == 2 else 1.0
    assert run.found_at - start <= bound + 1e-9, run.found_at - start
    # the incident: the other GCS owned the thrusters part of the time, not all of it
    own = run.foreign_samples / (run.samples * (15.0 - start) / 14.5)
    assert 0.25 < own < 0.75, own


@pytest.mark.integration
def test_no_finding_before_the_second_gcs_starts():
    run = simulate(TakeoverWatch(), 30.0, seed=4, foreign=(20.0, 20.0, FOREIGN_FRAME))
    assert run.found_at is not None and run.found_at >= 20.0


# -- SERVO3_FUNCTION = 0 --------------------------------------------------------------------------
def _servo3_zero(t0):
    def outputs(g, ch):
        out = [ch[8 + s] if s <= 8 else 0 for s in range(1, 17)]
        if g >= t0:
            out[2] = 0                        # SERVO3_FUNCTION = 0: no pulse on motor 3
        return out
    return outputs


@pytest.mark.integration
def test_servo3_function_zero_is_found_from_the_outputs():
    mon = TakeoverWatch()
    run = simulate(mon, 10.0, outputs=_servo3_zero(4.0))
    assert run.found is not None and run.found.cause == Cause.NOT_FOLLOWING, run.found
    assert run.found.channel == 11 and run.found.why.startswith("motor 3 output 0 us while")
    assert 4.0 < run.found_at <= 4.0 + mon.lag + mon.persist + 2 * P


def test_servo3_function_zero_reported_by_param_value_is_found_at_once():
    mon = TakeoverWatch()
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    mon.commanded(0.0, {ch: 1620 for ch in CH})
    assert mon.verdict(0.05) is None
    mon.on_servo_function(0.05, 3, 61)            # the expected value: nothing
    assert mon.verdict(0.05) is None
    mon.on_servo_function(0.1, 3, 0)
    f = mon.verdict(0.1)
    assert f is not None and f.cause == Cause.FUNCTION_CHANGED and f.channel == 11
    assert "SERVO3_FUNCTION is 0, not 61" in f.why


def test_output_at_0_us_then_the_param_value_names_the_changed_function():
    mon = TakeoverWatch()
    mon.on_servo_function(0.0, 3, 33)             # preflight's Motor3: superseded at arm
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    assert mon.verdict(0.0) is None
    for k in range(8):
        t = 0.1 * k
        mon.commanded(t, {ch: 1620 for ch in CH})
        mon.on_servo_output(t + 0.05, [1620, 1620, 0, 1620, 1620, 1620, 1620, 1620])
    f = mon.verdict(0.8)
    assert f is not None and f.cause == Cause.NOT_FOLLOWING and f.channel == 11
    assert f.why.startswith("motor 3 output 0 us while 1620 us commanded for 0.")
    mon.on_servo_function(0.85, 3, 0)             # the PARAM_VALUE of the other GCS's PARAM_SET
    f = mon.verdict(0.85)
    assert f.cause == Cause.FUNCTION_CHANGED            # the better explanation wins
    assert f.why == ("SERVO3_FUNCTION is 0, not 61 (motor 3, 1620 us commanded): changed by "
                     "another GCS while engaged")
    assert [x.cause for x in mon.findings] == [Cause.NOT_FOLLOWING, Cause.FUNCTION_CHANGED]


# -- the pilot's sticks -----------------------------------------------------------------------------
def test_stick_input_helper():
    assert stick_input([1500] * 16) == {}
    assert stick_input([1500, 1500, 1500, 1500, 1520, 1500], deadband=25) == {}
    assert stick_input([1500, 1500, 1380, 1500, 1600, 1500]) == {3: -120, 5: 100}
    assert stick_input([0, 65535, 1500]) == {}           # no pulse / unused: no information
    assert stick_input([1500] * 6 + [1900] * 10) == {}   # only channels 1-6 are sticks


def test_manual_control_active():
    assert not manual_control_active(0, 0, 500, 0, 0)            # neutral: z = 500
    assert not manual_control_active(30, -30, 530, 20, 0)        # inside the dead band
    assert manual_control_active(0, 0, 800, 0, 0)
    assert manual_control_active(-400, 0, 500, 0, 0)
    assert not manual_control_active(32767, 32767, 32767, 32767, 0)   # invalid axes
    assert manual_control_active(0, 0, 500, 0, 1 << 4)           # a button is the pilot too


def test_stick_deflection_is_found_on_the_first_sample():
    mon = TakeoverWatch()
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    ours = {ch: 1550 for ch in CH}
    mon.commanded(0.0, ours)
    # what ArduSub makes of a joystick at rest (default gain 0.5): no stick input (its lights
    # values on 9-11 are a conflict of their own, tested below)
    rest = manual_control_to_rc(0, 0, 500, 0, gain=0.5, throttle_gain=1.0)
    assert stick_input(rest) == {}
    # full forward stick is only +200 us at the default gain
    fwd = manual_control_to_rc(1000, 0, 500, 0, gain=0.5, throttle_gain=1.0)
    assert fwd[4] == 1700
    mon.on_rc_channels(0.05, fwd[:8] + [1550] * 8 + [0, 0])
    f = mon.verdict(0.05)
    assert f is not None and f.cause == Cause.PILOT_STICK_INPUT and f.channel == 5 and f.at == 0.05
    assert "+200 us" in f.why


def test_small_stick_offsets_inside_the_dead_band_are_not_the_pilot():
    mon = TakeoverWatch(deadband=25)
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    for k in range(20):
        t = 0.1 * k
        mon.commanded(t, {ch: 1550 for ch in CH})
        mon.on_rc_channels(t + 0.05, [1500, 1500, 1520, 1480, 1510, 1500, 1500, 1500]
                           + [1550] * 8 + [0, 0])
    assert mon.verdict(2.0) is None


def test_joystick_left_enabled_fights_thrusters_1_to_3():
    mon = TakeoverWatch()
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    rest = manual_control_to_rc(0, 0, 500, 0, gain=0.5, throttle_gain=1.0)   # 9-11 = 1100
    for k in range(10):
        t = 0.1 * k
        mon.commanded(t, {ch: 1600 for ch in CH})
        mon.on_rc_channels(t + 0.05, rest[:11] + [1600] * 5 + [0, 0])
    f = mon.verdict(1.0)
    assert f is not None and f.cause == Cause.FOREIGN_OVERRIDE and f.channel in (9, 10, 11)
    assert "joystick" in f.who


def test_manual_control_frames_when_a_router_forwards_them():
    mon = TakeoverWatch()
    mon.on_manual_control(0.0, 0, 0, 800, 0)           # not armed: nothing
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=0.0)
    assert mon.verdict(0.0) is None
    mon.on_manual_control(0.1, 0, 0, 500, 0, source=255)    # at rest: still sets 9-11
    assert mon.verdict(0.1).cause == Cause.FOREIGN_OVERRIDE
    mon.on_manual_control(0.2, 0, 0, 800, 0, source=255)
    f = mon.verdict(0.2)
    assert f.cause == Cause.PILOT_STICK_INPUT and "system 255" in f.who      # the pilot ranks first


def test_with_the_output_script_the_joystick_channels_are_not_ours_but_the_outputs_are():
    """output.mode script: RC 9-11 carry the joystick's lights and camera values (ArduSub 4.5)
    and a neutral MANUAL_CONTROL is the pilot's joystick on: neither is a finding. The outputs
    are still judged against our commands; the pilot's sticks still are the pilot."""
    mon = TakeoverWatch()
    mon.arm(SERVOS, MIXER, "script", now=0.0)
    rest = manual_control_to_rc(0, 0, 500, 0, gain=0.5, throttle_gain=1.0)     # 11 channels, 9-11 lit
    assert any(v != 1500 for v in rest[8:11])
    for k in range(10):
        t = 0.1 * k
        ours = {ch: 1550 + k for ch in CH}
        mon.commanded(t, ours)
        mon.on_manual_control(t, 0, 0, 500, 0, source=255)
        mon.on_rc_channels(t + 0.02, list(rest) + [0] * 7)
        mon.on_servo_output(t + 0.06, [ours[8 + m] for m in range(1, 9)] + [0] * 8)
    assert mon.verdict(1.0) is None
    mon.on_servo_output(1.05, [1700] + [1559] * 7 + [0] * 8)          # a value we never sent
    assert mon.verdict(1.05).cause == Cause.FOREIGN_OVERRIDE
    mon.arm(SERVOS, MIXER, "script", now=2.0)
    mon.commanded(2.0, {ch: 1600 for ch in CH})
    mon.on_servo_output(2.02, [1600] * 8 + [0] * 8)           # the script holds our command
    mon.on_servo_output(2.05, [1500] * 8 + [0] * 8)           # the script let go: not at once...
    assert mon.verdict(2.05) is None
    mon.on_servo_output(2.25, [1500] * 8 + [0] * 8)           # ...but it persists: not following
    assert mon.verdict(2.25).cause == Cause.NOT_FOLLOWING and "script let go" in mon.verdict(2.25).why
    mon.arm(SERVOS, MIXER, "script", now=3.0)
    mon.on_rc_channels(3.1, manual_control_to_rc(800, 0, 500, 0, gain=0.5, throttle_gain=1.0) + [0] * 7)
    assert mon.verdict(3.1).cause == Cause.PILOT_STICK_INPUT


def test_with_the_output_script_the_engage_modes_own_outputs_before_it_takes_hold_are_not_foreign():
    """Real ArduSub 4.7 SITL: 40 ms after engage a report showed motor 1 at 1486 us, GUIDED's own
    depth hold, while 1460 us was commanded; the script took the outputs 2 ms later. Before the
    script is first seen holding every output at our command, that is ArduSub's output, not a
    foreign one; once it holds, a value we never sent is foreign at the first report."""
    mon = TakeoverWatch()
    assert mon.take_hold == pytest.approx(mon.lag + mon.persist)
    mon.arm(SERVOS, MIXER, "script", now=0.0)
    ours = {ch: 1460 + ch for ch in CH}
    mon.commanded(0.0, ours)
    guided = [1486, 1499, 1500, 1488, 1512, 1503, 1497, 1486] + [0] * 8
    mon.on_servo_output(0.04, guided)
    assert mon.verdict(0.04) is None
    mon.commanded(0.05, ours)
    mon.on_servo_output(0.09, [ours[8 + m] for m in range(1, 9)] + [0] * 8)    # the script holds
    assert mon.verdict(0.09) is None
    mon.commanded(0.10, ours)
    mon.on_servo_output(0.14, guided)                   # the same value, now that the script holds
    assert mon.verdict(0.14).cause == Cause.FOREIGN_OVERRIDE


def test_an_output_script_that_never_takes_hold_is_found_after_take_hold():
    """A script that is not running, or frames that never reach it: the outputs stay ArduSub's.
    Nothing until ``take_hold`` after engage, then "not following", naming the script."""
    mon = TakeoverWatch()
    mon.arm(SERVOS, MIXER, "script", now=1.0)
    guided = [1486] * 8 + [0] * 8
    found = None
    for k in range(12):
        t = 1.0 + 0.05 * k
        mon.commanded(t, {ch: 1460 for ch in CH})
        mon.on_servo_output(t + 0.01, guided)
        if mon.verdict(t + 0.01) is not None and found is None:
            found = t + 0.01
    assert found is not None and found - 1.0 > mon.take_hold
    assert found - 1.0 <= mon.take_hold + 0.05 + 1e-9
    f = mon.verdict(found)
    assert f.cause == Cause.NOT_FOLLOWING and "has not taken the outputs" in f.why and f.channel == 9
    # passthrough judges from the first report: the same value is foreign at once
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=3.0)
    mon.commanded(3.0, {ch: 1460 for ch in CH})
    mon.on_servo_output(3.01, guided)
    assert mon.verdict(3.01).cause == Cause.FOREIGN_OVERRIDE


def test_mixer_mode_pilot_and_foreign_on_channels_1_to_6():
    mon = TakeoverWatch()
    mon.arm(SERVOS, MIXER, "mixer", now=0.0)
    sticks = {1: 1500, 2: 1500, 3: 1500, 4: 1500, 5: 1650, 6: 1500}
    for k in range(5):
        mon.commanded(0.1 * k, sticks)
        mon.on_rc_channels(0.1 * k + 0.05, [1500, 1500, 1500, 1500, 1650, 1500] + [0] * 12)
        mon.on_servo_output(0.1 * k + 0.05, [1400, 1400, 1600, 1600, 1500, 1500, 1500, 1500])
    assert mon.verdict(0.5) is None                 # the mixer's outputs are not compared
    for k in range(5, 10):                          # someone holds forward at neutral
        mon.commanded(0.1 * k, sticks)
        mon.on_rc_channels(0.1 * k + 0.05, [1500] * 6 + [0] * 12)
    f = mon.verdict(1.0)
    assert f is not None and f.cause == Cause.FOREIGN_OVERRIDE and f.channel == 5
    mon.on_rc_channels(1.05, [1500, 1500, 1500, 1300, 1650, 1500] + [0] * 12)
    f = mon.verdict(1.05)
    assert f.cause == Cause.PILOT_STICK_INPUT and f.channel == 4      # a yaw stick not ours: at once


# -- commands not arriving / outputs not reported -------------------------------------------------
@pytest.mark.integration
def test_blackout_outputs_frozen_at_an_old_command_is_found():
    mon = TakeoverWatch()
    run = simulate(mon, 12.0, frozen_after=6.0)
    assert run.found is not None and run.found.cause == Cause.NOT_ARRIVING, run.found
    assert "s ago" in run.found.why
    assert 6.0 < run.found_at <= 6.0 + mon.lag + mon.persist + 2 * P


@pytest.mark.integration
def test_outputs_not_reported_while_commanding_and_it_clears():
    mon = TakeoverWatch()
    run = simulate(mon, 12.0, silent=(6.0, 8.0))
    assert run.found is not None and run.found.cause == Cause.NOT_REPORTED, run.found
    assert 6.0 < run.found_at <= 6.0 + T + mon.lag + mon.persist + 2 * P
    assert all(v is None for t, v in run.verdicts if t > 8.5)     # not latched


def test_nothing_before_arm_and_after_disarm():
    mon = TakeoverWatch()
    mon.commanded(0.0, {ch: 1600 for ch in CH})
    mon.on_rc_channels(0.05, [1500] * 8 + [2100] * 8)
    assert mon.verdict(5.0) is None
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=5.0)
    for k in range(5):
        mon.commanded(5.0 + 0.1 * k, {ch: 1600 for ch in CH})
        mon.on_rc_channels(5.05 + 0.1 * k, [1500] * 8 + [2100] * 8)
    assert mon.verdict(5.5).cause == Cause.FOREIGN_OVERRIDE
    mon.disarm()
    assert mon.verdict(5.5) is None


def test_a_report_measured_before_engage_is_not_judged_even_if_it_arrives_after():
    """On a slow link a SERVO_OUTPUT_RAW measured while ArduSub's mixer still drove the motors
    (1515 us, never ours) can arrive after the engage was confirmed (parameter answers overtake
    streamed telemetry in the emulator; rov-bench latency at 100 ms each way released on it as a
    "foreign override"). Judged by its measurement time it shows nothing; the same report
    measured after arm is a finding at once."""
    mon = TakeoverWatch(latency=0.25)
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=10.0)
    mon.commanded(10.0, {ch: 1256 for ch in CH})
    mixer = [1515] * 8 + [0] * 8
    mon.on_servo_output(10.15, mixer, at=9.93)           # measured 70 ms before arm
    mon.on_rc_channels(10.16, [1500] * 8 + [1515] * 8, at=9.95)
    assert mon.verdict(10.2) is None
    mon.on_servo_output(10.25, mixer, at=10.05)          # measured after: a value never sent
    f = mon.verdict(10.25)
    assert f is not None and f.cause == Cause.FOREIGN_OVERRIDE and f.at == pytest.approx(10.05)


def test_reports_are_judged_at_their_measurement_time_and_a_stamp_cannot_be_in_the_future():
    """A command that reached the vehicle late is not a mismatch in a report measured before it:
    with 150 ms each way, a report measured at 10.5 shows the command in force at the vehicle
    then. A stamp after the arrival is clamped to the arrival (a forged stamp cannot make a
    report judged against commands not yet sent)."""
    mon = TakeoverWatch(telemetry_hz=20.0, latency=0.05, persist=0.01)
    mon.arm(SERVOS, PASSTHROUGH, "passthrough", now=9.0)
    for k in range(30):                                   # a new command each 50 ms tick
        mon.commanded(9.0 + 0.05 * k, {ch: 1300 + 10 * k for ch in CH})
    old = [1300 + 10 * 16] * 8 + [0] * 8                  # the command of t = 9.8
    mon.on_servo_output(10.3, old, at=9.85)               # measured 0.45 s before it arrived
    mon.on_servo_output(10.35, old, at=9.87)
    assert mon.verdict(10.35) is None
    mon.on_servo_output(10.4, old, at=99.0)               # stamped in the future: taken as 10.4
    mon.on_servo_output(10.45, old, at=99.0)
    f = mon.verdict(10.45)
    assert f is not None and f.cause == Cause.NOT_ARRIVING


def test_parameters_are_validated():
    with pytest.raises(ValueError):
        TakeoverWatch(telemetry_hz=0)
    with pytest.raises(ValueError):
        TakeoverWatch(lag=-1)
    with pytest.raises(ValueError):
        TakeoverWatch(take_hold=0)
    with pytest.raises(ValueError):
        TakeoverWatch().arm(SERVOS, PASSTHROUGH, "sideways")


# -- lockstep against the emulator -------------------------------------------------------------------


def _newest(client):
    """The newest message of each type received so far (draining the socket)."""
    got = {}
    while (m := client.conn.recv_match(blocking=False)) is not None:
        got[m.get_type()] = m
    return got


@pytest.mark.integration
@pytest.mark.parametrize("after_override", ["radio", "hold"])
def test_emulator_reports_every_override_in_rc_channels(after_override):
    """As ArduPilot: RC_CHANNELS carries each channel's value including any active override
    (from whoever is SYSID_MYGCS, and MANUAL_CONTROL's channels 1-11); chancount is the
    receiver's, 0 without one; SERVO_OUTPUT_RAW is what the outputs get."""
    import dataclasses

    cfg = load_sitl_config("sitl.yaml")
    cfg = dataclasses.replace(cfg, rc=dataclasses.replace(
        cfg.rc, hold_without_receiver=after_override == "hold"))
    with running_emulator(lockstep=True, config=cfg) as emu, MavClient(emu.ports[0]) as gcs:
        emu.call(lambda e: [e.params.set(f"SERVO{s}_FUNCTION", 58 + s, save=False)
                            for s in range(1, 9)])
        gcs.set_message_interval(M.MAVLINK_MSG_ID_RC_CHANNELS, 10.0)
        gcs.set_message_interval(M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0)
        gcs.override({ch: 1550 for ch in CH})
        gcs.override({10: 2100})
        emu.advance(0.25)
        got = _newest(gcs)
        rc, out = got["RC_CHANNELS"], got["SERVO_OUTPUT_RAW"]
        assert [getattr(rc, f"chan{c}_raw") for c in CH] == [1550, 2100] + [1550] * 6
        assert rc.chancount == (0 if after_override == "hold" else 16)
        assert [getattr(out, f"servo{s}_raw") for s in range(1, 9)] == [1550, 2100] + [1550] * 6
        gcs.manual_control(x=1000)
        emu.advance(0.25)
        rc = _newest(gcs)["RC_CHANNELS"]
        assert rc.chan5_raw == 1700 and rc.chan9_raw == rc.chan10_raw == rc.chan11_raw == 1100


def _wire(f, mon):
    """Feed ``mon`` from the companion's link as the service would (commands as sent, clamped
    like Link.send_motor_pwm; SERVO_OUTPUT_RAW, RC_CHANNELS and SERVOn_FUNCTION as received)."""
    comp = f.companion
    handle, send = comp.session.handle, comp.link.send_motor_pwm

    def on_message(msg, now):
        t = msg.get_type()
        if t == "SERVO_OUTPUT_RAW":
            mon.on_servo_output(now, [getattr(msg, f"servo{i}_raw", 0) or 0 for i in range(1, 17)])
        elif t == "RC_CHANNELS":
            mon.on_rc_channels(now, [getattr(msg, f"chan{i}_raw") for i in range(1, 19)])
        elif t == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.rstrip("\x00")
            if name.startswith("SERVO") and name.endswith("_FUNCTION"):
                mon.on_servo_function(now, int(name[5:-9]), int(msg.param_value))
        handle(msg, now)

    def send_motor_pwm(channels):
        mon.commanded(comp.clock(), {ch: round(min(max(float(v), 1100), 1900))
                                     for ch, v in channels.items()})
        return send(channels)

    comp.session.handle = on_message
    comp.link.send_motor_pwm = send_motor_pwm


def _engage_and_arm(f, mon):
    f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    f.companion.link.set_message_interval(M.MAVLINK_MSG_ID_RC_CHANNELS, 10.0)
    f.gcs.arm()
    f.gcs.set_mode(GUIDED)
    f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
    setup = f.companion.setup
    mon.arm(setup.servo_of_motor, {s: 58 + m for m, s in setup.servo_of_motor.items()},
            "passthrough", now=f.emu.time)


def _fly(f, mon, seconds, each=None):
    first = None
    for _ in range(round(seconds / f.period)):
        if each is not None:
            each()
        f.step()
        v = mon.verdict(f.emu.time)
        if v is not None and first is None:
            first = (f.emu.time, v)
    return first


@pytest.mark.integration
def test_lockstep_second_gcs_on_channel_10_is_found_and_not_without_it():
    with flight() as f:
        mon = TakeoverWatch(telemetry_hz=f.companion.cfg.servo_hz)
        _wire(f, mon)
        _engage_and_arm(f, mon)
        assert _fly(f, mon, 5.0) is None            # 5 s engaged, flying the mission: nothing
        assert mon._last_evidence > f.emu.time - 0.2   # and reports really were arriving
        with MavClient(f.emu.ports[0], source_system=255) as other:
            start = f.emu.time
            first = _fly(f, mon, 3.0, each=lambda: other.override({10: 2100}))
        assert first is not None, "the second GCS was not detected"
        t, finding = first
        assert finding.cause == Cause.FOREIGN_OVERRIDE and finding.channel == 10, finding
        assert "2100 us" in finding.why
        assert t - start <= mon.lag + mon.persist + 0.3


@pytest.mark.integration
def test_lockstep_servo_function_changed_by_another_gcs_is_found():
    with flight() as f:
        mon = TakeoverWatch(telemetry_hz=f.companion.cfg.servo_hz)
        _wire(f, mon)
        _engage_and_arm(f, mon)
        assert _fly(f, mon, 2.0) is None
        f.gcs.mav.param_set_send(1, 1, b"SERVO3_FUNCTION", 0.0, 9)   # someone else, mid-flight
        first = _fly(f, mon, 2.0)
        assert first is not None and first[1].cause == Cause.FUNCTION_CHANGED, first
        assert "SERVO3_FUNCTION is 0, not 61" in first[1].why


# ------------------------------------------------------------------------------------------
# In flight: What reaches the thrusters, checked by the companion in flight (companion.safety.takeover wired into the service): a second GCS, a changed SERVO function, the pilot's stick, commands that never arrive, a slow link. Each is a release naming the cause; a clean flight has none.
# ------------------------------------------------------------------------------------------

MOTORS = [motor_function(m) for m in range(1, 9)]


def _engage(f, seconds=1.0):
    f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
    f.gcs.arm()
    f.gcs.set_mode(GUIDED)
    f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 5.0)
    f.step(int(seconds / f.period))
    assert f.companion.supervisor.mode is Mode.ACTIVE


@pytest.mark.integration
def test_a_clean_flight_has_no_finding():
    with flight(trajectory="sine") as f:
        _engage(f, 20.0)
        assert f.companion.takeover.armed and f.companion.takeover.findings == []
        assert f.companion.supervisor.mode is Mode.ACTIVE


@pytest.mark.integration
def test_a_second_gcs_on_the_thruster_channels_releases():
    with flight() as f:
        _engage(f)
        other = MavClient(f.emu.ports[-1], source_system=255, source_component=190, heartbeat=False)
        try:
            t0 = f.emu.time
            for _ in range(int(1.0 / f.period)):
                other.override({10: 2100, 11: 1900})     # thrusters 2 and 3, 2100 us out of range
                rep = f.step()
                if rep.mode is not Mode.ACTIVE:
                    break
        finally:
            other.close()
        assert f.companion.supervisor.release_cause == "foreign override"
        assert f.emu.time - t0 <= 0.5
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 5.0)
        assert f.servo_functions() == MOTORS


@pytest.mark.integration
def test_a_servo_function_changed_by_another_gcs_releases():
    with flight() as f:
        _engage(f)
        t0 = f.emu.time
        f.topside.mav.param_set_send(1, 1, b"SERVO3_FUNCTION", 0.0, 9)   # someone in QGroundControl
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 1.0)
        assert f.companion.supervisor.release_cause in ("servo function changed", "thrusters not following")
        assert f.emu.time - t0 <= 0.5


@pytest.mark.integration
def test_the_pilot_takes_over_with_the_stick():
    """MANUAL_CONTROL from the topside (255/190) becomes channel 5 = forward: released within one
    control period of the first RC_CHANNELS showing it, back to STANDBY (the pilot's choice), in
    MANUAL, with the motors ArduSub's."""
    with flight(emulator=dict(profile="4.7")) as f:
        _engage(f)
        t0 = f.emu.time
        released_at = None
        for _ in range(int(1.0 / f.period)):
            f.topside.manual_control(x=400)
            rep = f.step()
            if rep.mode is not Mode.ACTIVE:
                released_at = f.emu.time
                break
        assert released_at is not None and released_at - t0 <= 0.15   # RC_CHANNELS at 20 Hz + a tick
        assert f.companion.supervisor.release_cause == "pilot stick input"
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        assert f.servo_functions() == MOTORS and f.emu.snapshot().mode == MANUAL


@pytest.mark.integration
def test_centred_sticks_do_not_release_on_47():
    """ArduSub 4.7 overrides only channels 1-8 from the joystick: a joystick at rest while engaged
    is no finding (on 4.5 it overrides thrusters 1-3 and is one, see test_verify)."""
    with flight(emulator=dict(profile="4.7")) as f:
        _engage(f)
        for _ in range(int(2.0 / f.period)):
            f.topside.manual_control()
            f.step()
        assert f.companion.supervisor.mode is Mode.ACTIVE


@pytest.mark.integration
def test_commands_that_never_arrive_release():
    with proxied_flight() as f:
        _engage(f)
        t0 = f.emu.time
        f.proxy.blackout(3.0, directions=(UP,))          # companion -> vehicle only
        f.run_until(lambda r: r.mode is not Mode.ACTIVE, 2.0)
        assert f.companion.supervisor.release_cause in ("commands not arriving", "thrusters not following")
        assert f.emu.time - t0 <= 1.0


@pytest.mark.integration
def test_a_slow_link_releases_and_refuses_to_engage():
    """The round trip itself is measured through the fault proxy in real time (test_link: 100 ms
    each way reads 0.2 s) and end to end by ``rov-bench faults`` (the delay cells); here the
    service's rule: a median round trip above link.max_rtt releases at once ("link latency")."""
    with flight() as f:
        _engage(f, 2.0)
        rep = f.step()
        assert rep.rtt_ms is not None and rep.rtt_ms <= 2 * f.period * 1e3 + 1   # lockstep: a tick
        link = f.companion.link
        link._rtts.extend([0.5] * 9)                  # as TIMESYNC reports with 225 ms each way
        rep = f.step()
        assert rep.mode is not Mode.ACTIVE and f.companion.supervisor.release_cause == "link latency"
        assert rep.rtt_ms == 500.0
        f.run_until(lambda r: r.mode is Mode.FAILSAFE, 5.0)
        f.gcs.set_mode(0)                             # the pilot clears the failsafe (STABILIZE)
        f.run_until(lambda r: r.mode is Mode.STANDBY, 2.0)
        link._rtts.extend([0.5] * 9)
        f.gcs.set_mode(GUIDED)
        f.step(int(1.5 / f.period))                  # the heartbeat shows GUIDED within 1 s
        assert f.companion.supervisor.mode is Mode.STANDBY
        assert "link round trip 500 ms > link.max_rtt 400 ms" in f.companion.supervisor._refused
