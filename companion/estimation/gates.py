"""Telemetry -> the 12-state ``x = [eta, nu]`` with per-source ages and sanity checks.

Sources (ArduSub MAVLink): ATTITUDE (roll, pitch, yaw and body rates p, q, r) and
LOCAL_POSITION_NED (x, y, z and the earth-frame velocity, NED). The body linear velocity is
``nu_1 = R_zyx(phi, theta, psi)^T v_ned`` (eq. 2 inverted).

Freshness is judged by the vehicle's clock (:class:`companion.estimation.vclock.VehicleClock`, shared by
both sources, which stamp the same ``time_boot_ms``): a source's age is the age of its last
accepted sample's stamp, so a backlog read late is old however recently it was read.

Every sample is checked, in this order, and a failing one is rejected and counted by reason:

1. finite and within physical range (angles, rates <= ``max_rate``, speed <= ``max_speed``);
2. ``time_boot_ms`` not going backwards: a step back is a reboot's candidate when it is larger
   than :data:`REBOOT_STEP_MS` or when the new clock began during the silence since the last
   sample (:data:`REBOOT_SLACK_S`), and a reboot is believed after :data:`REBOOT_CONFIRM`
   consecutive candidates moving forward on the new timeline;
3. the stamp is plausible: the vehicle-time step since the last accepted sample of the source
   (if within ``max_gap``) may exceed the arrival-time step by at most ``step_tolerance``, and
   the stamp may not map more than ``VehicleClock.ahead_tolerance`` into the future on the
   vehicle clock (:data:`RESEED_CONFIRM` such samples in a row that keep pace with their
   arrivals re-base the clock instead, outside ACTIVE: it was seeded from a late sample);
4. physics (innovation gate), from the last accepted sample (``q`` = position or Euler angles,
   ``w`` = its rate: NED velocity, or body rates with Euler rates ``T(phi, theta) w``), over the
   vehicle-time step ``dt``::

       |q_new - q - q_dot dt| <= 0.5 a_max dt^2 + q_floor        ("jump")
       |w_new - w|            <= a_max dt + w_floor             ("rate jump")

   and the rate must agree with the source's own motion: over the last ``consistency_window``
   of accepted samples (at least ``consistency_min``), the trapezoid mean of the reported rate
   and displacement / elapsed vehicle time differ by at most ``velocity_consistency`` m/s
   (``rate_consistency`` rad/s for attitude)   ("inconsistent with its rate").

Re-seeding. The first sample of a source (after a start, :meth:`~TelemetryGates.reset`, a
confirmed reboot or :meth:`~TelemetryGates.reseed`) is taken as it is: the gates start from it.
After that a sample the gates refuse, or one more than ``max_gap`` of vehicle time after the last
accepted one (nothing left to gate against: "lost"), is never taken alone. Outside ACTIVE
(``active`` False; the service sets it while it flies) the source is re-seeded once
:data:`RESEED_CONFIRM` consecutive refused samples spanning at least :data:`RESEED_SPAN` s of
vehicle time are consistent with each other (each passes the gates, rate/motion check included,
from the previous ones): a genuine jump (an EKF reset while the pilot flies) costs about a second
of telemetry, not the link. While ACTIVE nothing is re-seeded: the source goes stale, which
releases control, and forged samples never become the anchor. :meth:`TelemetryGates.reseed`
drops the anchors on request (refused while ACTIVE).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.model import Rzyx, Vehicle, mass_matrix
from companion.estimation.vclock import VehicleClock

__all__ = [
    "REBOOT_CONFIRM",
    "REBOOT_SLACK_S",
    "REBOOT_STEP_MS",
    "RESEED_CONFIRM",
    "RESEED_SPAN",
    "SCENARIO_MAX_CURRENT",
    "TelemetryGates",
    "StateLimits",
]

log = logging.getLogger(__name__)

#: the fastest water velocity of the emulator's conditions (config/scenarios/conditions.yaml):
#: 'random' draws gain * U(0, 1) with gain (0.1, 0.3, 0.4), at most |gain| = 0.51 m/s ('current'
#: is |(0.3, 0.1, 0.1)| = 0.33 m/s, 'waves' peaks at |(0.3, 0.2, 0.1)| = 0.37 m/s)
SCENARIO_MAX_CURRENT = math.sqrt(0.1 ** 2 + 0.3 ** 2 + 0.4 ** 2)

#: consecutive samples on a new, restarted time_boot_ms timeline before it is believed a reboot
REBOOT_CONFIRM = 5
#: a step back of time_boot_ms is a reboot's candidate when it is this large (ms), or when the new
#: timeline began after the old one's last sample arrived (its time_boot_ms at most the silence
#: since, plus this slack in s for that sample's latency): an autopilot that reboots within
#: seconds of its boot
REBOOT_STEP_MS = 10_000
REBOOT_SLACK_S = 1.0
#: consecutive, mutually consistent rejected samples (and their vehicle-time span, s) that
#: re-seed a source outside ACTIVE; the same count re-bases a vehicle clock contradicted by
#: consecutive samples
RESEED_CONFIRM = 5
RESEED_SPAN = 1.0

_GIMBAL = 1.3   # rad: beyond this pitch the Euler angles are ill-conditioned, their gate is skipped


@dataclass(frozen=True)
class StateLimits:
    """Plausibility bounds for telemetry. The defaults are :meth:`from_vehicle` for the shipped
    BlueROV2 Heavy (16 V, SCENARIO_MAX_CURRENT), rounded up. The floors and tolerances are sized
    for noisy telemetry: lockstep sine flights in the emulator's none / current / random / waves
    conditions give no rejection with white noise of 0.01 rad, 0.05 rad/s, 0.07 m and 0.07 m/s
    per sample (about 1 % of position samples refused at 0.1 m, 0.1 m/s). Above 1.3 rad of pitch
    the Euler-angle gate and the attitude rate/motion check are skipped (gimbal lock)."""

    max_rate: float = 6.4           # rad/s, |p|, |q|, |r|
    max_speed: float = 4.1          # m/s, |v_ned|
    max_position: float = 1e4       # m, |x|, |y|, |z| in the local frame
    max_accel: float = 57.0         # m/s^2, earth-frame linear acceleration
    max_alpha: float = 415.0        # rad/s^2, body angular acceleration
    position_floor: float = 0.5     # m always allowed around the prediction (noise, EKF steps)
    velocity_floor: float = 0.5     # m/s
    angle_floor: float = 0.2        # rad
    rate_floor: float = 1.0         # rad/s
    consistency_window: float = 1.0     # s of accepted samples the rate is checked against
    consistency_min: float = 0.5        # s: no check over less
    velocity_consistency: float = 0.5   # m/s: mean reported velocity vs displacement / time
    rate_consistency: float = 0.3       # rad/s: mean Euler rate vs angle change / time
    max_gap: float = 1.0            # s of vehicle time after which a source has no anchor
    step_tolerance: float = 0.5     # s the vehicle-time step may exceed the arrival-time step

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle, wrench_limits: Any, *,
                     max_current: float = SCENARIO_MAX_CURRENT, thrust_margin: float = 1.5,
                     speed_margin: float = 1.1, **overrides: Any) -> StateLimits:
        """Bounds from the vehicle model and its thrusters.

        ``wrench_limits`` is ``Allocator.wrench_limits()`` (6,): per axis the smaller of the most
        negative and most positive pure wrench. ``thrust_margin`` (1.5) covers the larger
        direction (T200 forward / reverse thrust 51.4 / 39.9 N = 1.29 at 16 V) and combined
        commands; ``max_current`` the fastest water velocity (m/s). Per axis i, with
        ``tau_i = thrust_margin * wrench_limits_i``, M = M_RB + M_A (eq. 7), damping d(v) =
        -X_u v - X_uu v^2 (eq. 9):

        - top speed through the water ``s_i``: ``d(s_i) = tau_i``;
        - ``max_speed = speed_margin (max_lin s_i + max_current)``, ``max_rate = speed_margin
          max_ang s_i``;
        - acceleration: thrust plus drag at the largest relative speed (top speed + twice the
          current, a current that reverses) plus restoring, over the mass, plus the rotation of
          the velocity for the earth frame::

              max_accel = max_lin (tau_i + d(s_i + 2 c) + |W - B|) / M_ii + max_rate max_speed
              max_alpha = max_ang (tau_i + d(speedmargin s_i) + B |r_b|) / M_ii

        Added-mass Coriolis couplings are not bounded separately (the margins cover them; the
        lockstep flights in currents and waves check it). ``overrides`` set any other field.
        """
        w = np.abs(np.asarray(wrench_limits, dtype=float)).ravel()
        if w.size != 6 or not np.isfinite(w).all():
            raise ValueError(f"wrench_limits: expected 6 finite values, got {wrench_limits!r}")
        tau = thrust_margin * w
        M = np.diag(mass_matrix(vehicle))
        lin = -np.asarray(vehicle.linear_damping, dtype=float)
        quad = -np.asarray(vehicle.quadratic_damping, dtype=float)

        def drag(i: int, s: float) -> float:
            return float(lin[i] * s + quad[i] * s * s)

        def top(i: int) -> float:
            if quad[i] > 0:
                return float((-lin[i] + math.sqrt(lin[i] ** 2 + 4 * quad[i] * tau[i])) / (2 * quad[i]))
            return float(tau[i] / lin[i]) if lin[i] > 0 else math.inf

        s = [top(i) for i in range(6)]
        if not all(math.isfinite(v) for v in s):
            raise ValueError(f"{vehicle.name}: an axis without damping has no top speed")
        c = float(max_current)
        max_speed = speed_margin * (max(s[:3]) + c)
        max_rate = speed_margin * max(s[3:])
        restoring = abs(vehicle.W - vehicle.B)
        moment = vehicle.B * float(np.linalg.norm(vehicle.r_b))
        accel = max((tau[i] + drag(i, s[i] + 2 * c) + restoring) / M[i] for i in range(3))
        alpha = max((tau[i] + drag(i, speed_margin * s[i]) + moment) / M[i] for i in range(3, 6))
        kw: dict[str, Any] = {"max_speed": float(max_speed), "max_rate": float(max_rate),
                              "max_accel": float(accel + max_rate * max_speed),
                              "max_alpha": float(alpha)}
        kw.update(overrides)
        return cls(**kw)


Vec3 = tuple[float, float, float]


@dataclass(slots=True)
class _Item:
    """One sample along a track. Plain float triples, not arrays: a sample is judged in a few
    dozen scalar operations, which numpy would spend a microsecond each on (50 Hz of each
    source, every tick)."""
    t: float            # vehicle time, s
    q: Vec3             # position or Euler angles (as reported)
    qu: Vec3            # the same, unwrapped along the track
    wq: Vec3            # d q / dt: NED velocity or Euler rates
    w: Vec3             # NED velocity or body rates
    cum: Vec3           # trapezoid integral of wq along the track


_FIX_ROWS = [0, 1, 3, 4, 5]     # LOCAL_POSITION_NED x, y, vx, vy, vz: what a DVL fix gives
#: a fix held with a velocity under this (m/s) does not age (:meth:`TelemetryGates.fix_age`): a
#: vehicle at rest repeats its fix exactly on ideal sensors (a station hold, minutes in STANDBY),
#: and what it implies over telemetry.fix_stale_after (10 s) is under 0.1 m
HELD_AT_REST_M_S = 0.01


def held_fix(prev: Any, z: Any) -> bool:
    """``z`` repeats the DVL fix of ``prev`` (x, y and the velocity bit-identical; only z, the
    pressure sensor, may be new): ArduSub holding the last fix between fixes, or through a
    dropout of the DVL's bottom lock. Six-long sequences (arrays or tuples); NaN repeats nothing."""
    return all(prev[i] == z[i] for i in _FIX_ROWS)


