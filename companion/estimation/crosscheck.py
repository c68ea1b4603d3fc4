"""The position checked against what does not come from the same source.

LOCAL_POSITION_NED is the EKF's output; on a BlueROV2 its x, y come from a DVL and its z from the
pressure sensor. A position that is spoofed slowly, inside the telemetry gates' per-sample limits
(a DVL fix drifting a few cm/s, on an unsigned link or through a broken sensor), moves the
vehicle with nothing to see in any one sample. Two cross-checks that such a drift cannot pass:

- **Depth against the pressure sensor.** SCALED_PRESSURE2 (the Bar30 on a BlueROV2;
  SCALED_PRESSURE where there is no second baro) gives depth = (p - p0) / (rho g). The surface
  pressure p0 is learned from the first samples (their median against the reported z); after
  that the two depths must agree within ``depth_tol`` (the sensor noise, the sample timing at the
  vehicle's vertical speed, and the sensor's lever arm) or it is a finding once it lasts
  ``depth_for``.
- **Displacement against the integral of velocity.** Over ``drift_window`` s of fresh fixes, the
  change of x, y must match the trapezoidal integral of the reported vx, vy within ``drift_tol``
  (a DVL's position random walk and its velocity noise, integrated: a few cm over 20 s). It is
  judged from ``min_span`` s of fixes on (the tolerance is absolute, and a shorter span
  integrates less noise, so waiting for a longer one only lets a spoof go further). A held
  fix (a DVL dropout: the same values again) restarts the window, since nothing is measured then.
  This one is off in the service unless ``estimator.velocity_check`` says so: on ArduSub 4.7 SITL
  the EKF's LOCAL_POSITION_NED moved 0.7-0.8 m per 20 s more than its own velocity while the
  vehicle held still (its position corrections), the size of the spoof the check is for. The
  EKF's outputs are not raw sensors; the check needs the DVL's own messages to be sound.

**The depth the filter flies on** is the pressure sensor's once it is calibrated
(:meth:`depth_for_fix`): each LOCAL_POSITION_NED fix's z is replaced by the latest pressure
depth, carried to the fix's stamp by the fix's own vertical velocity, when that depth is at most
``max_pressure_age`` s (vehicle time) from the fix, and when the sensor is quiet enough to fly
on: the calibration samples' scatter against the EKF's z (their standard deviation) at most
``fuse_noise``. A Bar30 reads to a few mm; ArduSub 4.7 SITL's SCALED_PRESSURE2 at the surface
scatters by about 0.1 m, and there the filter keeps the EKF's smoothed z. The EKF's z is only
checked against it. Fused as it came, a z drifting 5 cm/s against a genuine vz made the filter
explain the difference with a vertical force, and the controller pushed the true vehicle down at
four times the drift: 1 m before the check's 7 s had passed. Without a fresh pressure sample (no
sensor, a dropout, before calibration) the fix's own z is used.

What no check here can catch: a spoofer that forges velocity and position consistently and
leaves depth alone moves the vehicle horizontally unseen. Only signing (or a second, independent
horizontal reference) closes that.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections import deque

__all__ = ["PositionCrossCheck"]

_G = 9.80665

log = logging.getLogger(__name__)


class PositionCrossCheck:
    """Depth against the pressure sensor and displacement against velocity (module docstring)."""

    def __init__(self, *, density: float = 1000.0, depth_tol: float = 0.3, depth_for: float = 1.0,
                 calibration_samples: int = 20, drift_window: float = 20.0, drift_tol: float = 0.3,
                 max_gap: float = 1.0, hold: float = 5.0, velocity_check: bool = True,
                 min_span: float = 2.0, max_pressure_age: float = 0.25,
                 fuse_noise: float = 0.03) -> None:
        self.density = density
        self.depth_tol = depth_tol
        self.depth_for = depth_for
        self.calibration_samples = calibration_samples
        self.drift_window = drift_window
        self.drift_tol = drift_tol
        self.min_span = min_span
        self.max_gap = max_gap
        self.hold = hold
        self.velocity_check = velocity_check
        self.max_pressure_age = max_pressure_age
        self.fuse_noise = fuse_noise
        self._now = 0.0
        self._found_at = -math.inf
        self.finding = ""
        self.findings = 0
        self.reset()

    def reset(self) -> None:
        """A new link (or a reboot): calibrate again."""
        self._z: float | None = None           # the latest reported depth (z down)
        self._calib: list[float] = []
        self._p0: float | None = None          # surface pressure, Pa
        self._depth_bad_since: float | None = None
        self._fixes: deque[tuple[float, float, float, float, float]] = deque()  # t, x, y, vx, vy
        self._integral: deque[tuple[float, float]] = deque()   # running integral of vx, vy
        self._last_xy: tuple[float, float] | None = None
        self.finding = ""
        self.pressure_depth: float | None = None
        self._pressure_t: float | None = None   # vehicle stamp of pressure_depth, s
        self.pressure_noise: float | None = None   # m: the calibration's scatter (module doc)

    @property
    def calibrated(self) -> bool:
        return self._p0 is not None

    # -- depth ---------------------------------------------------------------------------------
    def on_pressure(self, now: float, press_abs_hpa: float, t_vehicle: float | None = None) -> None:
        """A SCALED_PRESSURE(2) sample, ``t_vehicle`` its vehicle stamp in s (None: not usable
        for :meth:`depth_for_fix`, only checked)."""
        self._now = now
        p = float(press_abs_hpa) * 100.0
        if not math.isfinite(p) or self._z is None:
            return
        rho_g = self.density * _G
        if self._p0 is None:
            self._calib.append(p - rho_g * self._z)
            if len(self._calib) >= self.calibration_samples:
                self._p0 = statistics.median(self._calib)
                self.pressure_noise = statistics.pstdev(self._calib) / rho_g
                log.info("depth: the pressure sensor scatters %.3f m against the EKF's z: %s",
                         self.pressure_noise, "the filter flies on it" if self.flies_on_pressure
                         else f"above {self.fuse_noise:g} m, the filter flies on the EKF's z (checked only)")
            return
        self.pressure_depth = (p - self._p0) / rho_g
        self._pressure_t = None if t_vehicle is None else float(t_vehicle)
        err = self._z - self.pressure_depth
        if abs(err) <= self.depth_tol:
            self._depth_bad_since = None
            return
        if self._depth_bad_since is None:
            self._depth_bad_since = now
        if now - self._depth_bad_since >= self.depth_for:
            self._find(f"depth {self._z:.2f} m, but the pressure sensor says {self.pressure_depth:.2f} m "
                       f"(more than {self.depth_tol:g} m apart for {now - self._depth_bad_since:.1f} s)")

    @property
    def flies_on_pressure(self) -> bool:
        """Calibrated, and quiet enough for the filter to fly on (module doc)."""
        return self.pressure_noise is not None and self.pressure_noise <= self.fuse_noise

    def depth_for_fix(self, t_vehicle: float, z: float, vz: float) -> float:
        """The depth to fuse for a fix stamped ``t_vehicle`` (s) reporting ``z`` and ``vz``: the
        pressure depth carried to ``t_vehicle`` at ``vz`` when one is at most
        ``max_pressure_age`` s away, else ``z`` (module doc)."""
        tp, d = self._pressure_t, self.pressure_depth
        if tp is None or d is None or not self.flies_on_pressure \
                or not (math.isfinite(vz) and math.isfinite(t_vehicle)) \
                or abs(t_vehicle - tp) > self.max_pressure_age:
            return float(z)
        return d + float(vz) * (float(t_vehicle) - tp)

    # -- horizontal ----------------------------------------------------------------------------
    def on_position(self, now: float, t_vehicle: float, x: float, y: float, z: float,
                    vx: float, vy: float) -> None:
        """A LOCAL_POSITION_NED sample (already through the telemetry gates), ``t_vehicle`` its
        vehicle time stamp in s."""
        self._now = now
        self._z = float(z)
        if not self.velocity_check:
            return
        xy = (float(x), float(y))
        if xy == self._last_xy:              # a held fix: nothing measured, start again
            self._fixes.clear()
            return
        self._last_xy = xy
        fixes = self._fixes
        if fixes and (t_vehicle <= fixes[-1][0] or t_vehicle - fixes[-1][0] > self.max_gap):
            fixes.clear()
        if not fixes:
            fixes.append((t_vehicle, *xy, float(vx), float(vy)))
            self._integral = deque([(0.0, 0.0)])
            return
        t1, _, _, vx1, vy1 = fixes[-1]
        dt = t_vehicle - t1
        ix, iy = self._integral[-1]
        self._integral.append((ix + 0.5 * (vx1 + vx) * dt, iy + 0.5 * (vy1 + vy) * dt))
        fixes.append((t_vehicle, *xy, float(vx), float(vy)))
        while fixes[-1][0] - fixes[0][0] > self.drift_window:
            fixes.popleft()
            self._integral.popleft()
        if fixes[-1][0] - fixes[0][0] < self.min_span:
            return
        t0, x0, y0, _, _ = fixes[0]
        ix0, iy0 = self._integral[0]
        ix1, iy1 = self._integral[-1]
        dx, dy = xy[0] - x0 - (ix1 - ix0), xy[1] - y0 - (iy1 - iy0)
        off = math.hypot(dx, dy)
        if off > self.drift_tol:
            self._find(f"the position moved {off:.2f} m more than its velocity over the last "
                       f"{fixes[-1][0] - t0:.0f} s (limit {self.drift_tol:g} m)")

    def _find(self, why: str, now: float | None = None) -> None:
        if not self.finding:
            self.findings += 1
        self.finding = f"position disagrees with independent sensors: {why}"
        self._found_at = self._now if now is None else now

    def doubtful(self, now: float) -> bool:
        """A finding made within the last ``hold`` s (each failing check renews it)."""
        if self.finding and now - self._found_at > self.hold:
            self.finding = ""
        return bool(self.finding)
