"""What reaches the thrusters, checked against what the companion commanded.

The companion sends RC_CHANNELS_OVERRIDE and trusts nothing about its effect. This module
compares, without any I/O, what it sent with what the vehicle reports:

- SERVO_OUTPUT_RAW (servo1..16_raw): ArduPilot reports what it writes to the outputs
  (``GCS_MAVLINK::send_servo_output_raw``: ``hal.rcout->read``, 65535 reported as 0).
- RC_CHANNELS (chan1..18_raw): ArduPilot reports each channel's ``radio_in``
  (``GCS_MAVLINK::send_rc_channels`` -> ``RC_Channels::get_radio_in``), which
  ``RC_Channel::update`` sets to the override value while an override is active, so the
  report *includes* every override, ours or anyone else's: a second GCS speaking as the
  vehicle's GCS system id, and the pilot's joystick (ArduSub turns MANUAL_CONTROL into overrides
  of channels 1-11, docs/ardusub.md 4.3). ``chancount`` is the receiver's channel count (0 on a
  vehicle without receiver) and is not used.
- PARAM_VALUE of SERVOn_FUNCTION: ArduPilot sends the new value to every link after a PARAM_SET,
  so a change by another GCS is seen.
- MANUAL_CONTROL, when a router forwards it. mavlink-router forwards a message with a target
  system (MANUAL_CONTROL's ``target`` counts as one in the MAVLink generator) only to endpoints
  that have sent from that system id (``Endpoint::accept_msg``): the companion's endpoint has
  only sent as 255, never as the vehicle (1), so it does not get the pilot's MANUAL_CONTROL
  unless the router is told to let it sniff. RC_CHANNELS (no target) reaches every endpoint.
  Joystick *buttons* act inside ArduSub (mode, arming, lights) and are visible only as their
  effect (HEARTBEAT, and channels 9-10 for the lights).

Rules (:class:`TakeoverWatch`): a reported value matches when it is within ``tolerance`` us of a
value commanded on that channel within the last ``lag`` s (or of the command in force at the
start of that window). A mismatch showing one of our own older commands (or no pulse) is a
finding once it is seen in at least two reports spanning ``persist`` s within one episode (an
episode ends after ``forget`` s without a mismatch): a single late report is not one. A value
the companion never sent on that channel (within ``history``) cannot be a late report, since a
passthrough output copies its RC channel exactly, so it is a foreign override at the first report:
a second GCS owning the channel only part of the time (its frames and ours interleave, the last
one wins) shows up in the first report it owns. Pilot stick input and a changed SERVOn_FUNCTION
are findings at the first report too.

With the output script (``output.mode: script``) the outputs are judged as in passthrough, motor m
against the companion's command m, but the RC channels 9-16 are not: its commands are no RC
channels, and on ArduSub 4.5 the joystick's neutral MANUAL_CONTROL legitimately sets 9-11. An
output at neutral that was not commanded is the script letting go (the vehicle left the engage
mode, its heartbeat follows): a finding only once it persists, like a late report. Until the script
is first seen holding every output at our command, the outputs are still ArduSub's own (its engage
mode's controller, e.g. 1486 us holding depth on the real 4.7 SITL, 40 ms after engage): the
script obeys only frames that arrive once the vehicle is armed in the engage mode. So before
that first full match nothing is judged, and no match within ``take_hold`` s of :meth:`arm` is a
finding: the script is not taking the outputs.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from companion.safety.causes import TAKEOVER_CAUSES, Cause
from companion.thrust.mixer import RC_CHANNELS as STICK_NAMES
from companion.vehicle.ardusub import PWM_NEUTRAL

__all__ = [
    "Finding",
    "TakeoverWatch",
    "manual_control_active",
    "stick_input",
]

#: every cause, most important first (the order :meth:`TakeoverWatch.verdict` picks by)
_RANK = {c: i for i, c in enumerate(TAKEOVER_CAUSES)}

_UNUSED = 65535     #: RC_CHANNELS: UINT16_MAX = channel unused
_INT16_MAX = 32767  #: MANUAL_CONTROL: INT16_MAX = axis invalid
_JOYSTICK_CHANNELS = frozenset({9, 10, 11})   # lights 1, lights 2, video switch [4.3]
#: outputs commanded per motor, SERVO_OUTPUT_RAW judged against motor m's "channel" 8 + m: the RC
#: passthrough, and the output script (no RC channel carries its commands)
_PER_MOTOR = ("passthrough", "script")


@dataclass(frozen=True)
class Finding:
    """Something the vehicle reported that contradicts the companion's commands.

    ``cause``: one of :data:`companion.safety.causes.TAKEOVER_CAUSES` (a counter key); ``why``: one line for the log; ``who``:
    the likely source when it can be told; ``channel``: the RC channel concerned (None: not one
    channel); ``at``: the time of the report that made it a finding.
    """

    cause: str
    why: str
    who: str | None = None
    channel: int | None = None
    at: float = 0.0


def stick_input(chans: Sequence[int], deadband: int = 25, neutral: int = PWM_NEUTRAL) -> dict[int, int]:
    """Channels 1-6 (ArduSub's pilot sticks) further than ``deadband`` us from ``neutral``.

    ``chans``: RC_CHANNELS chan1_raw.. (any length). Returns {channel: offset from neutral in us};
    empty when the sticks are centred. 0 (no pulse) and 65535 (unused) are no information.
    """
    out: dict[int, int] = {}
    for ch in range(1, 7):
        if ch > len(chans):
            break
        v = int(chans[ch - 1])
        if v in (0, _UNUSED):
            continue
        if abs(v - neutral) > deadband:
            out[ch] = v - neutral
    return out


def manual_control_active(x: int, y: int, z: int, r: int, buttons: int = 0,
                          deadband: int = 50) -> bool:
    """True when a MANUAL_CONTROL frame shows the pilot doing something.

    x, y, r in -1000..1000 (0 neutral), z in 0..1000 (500 neutral); an axis at INT16_MAX is
    invalid and ignored. Any axis further than ``deadband`` (same units) from neutral, or any
    button pressed, is activity. A frame with everything neutral is not (QGroundControl sends
    them continuously while its joystick is enabled).
    """
    for v, centre in ((x, 0), (y, 0), (z, 500), (r, 0)):
        v = int(v)
        if v == _INT16_MAX:
            continue
        if abs(v - centre) > deadband:
            return True
    return int(buttons) != 0


@dataclass
class _Episode:
    first: float
    last: float
    samples: int
    cause: str
    why: str
    who: str | None


class TakeoverWatch:
    """Checks the vehicle's reports against the overrides sent; pure (no I/O), fed by the service.

    ``telemetry_hz``: the rate SERVO_OUTPUT_RAW / RC_CHANNELS were requested at. ``latency``:
    command to vehicle plus report back plus one control period (s). Defaults: ``lag`` = one
    telemetry period + ``latency``; ``persist`` = 1.5 telemetry periods (two samples at the
    nominal rate do not span it, three do); ``forget`` = 4 telemetry periods; ``history``: how far
    back a reported value is recognised as an old command of ours (longer than RC_OVERRIDE_TIME);
    ``take_hold`` = ``lag`` + ``persist``: with the output script, how long after :meth:`arm` the
    outputs may still be ArduSub's own.
    """

    def __init__(self, *, telemetry_hz: float = 10.0, latency: float = 0.15,
                 lag: float | None = None, persist: float | None = None,
                 forget: float | None = None, tolerance: int = 3, deadband: int = 25,
                 history: float = 5.0, neutral: int = PWM_NEUTRAL,
                 take_hold: float | None = None) -> None:
        if not (telemetry_hz > 0 and math.isfinite(telemetry_hz)):
            raise ValueError(f"telemetry_hz must be > 0, got {telemetry_hz}")
        period = 1.0 / telemetry_hz
        self.lag = float(period + latency if lag is None else lag)
        self.persist = float(1.5 * period if persist is None else persist)
        self.forget = float(4.0 * period if forget is None else forget)
        self.tolerance = int(tolerance)
        self.deadband = int(deadband)
        self.history = float(history)
        self.neutral = int(neutral)
        self.take_hold = float(self.lag + self.persist if take_hold is None else take_hold)
        for name in ("lag", "persist", "forget", "history", "take_hold"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be > 0, got {v}")
        if self.history < self.lag:
            raise ValueError("history must be at least lag")
        self._sent: dict[int, deque[tuple[float, int]]] = {}
        self._last_command = -math.inf
        self._functions: dict[int, int] = {}      # servo -> SERVOn_FUNCTION last reported
        self.armed = False
        self.mode = "passthrough"
        self.servo_of_motor: dict[int, int] = {}
        self.expected: dict[int, int] = {}
        self._armed_at = 0.0
        self._held = True       # the outputs are the companion's to judge (script: once seen held)
        self._last_evidence = -math.inf
        self._episodes: dict[tuple[str, int], _Episode] = {}
        self.findings: list[Finding] = []        # latched, in the order found

    # -- feeding -------------------------------------------------------------------------------
    def commanded(self, now: float, channels: Mapping[int, int]) -> None:
        """Record one RC_CHANNELS_OVERRIDE as sent (channel -> us), armed or not."""
        for ch, v in channels.items():
            q = self._sent.setdefault(int(ch), deque())
            q.append((now, int(v)))
            while q and q[0][0] < now - self.history:
                q.popleft()
        self._last_command = now
        if self.armed and self._last_evidence == -math.inf:
            self._last_evidence = now      # armed before any command: the silence starts here

    def on_servo_function(self, now: float, servo: int, function: int) -> None:
        """A SERVOn_FUNCTION value the vehicle reported (PARAM_VALUE). While armed, a motor
        output whose function is not the expected one is a finding at once."""
        servo, function = int(servo), int(function)
        self._functions[servo] = function
        if not self.armed or servo not in self.expected or function == self.expected[servo]:
            return
        motor = self._motor_of_servo(servo)
        ch = self._channel_of_motor(motor)
        cmd = f", {self._latest(ch)} us commanded" if ch is not None and self._latest(ch) is not None else ""
        self._latch(Finding(Cause.FUNCTION_CHANGED,
                            f"SERVO{servo}_FUNCTION is {function}, not {self.expected[servo]} "
                            f"(motor {motor}{cmd}): changed by another GCS while engaged",
                            who="another GCS (the companion sets no parameter while engaged)",
                            channel=self._channel_of_motor(motor), at=now))

    def _measured(self, now: float, at: float | None) -> float | None:
        """The time a report describes (``at``, the vehicle's stamp on the companion's clock,
        never after its arrival ``now``); None for a report measured before :meth:`arm` (it shows
        the outputs as they were before engage: on a slow link it may arrive after the engage
        was confirmed, e.g. when parameter answers overtake streamed telemetry). A report that
        is judged counts as evidence at its arrival (the "outputs not reported" silence)."""
        t = now if at is None or not math.isfinite(at) else min(float(at), now)
        if t < self._armed_at - 1e-9:
            return None
        self._last_evidence = now
        return t

    def on_servo_output(self, now: float, outputs: Sequence[int], at: float | None = None) -> None:
        """SERVO_OUTPUT_RAW servo1..16_raw as received at ``now``; ``at``: when the vehicle
        measured them (its stamp mapped to the companion's clock; None: unknown, taken as
        ``now``). The outputs are judged against the commands as of ``at``."""
        if not self.armed:
            return
        t = self._measured(now, at)
        if t is None:
            return
        now = t
        if not self._held and not self._taken_hold(now, outputs):
            return
        for motor, servo in self.servo_of_motor.items():
            if servo > len(outputs):
                continue
            v = int(outputs[servo - 1])
            if self.mode in _PER_MOTOR:
                ch = 8 + motor
                res = self._judge_output(now, motor, servo, ch, v)
                self._observe(now, ("ch", ch), res)
            else:   # mixer: ArduSub's mixer makes the value; only "no pulse" is checkable
                res = None
                if v == 0:
                    res = (Cause.NOT_FOLLOWING, (f"motor {motor} output 0 us (no pulse) while armed in "
                                           f"mixer mode{self._function_note(servo)}"), None)
                self._observe(now, ("out", motor), res)

    def on_rc_channels(self, now: float, chans: Sequence[int], at: float | None = None) -> None:
        """RC_CHANNELS chan1..18_raw as received at ``now``; ``at`` as for :meth:`on_servo_output`."""
        if not self.armed:
            return
        t = self._measured(now, at)
        if t is None:
            return
        now = t
        if self.mode in _PER_MOTOR:
            sticks = stick_input(chans, self.deadband, self.neutral)
            if sticks:
                ch, off = next(iter(sticks.items()))
                self._latch(Finding(Cause.PILOT_STICK_INPUT, f"RC channel {ch} ({STICK_NAMES[ch]}) at "
                                    f"{self.neutral + off} us, {off:+d} us from neutral: the pilot "
                                    f"is moving the sticks", who="the pilot's joystick (MANUAL_CONTROL)",
                                    channel=ch, at=now))
            # the script's commands are no RC channels: 9-16 carry the joystick's lights and camera
            channels = [8 + m for m in self.servo_of_motor] if self.mode == "passthrough" else []
        else:
            channels = list(STICK_NAMES)
        for ch in channels:
            if ch > len(chans) or int(chans[ch - 1]) == _UNUSED:
                continue
            res = self._judge_rc(now, ch, int(chans[ch - 1]), chans)
            if res is not None and res[0] == Cause.PILOT_STICK_INPUT:
                self._latch(Finding(Cause.PILOT_STICK_INPUT, res[1], who=res[2], channel=ch, at=now))
                continue
            self._observe(now, ("ch", ch), res)

    def on_manual_control(self, now: float, x: int, y: int, z: int, r: int, buttons: int = 0,
                          source: int | None = None) -> None:
        """A MANUAL_CONTROL frame aimed at the vehicle (when a router forwards it to us).

        Pilot activity is a finding at once; in passthrough any frame is one too (ArduSub sets
        channels 9-11, thrusters 1-3, from every frame)."""
        if not self.armed:
            return
        who = "the pilot's joystick (MANUAL_CONTROL" + (f" from system {source})" if source is not None else ")")
        if manual_control_active(x, y, z, r, buttons):
            self._latch(Finding(Cause.PILOT_STICK_INPUT, f"MANUAL_CONTROL x={x} y={y} z={z} r={r} buttons={buttons:#x}: "
                                f"the pilot is using the joystick", who=who, at=now))
        elif self.mode == "passthrough" and any(8 + m in _JOYSTICK_CHANNELS for m in self.servo_of_motor):
            self._latch(Finding(Cause.FOREIGN_OVERRIDE, "MANUAL_CONTROL arriving while engaged: ArduSub overrides "
                                "channels 9-11 (thrusters 1-3) with lights and video values from every "
                                "frame; disable the joystick", who=who, at=now))

    # -- engage / release ------------------------------------------------------------------------
    def arm(self, servo_of_motor: Mapping[int, int], expected_functions: Mapping[int, int],
            mode: str = "passthrough", now: float | None = None) -> None:
        """Start checking (at engage, once the output is confirmed). ``servo_of_motor``: motor
        1..8 -> servo output; ``expected_functions``: servo -> SERVOn_FUNCTION while engaged
        (RCIN(8 + motor) in passthrough, Motor1..8 with the script and the mixer); ``mode``:
        "passthrough", "script" or "mixer" (``output.mode``). The expected functions count as
        reported (they were just confirmed)."""
        if mode not in _PER_MOTOR + ("mixer",):
            raise ValueError(f"mode must be 'passthrough', 'script' or 'mixer', got {mode!r}")
        self.servo_of_motor = {int(m): int(s) for m, s in servo_of_motor.items()}
        self.expected = {int(s): int(f) for s, f in expected_functions.items()}
        self.mode = mode
        self._functions.update(self.expected)
        self._episodes.clear()
        self.findings.clear()
        self.armed = True
        self._held = mode != "script"
        self._armed_at = self._last_command if now is None else now
        self._last_evidence = self._armed_at

    def disarm(self) -> None:
        """Stop checking (at release): nothing is a finding until the next :meth:`arm`."""
        self.armed = False
        self._episodes.clear()
        self.findings.clear()

    # -- the verdict -------------------------------------------------------------------------------
    def verdict(self, now: float) -> Finding | None:
        """The most important finding so far (latched until :meth:`disarm` / :meth:`arm`), else
        "outputs not reported" while commanding with no SERVO_OUTPUT_RAW / RC_CHANNELS for more
        than ``lag + persist`` (not latched: it goes when reports come back), else None."""
        if not self.armed:
            return None
        if self.findings:
            return min(self.findings, key=lambda f: (_RANK[f.cause], f.at))
        commanding = now - self._last_command <= self.persist
        silent = now - self._last_evidence
        if commanding and silent > self.lag + self.persist:
            return Finding(Cause.NOT_REPORTED, f"no SERVO_OUTPUT_RAW or RC_CHANNELS for {silent:.2f} s while "
                           f"commanding: what reaches the thrusters is unknown", at=now)
        return None

    # -- internals ---------------------------------------------------------------------------------
    def _motor_of_servo(self, servo: int) -> int | None:
        return next((m for m, s in self.servo_of_motor.items() if s == servo), None)

    def _channel_of_motor(self, motor: int | None) -> int | None:
        if motor is None:
            return None
        return 8 + motor if self.mode in _PER_MOTOR else None

    def _latest(self, ch: int) -> int | None:
        q = self._sent.get(ch)
        return q[-1][1] if q else None

    def _recent(self, now: float, ch: int) -> list[int]:
        """Values commanded on ``ch`` within ``lag`` s, plus the one in force at the window start."""
        q = self._sent.get(ch)
        if not q:
            return []
        out: list[int] = []
        for t, v in reversed(q):
            out.append(v)
            if t < now - self.lag:
                break
        return out

    def _older(self, now: float, ch: int, v: int) -> float | None:
        """Age (s) of the most recent command of ours within ``history`` equal to ``v``, if any."""
        for t, sent in reversed(self._sent.get(ch, ())):
            if abs(sent - v) <= self.tolerance:
                return now - t
        return None

    def _matches(self, v: int, values: Sequence[int]) -> bool:
        return any(abs(v - c) <= self.tolerance for c in values)

    def _function_note(self, servo: int) -> str:
        fn, want = self._functions.get(servo), self.expected.get(servo)
        if fn is not None and want is not None and fn != want:
            return f": SERVO{servo}_FUNCTION is {fn}, not {want} (changed by another GCS)"
        return ""

    def _taken_hold(self, now: float, outputs: Sequence[int]) -> bool:
        """Output script, before it is first seen holding: True once every motor output shows a
        recent command of ours (from then on outputs are judged); until then a report shows
        ArduSub's own outputs, a finding only ``take_hold`` s after :meth:`arm`."""
        ch = self._channel_of_motor
        off = [(m, int(outputs[s - 1])) for m, s in self.servo_of_motor.items()
               if s <= len(outputs) and not self._matches(int(outputs[s - 1]), self._recent(now, ch(m)))]
        if not off:
            self._held = True
            return True
        if now - self._armed_at > self.take_hold + 1e-9:
            motor, v = off[0]
            self._latch(Finding(Cause.NOT_FOLLOWING, f"motor {motor} output {v} us while "
                                f"{self._latest(ch(motor))} us commanded, {now - self._armed_at:.2f} s after "
                                f"engage: the output script has not taken the outputs (is it running, "
                                f"and are the companion's frames reaching it?)", channel=ch(motor), at=now))
        return False

    def _judge_output(self, now: float, motor: int, servo: int, ch: int,
                      v: int) -> tuple[str, str, str | None] | None:
        """None when output ``servo`` (motor ``motor``, fed by RC channel ``ch``) matches."""
        if self._matches(v, self._recent(now, ch)):
            return None
        cmd = self._latest(ch)
        head = f"motor {motor} output {v} us while {cmd} us commanded"
        fn, want = self._functions.get(servo), self.expected.get(servo)
        if fn is not None and want is not None and fn != want:
            return (Cause.FUNCTION_CHANGED, f"{head}{{dur}}{self._function_note(servo)}",
                    "another GCS (the companion sets no parameter while engaged)")
        if self.mode == "script" and abs(v - self.neutral) <= self.tolerance:
            # the script lets go at the vehicle, at neutral, the moment the vehicle leaves the engage
            # mode (a pilot's mode change: its heartbeat follows) or its frames stop: not at once
            return (Cause.NOT_FOLLOWING, f"{head}{{dur}}: neutral: the output script let go (the vehicle "
                    f"left the engage mode or disarmed, or the companion's frames stopped reaching it)", None)
        age = self._older(now, ch, v) if v != 0 else None
        if age is not None:
            return Cause.NOT_ARRIVING, self._stale_why(head, age), None
        if v == 0:
            return (Cause.NOT_FOLLOWING, (f"{head}{{dur}}: no pulse (override expired or released, or "
                                    f"SERVO{servo}_FUNCTION changed)"), None)
        return (Cause.FOREIGN_OVERRIDE, f"{head}{{dur}}: {v} us was never commanded by the companion on channel {ch}",
                self._foreign_who({ch}))

    def _judge_rc(self, now: float, ch: int, v: int,
                  chans: Sequence[int]) -> tuple[str, str, str | None] | None:
        if self._matches(v, self._recent(now, ch)):
            return None
        cmd = self._latest(ch)
        what = f"thruster {ch - 8}" if ch >= 9 else STICK_NAMES.get(ch, str(ch))
        head = f"RC channel {ch} ({what}) at {v} us while {cmd} us commanded"
        if v == 0:
            return (Cause.NOT_ARRIVING, f"{head}{{dur}}: no override active (expired or released)", None)
        age = self._older(now, ch, v)
        if age is not None:
            return Cause.NOT_ARRIVING, self._stale_why(head, age), None
        if ch <= 6 and abs(v - self.neutral) > self.deadband:
            return (Cause.PILOT_STICK_INPUT, (f"{head}: {v - self.neutral:+d} us from neutral, not ours: the pilot is "
                            "moving the sticks"), "the pilot's joystick (MANUAL_CONTROL)")
        foreign = {ch}
        if self.mode == "passthrough":
            foreign |= {c for c in range(9, 17) if c <= len(chans) and c - 8 in self.servo_of_motor
                        and int(chans[c - 1]) not in (0, _UNUSED)
                        and not self._matches(int(chans[c - 1]), self._recent(now, c))}
        return (Cause.FOREIGN_OVERRIDE, f"{head}{{dur}}: {v} us was never commanded by the companion",
                self._foreign_who(foreign))

    @staticmethod
    def _stale_why(head: str, age: float) -> str:
        return (f"{head}{{dur}}: it shows our command of {age:.1f} s ago, later overrides are not "
                "reaching the vehicle")

    def _foreign_who(self, channels: set[int]) -> str:
        if 11 in channels and channels <= _JOYSTICK_CHANNELS:   # the video switch gives it away
            return ("probably a joystick left enabled: ArduSub sets channels 9-11 (lights, video "
                    "switch) from every MANUAL_CONTROL")
        return ("another sender as the vehicle's GCS system id (ArduSub takes overrides only from "
                "SYSID_MYGCS), e.g. a second QGroundControl")

    def _observe(self, now: float, key: tuple[str, int], res: tuple[str, str, str | None] | None) -> None:
        ep = self._episodes.get(key)
        if ep is not None and now - ep.last > self.forget:
            del self._episodes[key]
            ep = None
        if res is None:
            return
        cause, why, who = res
        if ep is None:
            ep = self._episodes[key] = _Episode(now, now, 0, cause, why, who)
        ep.last = now
        ep.samples += 1
        if _RANK[cause] <= _RANK[ep.cause]:
            ep.cause, ep.why, ep.who = cause, why, who
        # a value the companion never sent cannot be a late report: found at the first one;
        # an old value of ours (or no pulse) must persist
        if ep.cause == Cause.FOREIGN_OVERRIDE or (ep.samples >= 2 and ep.last - ep.first >= self.persist - 1e-9):
            span = ep.last - ep.first
            self._latch(Finding(ep.cause, ep.why.replace("{dur}", f" for {span:.2f} s" if span > 0 else ""),
                                who=ep.who, channel=key[1] if key[0] == "ch" else None, at=now))

    def _latch(self, finding: Finding) -> None:
        if not any(f.cause == finding.cause and f.channel == finding.channel for f in self.findings):
            self.findings.append(finding)