class _Track:
    """Samples along one timeline: the accepted history, or the candidates for a re-seed."""

    def __init__(self, window: float) -> None:
        self.items: deque[_Item] = deque()
        self.window = window

    def __len__(self) -> int:
        return len(self.items)

    @property
    def last(self) -> _Item:
        return self.items[-1]

    @property
    def span(self) -> float:
        return self.items[-1].t - self.items[0].t if self.items else 0.0

    def clear(self) -> None:
        self.items.clear()

    def extend(self, item: _Item) -> None:
        self.items.append(item)

    def prune(self, t: float) -> None:
        """Keep the samples within ``window`` of ``t`` (and always the last one)."""
        while len(self.items) > 1 and t - self.items[0].t > self.window:
            self.items.popleft()


@dataclass
class _Source:
    name: str = ""
    last_time: float = -math.inf      # companion clock (arrival) of the last accepted sample
    last_boot_ms: int = -1
    accepted: int = 0
    rejected: int = 0
    held: int = 0                     # accepted repeats of a held DVL fix (position)
    fix_boot_ms: int = -1             # stamp of the last new DVL fix (position)
    reboot_seen: int = 0              # consecutive samples on a candidate new timeline
    reboot_last: int = -1
    ahead_run: int = 0                # consecutive samples stamped in the future
    ahead_first: tuple[float, float] = (0.0, 0.0)
    reseeds: int = 0
    chain_count: int = 0              # consecutive consistent candidates for a re-seed
    chain_start: float = 0.0          # vehicle time of the first of them
    arrivals: deque = field(default_factory=lambda: deque(maxlen=256))
    track: _Track = field(default_factory=lambda: _Track(1.0))
    chain: _Track = field(default_factory=lambda: _Track(1.0))

    def rate(self, now: float, window: float = 1.0) -> float:
        """Accepted samples per second over the last ``window`` seconds (by arrival)."""
        return sum(1 for t in self.arrivals if now - window < t <= now) / window

    def drop_anchor(self) -> None:
        self.last_boot_ms, self.last_time = -1, -math.inf
        self.track.clear()
        self.chain.clear()
        self.chain_count = 0
        self.reboot_seen, self.reboot_last, self.ahead_run = 0, -1, 0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _euler_rates(phi: float, theta: float, p: float, q: float, r: float) -> Vec3:
    """``T(phi, theta) (p, q, r)``, eq. (5) (:func:`companion.model.Tzyx`), in scalars."""
    sphi, cphi = math.sin(phi), math.cos(phi)
    cth, tth = math.cos(theta), math.tan(theta)
    return (p + sphi * tth * q + cphi * tth * r, cphi * q - sphi * r, sphi / cth * q + cphi / cth * r)


