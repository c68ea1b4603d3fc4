"""Live telemetry in Rerun: pose and path in 3-D, reference, error, wrench, PWM, sigma_hat, solve time.

Uses its own ``rerun.RecordingStream`` (no global recording). ``--rerun spawn`` opens a viewer,
``--rerun save FILE.rrd`` writes a recording, ``--rerun connect URL`` streams to a running viewer.
The blueprint puts the 3-D scene on the left and the time series on the right.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

__all__ = ["RerunTelemetry", "quaternion_zyx"]

log = logging.getLogger(__name__)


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


class RerunTelemetry:
    """Logs one record per tick; cheap enough for the 20-50 Hz loop (path decimated)."""

    def __init__(self, rec: Any, path_every: int = 5) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.rec = rec
        self.path: list[np.ndarray] = []
        self.ref_path: list[np.ndarray] = []
        self.path_every = path_every
        self.n = 0
        rec.send_blueprint(rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="vehicle and reference"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="error", name="position error (m)"),
                    rrb.TimeSeriesView(origin="wrench", name="wrench: NMPC and L1"),
                    rrb.TimeSeriesView(origin="pwm", name="thruster PWM (us)"),
                    rrb.TimeSeriesView(origin="l1", name="sigma_hat"),
                    rrb.TimeSeriesView(origin="solver", name="solve time (ms)"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        ))

    @classmethod
    def from_spec(cls, spec: list[str]) -> "RerunTelemetry":
        import rerun as rr

        from companion.config import ConfigError

        rec = rr.RecordingStream("rov-companion")
        kind = spec[0]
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

    def log_tick(self, companion: Any, report: Any) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("time", duration=float(report.now))
        if self.n % 20 == 0:
            rec.log("status/mode", rr.TextLog(report.mode.value))
        self.n += 1
        x = report.x
        if x is None:
            return
        rec.log("world/vehicle", rr.Transform3D(translation=x[:3], quaternion=rr.Quaternion(
            xyzw=quaternion_zyx(*x[3:6]))))
        rec.log("world/vehicle/body", rr.Boxes3D(half_sizes=[[0.23, 0.17, 0.13]]))
        if self.n % self.path_every == 0:
            self.path.append(x[:3].copy())
            rec.log("world/path", rr.LineStrips3D([np.array(self.path)]))
        res = report.result
        if report.x_ref is not None:
            if self.n % self.path_every == 0:
                self.ref_path.append(report.x_ref[:3].copy())
                rec.log("world/reference", rr.LineStrips3D([np.array(self.ref_path)], colors=[[255, 80, 80]]))
            rec.log("error/position", rr.Scalars(float(np.linalg.norm(x[:3] - report.x_ref[:3]))))
        if res is not None:
            rec.log("wrench/nmpc", rr.Scalars(np.asarray(res.tau_b, dtype=float)))
            rec.log("wrench/l1", rr.Scalars(np.asarray(res.tau_l1, dtype=float)))
            rec.log("l1/sigma_hat", rr.Scalars(np.asarray(res.sigma_hat, dtype=float)))
            rec.log("solver/solve_ms", rr.Scalars(float(res.solve_ms)))
        if report.pwm is not None:
            rec.log("pwm/motors", rr.Scalars(np.asarray(report.pwm, dtype=float)))

    def close(self) -> None:
        try:
            self.rec.flush()
        except Exception as exc:  # a viewer that went away must not break shutdown
            log.warning("rerun flush failed: %s", exc)
