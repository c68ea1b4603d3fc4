"""Telemetry -> the 12-state ``x = [eta, nu]`` with per-source ages and sanity checks.

Sources (ArduSub MAVLink): ATTITUDE (roll, pitch, yaw and body rates p, q, r) and
LOCAL_POSITION_NED (x, y, z and the earth-frame velocity, NED). The body linear velocity is
``nu_1 = R_zyx(phi, theta, psi)^T v_ned`` (eq. 2 inverted).

Every sample is checked before it is used: non-finite numbers, values out of physical range,
jumps larger than the vehicle can make between two samples and ``time_boot_ms`` going backwards
are rejected and counted. A source's age is the time since its last *accepted* sample.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.model import Rzyx

__all__ = ["StateLimits", "StateEstimator"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StateLimits:
    """Plausibility bounds for telemetry (a BlueROV2 Heavy cannot exceed these)."""

    max_rate: float = 10.0          # rad/s, body angular rate
    max_speed: float = 5.0          # m/s, linear speed
    max_position: float = 1e4       # m, |x|, |y|, |z| in the local frame
    max_jump_speed: float = 10.0    # m/s or rad/s implied by the change between two samples
    jump_floor: float = 0.5         # m or rad always allowed between samples (noise, wrap)


#: consecutive samples on a new, restarted time_boot_ms timeline before it is believed a reboot
REBOOT_CONFIRM = 5


@dataclass
class _Source:
    last_time: float = -math.inf      # companion clock of the last accepted sample
    last_boot_ms: int = -1
    accepted: int = 0
    rejected: int = 0
    reboot_seen: int = 0              # consecutive samples on a candidate new timeline
    reboot_last: int = -1
    arrivals: deque = field(default_factory=lambda: deque(maxlen=256))

    def rate(self, now: float, window: float = 1.0) -> float:
        """Accepted samples per second over the last ``window`` seconds."""
        return sum(1 for t in self.arrivals if now - window < t <= now) / window


@dataclass
class StateEstimator:
    limits: StateLimits = field(default_factory=StateLimits)
    attitude: np.ndarray = field(default_factory=lambda: np.zeros(6))   # phi theta psi p q r
    position: np.ndarray = field(default_factory=lambda: np.zeros(6))   # x y z vn ve vd
    att: _Source = field(default_factory=_Source)
    pos: _Source = field(default_factory=_Source)
    reasons: dict[str, int] = field(default_factory=dict)
    reboots: int = 0

    def _reject(self, src: _Source, why: str) -> bool:
        src.rejected += 1
        self.reasons[why] = self.reasons.get(why, 0) + 1
        if src.rejected <= 5 or src.rejected % 100 == 0:
            log.warning("telemetry rejected (%s), %d so far", why, src.rejected)
        return False

    def _time_ok(self, src: _Source, boot_ms: int, name: str) -> bool:
        if src.last_boot_ms >= 0 and boot_ms < src.last_boot_ms:
            # A large step back may be a reboot of the autopilot. One forged or stray frame must
            # not reset the checks: believe it only after REBOOT_CONFIRM consecutive samples that
            # move forward on the new timeline.
            if src.last_boot_ms - boot_ms > 10_000:
                if src.reboot_last >= 0 and 0 < boot_ms - src.reboot_last < 2000:
                    src.reboot_seen += 1
                else:
                    src.reboot_seen = 1
                src.reboot_last = boot_ms
                if src.reboot_seen >= REBOOT_CONFIRM:
                    log.warning("%s time_boot_ms restarted (%d ms back): autopilot reboot", name,
                                src.last_boot_ms - boot_ms)
                    self.reboots += 1
                    src.last_boot_ms, src.last_time = -1, -math.inf
                    src.reboot_seen, src.reboot_last = 0, -1
                    return True
                return self._reject(src, f"{name} timestamp went backwards (reboot not confirmed)")
            return self._reject(src, f"{name} timestamp went backwards")
        src.reboot_seen, src.reboot_last = 0, -1
        return True

    def _jump_ok(self, src: _Source, old: np.ndarray, new: np.ndarray, boot_ms: int,
                 name: str) -> bool:
        if src.last_boot_ms < 0:
            return True
        dt = max((boot_ms - src.last_boot_ms) / 1000.0, 0.0)
        allowed = self.limits.jump_floor + self.limits.max_jump_speed * dt
        diff = np.abs(new - old)
        if name == "attitude":
            diff = np.minimum(diff, 2 * math.pi - diff)  # yaw wraps at +-pi
        if np.any(diff > allowed):
            return self._reject(src, f"{name} jump")
        return True

    def on_attitude(self, now: float, boot_ms: int, roll: float, pitch: float, yaw: float,
                    p: float, q: float, r: float) -> bool:
        """Feed one ATTITUDE message; returns whether it was accepted."""
        vals = np.array([roll, pitch, yaw, p, q, r], dtype=float)
        if not np.all(np.isfinite(vals)):
            return self._reject(self.att, "attitude not finite")
        if np.any(np.abs(vals[:3]) > math.pi + 1e-6) or np.any(np.abs(vals[3:]) > self.limits.max_rate):
            return self._reject(self.att, "attitude out of range")
        if not self._time_ok(self.att, boot_ms, "attitude"):
            return False
        if not self._jump_ok(self.att, self.attitude[:3], vals[:3], boot_ms, "attitude"):
            return False
        self.attitude = vals
        self.att.last_time, self.att.last_boot_ms = now, boot_ms
        self.att.accepted += 1
        self.att.arrivals.append(now)
        return True

    def on_position(self, now: float, boot_ms: int, x: float, y: float, z: float,
                    vx: float, vy: float, vz: float) -> bool:
        """Feed one LOCAL_POSITION_NED message; returns whether it was accepted."""
        vals = np.array([x, y, z, vx, vy, vz], dtype=float)
        if not np.all(np.isfinite(vals)):
            return self._reject(self.pos, "position not finite")
        if np.any(np.abs(vals[:3]) > self.limits.max_position) or \
                np.linalg.norm(vals[3:]) > self.limits.max_speed:
            return self._reject(self.pos, "position out of range")
        if not self._time_ok(self.pos, boot_ms, "position"):
            return False
        if not self._jump_ok(self.pos, self.position[:3], vals[:3], boot_ms, "position"):
            return False
        self.position = vals
        self.pos.last_time, self.pos.last_boot_ms = now, boot_ms
        self.pos.accepted += 1
        self.pos.arrivals.append(now)
        return True

    def ages(self, now: float) -> tuple[float, float]:
        """(attitude age, position age) in seconds; inf before the first accepted sample."""
        return now - self.att.last_time, now - self.pos.last_time

    @property
    def has_position(self) -> bool:
        return self.pos.accepted > 0

    @property
    def rejected(self) -> int:
        return self.att.rejected + self.pos.rejected

    def state(self) -> np.ndarray:
        """The 12-state [x y z phi theta psi u v w p q r] from the latest accepted samples."""
        phi, theta, psi = self.attitude[:3]
        R = Rzyx(float(phi), float(theta), float(psi))   # numeric: a numpy array
        nu1 = R.T @ self.position[3:6]
        return np.concatenate([self.position[:3], self.attitude[:3], nu1, self.attitude[3:]])

    def reset(self) -> None:
        """Forget everything (after a reconnect the vehicle may have rebooted)."""
        fresh = StateEstimator(self.limits)
        self.attitude, self.position = fresh.attitude, fresh.position
        self.att, self.pos = fresh.att, fresh.pos