@dataclass
class TelemetryGates:
    """The 12-state from ATTITUDE and LOCAL_POSITION_NED; see the module docstring.

    ``active``: set by the service while it flies the vehicle (ACTIVE): no re-seeding then.
    """

    limits: StateLimits = field(default_factory=StateLimits)
    attitude: np.ndarray = field(default_factory=lambda: np.zeros(6))   # phi theta psi p q r
    position: np.ndarray = field(default_factory=lambda: np.zeros(6))   # x y z vn ve vd
    att: _Source = field(default_factory=lambda: _Source("attitude"))
    pos: _Source = field(default_factory=lambda: _Source("position"))
    clock: VehicleClock = field(default_factory=VehicleClock)
    reasons: dict[str, int] = field(default_factory=dict)
    reboots: int = 0
    active: bool = False
    clock_rebases: int = 0

    # -- checks ----------------------------------------------------------------------------
    def _reject(self, src: _Source, why: str) -> bool:
        src.rejected += 1
        self.reasons[why] = self.reasons.get(why, 0) + 1
        if src.rejected <= 5 or src.rejected % 100 == 0:
            log.warning("telemetry rejected (%s), %d so far", why, src.rejected)
        return False

    def _time_ok(self, src: _Source, now: float, boot_ms: int, name: str) -> bool:
        if src.last_boot_ms >= 0 and boot_ms < src.last_boot_ms:
            # A large step back, or a clock that started during the silence since the last
            # sample, may be a reboot of the autopilot. One forged or stray frame must not reset
            # the checks: believe it only after REBOOT_CONFIRM consecutive samples that move
            # forward on the new timeline.
            if src.last_boot_ms - boot_ms > REBOOT_STEP_MS \
                    or boot_ms / 1000.0 <= now - src.last_time + REBOOT_SLACK_S:
                if src.reboot_last >= 0 and 0 < boot_ms - src.reboot_last < 2000:
                    src.reboot_seen += 1
                else:
                    src.reboot_seen = 1
                src.reboot_last = boot_ms
                if src.reboot_seen >= REBOOT_CONFIRM:
                    log.warning("%s time_boot_ms restarted (%d ms back): autopilot reboot", name,
                                src.last_boot_ms - boot_ms)
                    self.reboots += 1
                    # both sources stamp the same clock: a new timeline and a new offset
                    self.clock.reset()
                    self.att.drop_anchor()
                    self.pos.drop_anchor()
                    return True
                return self._reject(src, f"{name} timestamp went backwards (reboot not confirmed)")
            return self._reject(src, f"{name} timestamp went backwards")
        src.reboot_seen, src.reboot_last = 0, -1
        return True

    def _anchored(self, src: _Source, t: float) -> bool:
        return src.last_boot_ms >= 0 and t - src.last_boot_ms / 1000.0 <= self.limits.max_gap

    def _stamp_ok(self, src: _Source, now: float, t: float) -> bool:
        """Step against arrival (anchored sources), then the vehicle clock: not in the future."""
        name = src.name
        if self._anchored(src, t):
            dv = t - src.last_boot_ms / 1000.0
            da = now - src.last_time
            if dv > da + self.limits.step_tolerance:
                return self._reject(src, f"{name} timestamp ahead of its arrival")
        if not (self.clock.synced and self.clock.implausible(now, t)):
            src.ahead_run = 0
            return True
        # Stamped later than it arrived. Consecutive such samples that keep pace with their
        # arrivals say the clock estimate is wrong (e.g. it was seeded from a backlog): re-base
        # it, outside ACTIVE only.
        a0, v0 = src.ahead_first
        if src.ahead_run == 0 or abs((t - v0) - (now - a0)) > self.limits.step_tolerance:
            src.ahead_run, src.ahead_first = 0, (now, t)
        src.ahead_run += 1
        if src.ahead_run >= RESEED_CONFIRM and not self.active:
            log.warning("%s: %d samples in a row stamped %.2f s after their arrival: vehicle clock "
                        "re-based", name, src.ahead_run, self.clock.ahead(now, t))
            self.clock.reset()
            self.clock_rebases += 1
            src.ahead_run = 0
            return True
        return self._reject(src, f"{name} timestamp in the future")

    def _item(self, src: _Source, t: float, q: Vec3, wq: Vec3, w: Vec3, track: _Track) -> _Item:
        """The sample as the next element of ``track`` (unwrapped angle, rate integral)."""
        if not len(track):
            return _Item(t, q, q, wq, w, (0.0, 0.0, 0.0))
        last = track.last
        lq, lu, lw, lc = last.q, last.qu, last.wq, last.cum
        if src is self.att:
            qu = (lu[0] + _wrap(q[0] - lq[0]), lu[1] + _wrap(q[1] - lq[1]), lu[2] + _wrap(q[2] - lq[2]))
        else:
            qu = (lu[0] + (q[0] - lq[0]), lu[1] + (q[1] - lq[1]), lu[2] + (q[2] - lq[2]))
        h = t - last.t
        cum = (lc[0] + 0.5 * (lw[0] + wq[0]) * h, lc[1] + 0.5 * (lw[1] + wq[1]) * h,
               lc[2] + 0.5 * (lw[2] + wq[2]) * h)
        return _Item(t, q, qu, wq, w, cum)

    def _gate(self, src: _Source, track: _Track, item: _Item) -> str:
        """'' if ``item`` is physically reachable from ``track``'s last sample, else why not."""
        lim, last = self.limits, track.last
        dt = max(item.t - last.t, 0.0)
        attitude = src is self.att
        if attitude:
            acc_q = lim.max_alpha + lim.max_rate ** 2      # Euler angles: T w_dot + T_dot w
            acc_w, floor_q, floor_w, tol = lim.max_alpha, lim.angle_floor, lim.rate_floor, lim.rate_consistency
            euler_ok = abs(last.q[1]) < _GIMBAL and abs(item.q[1]) < _GIMBAL
        else:
            acc_q = acc_w = lim.max_accel
            floor_q, floor_w, tol = lim.position_floor, lim.velocity_floor, lim.velocity_consistency
            euler_ok = True
        name = src.name
        if euler_ok:
            bound = 0.5 * acc_q * dt * dt + floor_q
            if any(abs(a - b - c * dt) > bound for a, b, c in zip(item.qu, last.qu, last.wq)):
                return f"{name} jump"
        bound = acc_w * dt + floor_w
        if any(abs(a - b) > bound for a, b in zip(item.w, last.w)):
            return f"{name} rate jump"
        if euler_ok:
            ref = next((it for it in track.items if item.t - it.t <= lim.consistency_window), last)
            span = item.t - ref.t
            if span >= lim.consistency_min:
                gap = [(c - rc) / span - (u - ru) / span
                       for c, rc, u, ru in zip(item.cum, ref.cum, item.qu, ref.qu)]
                if math.sqrt(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2]) > tol:
                    return f"{name} inconsistent with its rate"
        return ""

    # -- samples ---------------------------------------------------------------------------
    def _feed(self, src: _Source, now: float, boot_ms: int, q: Vec3, wq: Vec3, w: Vec3) -> bool:
        """Steps 2-4 of the module docstring and the re-seed rule; True if accepted."""
        if not self._time_ok(src, now, boot_ms, src.name):
            return False
        t = boot_ms / 1000.0
        if not self._stamp_ok(src, now, t):
            return False
        for tr in (src.track, src.chain):
            tr.window = self.limits.consistency_window
        if self._anchored(src, t) and len(src.track):
            src.track.prune(t)
            item = self._item(src, t, q, wq, w, src.track)
            why = self._gate(src, src.track, item)
        elif src.last_boot_ms < 0 or not len(src.track):
            # nothing to gate against: the first sample, after a reset, a reboot or reseed()
            src.track.clear()
            item, why = self._item(src, t, q, wq, w, src.track), ""
        else:
            item, why = None, f"{src.name} lost (no sample for over {self.limits.max_gap:g} s)"
        if not why:
            assert item is not None
            return self._accept(src, now, boot_ms, item, src.track)
        if self._candidate(src, t, q, wq, w):
            log.warning("%s re-seeded from %d consistent samples over %.1f s (%s before)", src.name,
                        len(src.chain), src.chain.span, why)
            src.reseeds += 1
            chain = src.chain
            src.track, src.chain = chain, _Track(chain.window)
            last = chain.items.pop()
            return self._accept(src, now, boot_ms, last, chain)
        return self._reject(src, why)

    def _candidate(self, src: _Source, t: float, q: Vec3, wq: Vec3, w: Vec3) -> bool:
        """Add a gate-rejected sample to the re-seed chain (restarted when it does not follow from
        the chain's last sample); True when the chain may re-seed the source."""
        ch = src.chain
        item = None
        if len(ch) and 0 <= t - ch.last.t <= self.limits.max_gap:
            ch.prune(t)
            item = self._item(src, t, q, wq, w, ch)
            if self._gate(src, ch, item):
                item = None
        if item is None:
            ch.clear()
            src.chain_count, src.chain_start = 0, t
            item = self._item(src, t, q, wq, w, ch)
        ch.extend(item)
        src.chain_count += 1
        return (not self.active and src.chain_count >= RESEED_CONFIRM
                and t - src.chain_start >= RESEED_SPAN)

    def _accept(self, src: _Source, now: float, boot_ms: int, item: _Item, track: _Track) -> bool:
        track.extend(item)
        src.track = track
        src.chain.clear()
        src.chain_count = 0
        self._fresh(src, now, boot_ms, item.t)
        return True

    def _fresh(self, src: _Source, now: float, boot_ms: int, t: float) -> None:
        """An accepted sample stamped ``boot_ms`` (``t`` s) read at ``now``: the source's age
        and the vehicle clock follow it (a new sample, or a held fix's repeat)."""
        src.last_time, src.last_boot_ms = now, boot_ms
        src.accepted += 1
        src.arrivals.append(now)
        self.clock.observe(now, t)

    def on_attitude(self, now: float, boot_ms: int, roll: float, pitch: float, yaw: float,
                    p: float, q: float, r: float) -> bool:
        """Feed one ATTITUDE message; returns whether it was accepted."""
        roll, pitch, yaw, p, q, r = (float(v) for v in (roll, pitch, yaw, p, q, r))
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw)
                and math.isfinite(p) and math.isfinite(q) and math.isfinite(r)):
            return self._reject(self.att, "attitude not finite")
        top, max_rate = math.pi + 1e-6, self.limits.max_rate
        if abs(roll) > top or abs(pitch) > top or abs(yaw) > top \
                or abs(p) > max_rate or abs(q) > max_rate or abs(r) > max_rate:
            return self._reject(self.att, "attitude out of range")
        rates = (p, q, r)
        euler = _euler_rates(roll, pitch, p, q, r) if abs(pitch) < _GIMBAL else rates
        if not self._feed(self.att, now, int(boot_ms), (roll, pitch, yaw), euler, rates):
            return False
        self.attitude = np.array((roll, pitch, yaw, p, q, r))
        return True

    def on_position(self, now: float, boot_ms: int, x: float, y: float, z: float,
                    vx: float, vy: float, vz: float) -> bool:
        """Feed one LOCAL_POSITION_NED message; returns whether it was accepted."""
        vals = tuple(float(v) for v in (x, y, z, vx, vy, vz))
        if not all(math.isfinite(v) for v in vals):
            return self._reject(self.pos, "position not finite")
        top = self.limits.max_position
        if abs(vals[0]) > top or abs(vals[1]) > top or abs(vals[2]) > top or \
                math.sqrt(vals[3] * vals[3] + vals[4] * vals[4] + vals[5] * vals[5]) > self.limits.max_speed:
            return self._reject(self.pos, "position out of range")
        # a repeat of the held fix only on a clock that moves on: a step back (a reboot's first
        # samples, or a forgery of them) is judged whole, and a confirmed reboot empties the track
        if self.position is not None and len(self.pos.track) and held_fix(self.position, vals) \
                and int(boot_ms) >= self.pos.last_boot_ms and self._anchored(self.pos, int(boot_ms) / 1000.0):
            return self._repeat(self.pos, now, int(boot_ms), vals[2])
        vel = vals[3:]
        if not self._feed(self.pos, now, int(boot_ms), vals[:3], vel, vel):
            return False
        self.pos.fix_boot_ms = int(boot_ms)
        self.position = np.array(vals)
        return True

    def _repeat(self, src: _Source, now: float, boot_ms: int, z: float) -> bool:
        """A held DVL fix (:func:`held_fix`): only its z (the pressure sensor) is new, and only
        z is gated (against the track's last fix, over the time since it) and taken. It does
        not join the track: the next fix is judged against the last one over the time between
        them (a dropout's dead-reckoned distance is motion, not a jump). The fix itself ages
        (:meth:`fix_age`)."""
        if not self._time_ok(src, now, boot_ms, src.name) or not self._stamp_ok(src, now, boot_ms / 1000.0):
            return False
        last = src.track.last
        dt = max(boot_ms / 1000.0 - last.t, 0.0)
        if abs(z - last.q[2] - last.wq[2] * dt) > 0.5 * self.limits.max_accel * dt * dt + self.limits.position_floor:
            return self._reject(src, f"{src.name} jump")
        self._fresh(src, now, boot_ms, boot_ms / 1000.0)
        src.held += 1
        assert self.position is not None
        if float(np.linalg.norm(self.position[3:6])) < HELD_AT_REST_M_S:
            src.fix_boot_ms = boot_ms     # held at rest: nothing to dead-reckon, the fix stays good
        self.position = self.position.copy()
        self.position[2] = z
        return True

    def on_timesync(self, now: float, tc1_ns: int, rtt_s: float) -> bool:
        """A TIMESYNC answer (``tc1`` = the vehicle's time since boot in ns) to a request sent
        ``rtt_s`` before ``now``; see :meth:`VehicleClock.on_timesync`."""
        return self.clock.on_timesync(now, float(tc1_ns) * 1e-9, rtt_s)

    # -- outputs ---------------------------------------------------------------------------
    def _age(self, now: float, src: _Source) -> float:
        if src.last_boot_ms < 0:
            return math.inf
        return max(self.clock.age(now, src.last_boot_ms / 1000.0), 0.0)

    def fix_age(self, now: float) -> float:
        """Seconds by the vehicle clock since the last new DVL fix (x, y and the velocity; held
        repeats bring only depth, and keep it young only at rest: :data:`HELD_AT_REST_M_S`); inf
        before one."""
        if self.pos.fix_boot_ms < 0:
            return math.inf
        return max(self.clock.age(now, self.pos.fix_boot_ms / 1000.0), 0.0)

    def ages(self, now: float) -> tuple[float, float]:
        """(attitude age, position age) in seconds by the vehicle clock: ``now`` minus the
        companion time at which the last accepted sample was measured; inf before one."""
        return self._age(now, self.att), self._age(now, self.pos)

    @property
    def has_position(self) -> bool:
        return self.pos.accepted > 0

    @property
    def rejected(self) -> int:
        return self.att.rejected + self.pos.rejected

    @property
    def reseeds(self) -> int:
        """How many times a source was re-seeded from consistent samples after a jump."""
        return self.att.reseeds + self.pos.reseeds

    def reseed(self) -> bool:
        """Drop both sources' anchors: their next samples are taken as they are (and gated from
        there). Refused (False) while ``active``."""
        if self.active:
            return False
        for src in (self.att, self.pos):
            keep = (src.last_boot_ms, src.last_time)
            src.track.clear()
            src.chain.clear()
            src.last_boot_ms, src.last_time = keep    # ages and time order stay
        log.info("telemetry anchors dropped on request: the next samples re-seed")
        return True

    def state(self) -> np.ndarray:
        """The 12-state [x y z phi theta psi u v w p q r] from the latest accepted samples."""
        phi, theta, psi = self.attitude[:3]
        R = Rzyx(float(phi), float(theta), float(psi))   # numeric: a numpy array
        nu1 = R.T @ self.position[3:6]
        return np.concatenate([self.position[:3], self.attitude[:3], nu1, self.attitude[3:]])

    def reset(self) -> None:
        """Forget everything (after a reconnect the vehicle may have rebooted)."""
        fresh = TelemetryGates(self.limits)
        self.attitude, self.position = fresh.attitude, fresh.position
        self.att, self.pos = fresh.att, fresh.pos
        self.clock.reset()
