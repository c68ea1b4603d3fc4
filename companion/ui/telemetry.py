"""Live telemetry in Rerun: pose and path in 3-D, reference, error, wrench, PWM, sigma_hat, solve time.

Uses its own ``rerun.RecordingStream`` (no global recording). ``--rerun spawn`` opens a viewer,
``--rerun save FILE.rrd`` writes a recording, ``--rerun connect URL`` streams to a running viewer.
The blueprint puts the 3-D scene on the left and the time series on the right.

What a user of the recording gets:

- Timeline ``flight_time`` (a duration): seconds since the first logged tick, which is t = 0
  (the companion's clock is ``time.monotonic()``, i.e. machine uptime, useless to a reader).
  Timeline ``vehicle_time``: ArduSub's own ``time_boot_ms`` of the latest accepted ATTITUDE, on
  ticks where there is one.
- ``world`` is declared earth NED (x north, y east, z down: Rerun's ``FRD``, right-handed, z down)
  so the 3-D view is upright with depth going down; ``world/vehicle`` is the body frame, FRD,
  drawn with its axes.
- Every series is named (``NMPC X`` ... ``NMPC N`` and ``L1 X`` ... for the wrench components
  X Y Z K M N, ``motor 1`` ... ``motor 8``, ``sigma_hat X`` ..., ``position error``, ``solve time``),
  logged once as static ``SeriesLines`` (:data:`SERIES_NAMES`). The solve time is logged on the
  ticks that ran the NMPC only; the mode (``status/mode``) when it changes.
- The path and the reference path are logged incrementally: one two-point segment per
  decimated sample (every ``path_every`` ticks), on the flight time; the 3-D view's visible time
  range (everything up to the time cursor) draws them as one line. The recording therefore grows
  linearly with flight time, and scrubbing the time line replays the path as it was flown.
- ``--rerun save`` batches ``SAVE_FLUSH_S`` of data per chunk (Rerun's default 200 ms makes many
  small chunks whose schemas dominated the file).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

__all__ = ["RerunTelemetry", "quaternion_zyx", "TIMELINE", "VEHICLE_TIMELINE", "SERIES_NAMES"]

log = logging.getLogger(__name__)

#: the recording's main timeline: seconds since the first tick (a duration)
TIMELINE = "flight_time"
#: the vehicle's own clock (ArduSub time_boot_ms of the latest attitude), when known
VEHICLE_TIMELINE = "vehicle_time"

#: seconds of data batched into one chunk of a saved recording (lost if the process dies)
SAVE_FLUSH_S = 2.0

_WRENCH = ("X", "Y", "Z", "K", "M", "N")

#: entity -> names of its scalar series, in the order of the logged vector
SERIES_NAMES: dict[str, list[str]] = {
    "error/position": ["position error"],
    "wrench/nmpc": [f"NMPC {c}" for c in _WRENCH],
    "wrench/l1": [f"L1 {c}" for c in _WRENCH],
    "pwm/motors": [f"motor {i}" for i in range(1, 9)],
    "l1/sigma_hat": [f"sigma_hat {c}" for c in _WRENCH],
    "solver/solve_ms": ["solve time"],
    "link/latency_ms": ["round trip", "telemetry age"],
}

_BODY_HALF_SIZES = [[0.23, 0.17, 0.13]]     # BlueROV2 Heavy, m (body FRD)
_PATH_COLOR = [80, 160, 255]
_REF_COLOR = [255, 80, 80]


def quaternion_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """Unit quaternion [x, y, z, w] of R_zyx(phi, theta, psi) (Fossen 2021, eq. 2.83)."""
    cr, sr = np.cos(phi / 2), np.sin(phi / 2)
    cp, sp = np.cos(theta / 2), np.sin(theta / 2)
    cy, sy = np.cos(psi / 2), np.sin(psi / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def _vehicle_boot_s(companion: Any) -> float | None:
    """ArduSub's time_boot_ms of the latest accepted ATTITUDE, in s (None: not known yet)."""
    try:
        boot_ms = companion.gates.att.last_boot_ms
    except AttributeError:
        return None
    return boot_ms / 1000.0 if boot_ms is not None and boot_ms >= 0 else None


class _Trail:
    """A decimated path logged as one segment per sample (constant size per log call)."""

    def __init__(self, entity: str) -> None:
        self.entity = entity
        self.last: np.ndarray | None = None

    def add(self, rec: Any, rr: Any, p: np.ndarray) -> None:
        """Log the segment from the previous sample to ``p`` (the first sample only remembers)."""
        p = np.array(p[:3], dtype=np.float32)
        if self.last is not None:
            rec.log(self.entity, rr.LineStrips3D([np.stack((self.last, p))]))
        self.last = p

    def break_(self) -> None:
        """No sample this tick (no state, no reference): do not join across the gap."""
        self.last = None


class RerunTelemetry:
    """Logs one record per tick; cheap enough for the 20-50 Hz loop (path decimated, incremental)."""

    def __init__(self, rec: Any, path_every: int = 5) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.rec = rec
        self.path_every = path_every
        self.n = 0
        self.t0: float | None = None        # report.now of the first tick: flight_time 0
        self._mode: Any = None
        self._path = _Trail("world/path")
        self._ref_path = _Trail("world/reference")
        up_to_cursor = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                            end=rrb.TimeRangeBoundary.cursor_relative())
        rec.send_blueprint(rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="vehicle and reference", time_ranges=up_to_cursor),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="error", name="position error (m)"),
                    rrb.TimeSeriesView(origin="wrench", name="wrench: NMPC and L1"),
                    rrb.TimeSeriesView(origin="pwm", name="thruster PWM (us)"),
                    rrb.TimeSeriesView(origin="l1", name="sigma_hat"),
                    rrb.TimeSeriesView(origin="solver", name="solve time (ms)"),
                    rrb.TimeSeriesView(origin="link", name="link latency (ms)"),
                ),
                column_shares=[3, 2],
            ),
            rrb.TimePanel(state="collapsed", timeline=TIMELINE),
            collapse_panels=True,
        ))
        self._log_static()

    def _log_static(self) -> None:
        """Frames, the vehicle's body, path colours and series names: once, static."""
        rr, rec = self.rr, self.rec
        # earth NED = x north (forward), y east (right), z down: Rerun's FRD, right-handed, z down;
        # the 3-D view then has depth going down and its default eye looks north
        rec.log("world", rr.ViewCoordinates.FRD, static=True)
        rec.log("world/vehicle", rr.ViewCoordinates.FRD, rr.TransformAxes3D(0.3), static=True)
        rec.log("world/vehicle/body", rr.Boxes3D(half_sizes=_BODY_HALF_SIZES), static=True)
        rec.log("world/path", rr.LineStrips3D.from_fields(colors=[_PATH_COLOR]), static=True)
        rec.log("world/reference", rr.LineStrips3D.from_fields(colors=[_REF_COLOR]), static=True)
        for entity, names in SERIES_NAMES.items():
            rec.log(entity, rr.SeriesLines(names=names), static=True)

    @classmethod
    def from_spec(cls, spec: list[str]) -> "RerunTelemetry":
        from companion.config import ConfigError

        try:
            import rerun as rr
        except ImportError:        # the lean vehicle install (requirements/vehicle.txt) leaves it out
            raise ConfigError(f"--rerun {' '.join(spec)}: the Rerun SDK is not installed (the vehicle "
                              f"install leaves it out): pip install -r requirements/desktop.txt") from None

        kind = spec[0]
        if kind == "save" and len(spec) == 2:
            # A file is read later: batch into chunks of SAVE_FLUSH_S rather than Rerun's default
            # 200 ms, whose per-chunk schema (~1.5 kB per entity per flush) was most of the file.
            rec = rr.RecordingStream("rov-companion",
                                     batcher_config=rr.ChunkBatcherConfig(flush_tick=SAVE_FLUSH_S))
        else:
            rec = rr.RecordingStream("rov-companion")   # live viewer: the default low latency
        if kind == "spawn" and len(spec) == 1:
            rec.spawn()
        elif kind == "save" and len(spec) == 2:
            rec.save(spec[1])
        elif kind == "connect" and len(spec) in (1, 2):
            if len(spec) == 2:
                rec.connect_grpc(spec[1])
            else:
                rec.connect_grpc()
        else:
            raise ConfigError(f"--rerun {' '.join(spec)}: must be 'spawn', 'save FILE.rrd' or 'connect [URL]'")
        return cls(rec)

    def _set_time(self, companion: Any, now: float) -> None:
        rec = self.rec
        if self.t0 is None:
            self.t0 = now
        rec.set_time(TIMELINE, duration=now - self.t0)
        boot_s = _vehicle_boot_s(companion)
        if boot_s is None:
            rec.disable_timeline(VEHICLE_TIMELINE)
        else:
            rec.set_time(VEHICLE_TIMELINE, duration=boot_s)

    def log_tick(self, companion: Any, report: Any) -> None:
        """Log one tick of :class:`companion.service.companion.TickReport`; ``companion`` gives the vehicle clock."""
        rr, rec = self.rr, self.rec
        self._set_time(companion, float(report.now))
        if report.mode is not self._mode:
            self._mode = report.mode
            rec.log("status/mode", rr.TextLog(str(getattr(report.mode, "value", report.mode))))
        item = getattr(report, "mission_item", None)
        if item and item != getattr(self, "_item", None):      # the mission item in progress
            self._item = item
            rec.log("status/mission", rr.TextLog(str(item)))
        sample = self.n % self.path_every == 0      # the first tick is a path sample
        self.n += 1
        x = report.x
        if x is None:
            self._path.break_()
            self._ref_path.break_()
            return
        rec.log("world/vehicle", rr.Transform3D(translation=x[:3], quaternion=rr.Quaternion(
            xyzw=quaternion_zyx(*x[3:6]))))
        if sample:
            self._path.add(rec, rr, x)
        x_ref = report.x_ref
        if x_ref is None:
            self._ref_path.break_()
        else:
            if sample:
                self._ref_path.add(rec, rr, x_ref)
            rec.log("error/position", rr.Scalars(float(np.linalg.norm(x[:3] - x_ref[:3]))))
        res = report.result
        if res is not None:
            rec.log("wrench/nmpc", rr.Scalars(np.asarray(res.tau_b, dtype=float)))
            rec.log("wrench/l1", rr.Scalars(np.asarray(res.tau_l1, dtype=float)))
            rec.log("l1/sigma_hat", rr.Scalars(np.asarray(res.sigma_hat, dtype=float)))
            if res.solved:      # between solves solve_ms is 0: not a time worth plotting
                rec.log("solver/solve_ms", rr.Scalars(float(res.solve_ms)))
        if report.pwm is not None:
            rec.log("pwm/motors", rr.Scalars(np.asarray(report.pwm, dtype=float)))
        rtt, age = getattr(report, "rtt_ms", None), getattr(report, "telemetry_age_ms", None)
        if rtt is not None and age is not None:
            rec.log("link/latency_ms", rr.Scalars([float(rtt), float(age)]))

    def log_event(self, text: str) -> None:
        """An event the pilot should see on the time line (e.g. a thruster named failed)."""
        self.rec.log("status/events", self.rr.TextLog(str(text), level=self.rr.TextLogLevel.WARN))

    def close(self, timeout: float = 5.0) -> None:
        """Flush and close the sink (a saved file gets its footer); log nothing after this."""
        try:
            self.rec.flush(timeout_sec=timeout)
        except Exception as exc:  # a viewer that went away must not break shutdown
            log.warning("rerun flush failed: %s", exc)
        try:
            self.rec.disconnect()
        except Exception as exc:
            log.warning("rerun disconnect failed: %s", exc)
