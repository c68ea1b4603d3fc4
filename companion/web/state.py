"""What the control loop and the web thread share: a snapshot one way, the operator's requests the other.

The tick (``Companion.tick``) ends by publishing a small immutable :class:`Snapshot` into a
:class:`WebLink` (:class:`SnapshotPublisher` builds it from what the tick already knows, a few
tens of microseconds); the web thread only ever reads the latest one. The other way, the web
thread leaves requests (Release, a settings change) that the next tick takes and acts on through
the supervisor, exactly as any other cause: the web thread never touches the vehicle.

Nothing here blocks the tick: every method holds one lock for a few attribute assignments.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.ui.console import shown_position
from companion.vehicle.ardusub import mode_name

__all__ = ["Snapshot", "ReleaseEvent", "SettingsRequest", "WebLink", "SnapshotPublisher",
           "PATH_HZ", "PATH_KEEP", "PLAN_POINTS", "RELEASES_KEEP"]

#: the path (and the reference beside it) is sampled for the plot at this rate ...
PATH_HZ = 5.0
#: ... and this many samples are kept (two minutes)
PATH_KEEP = 600
#: points of the planned reference drawn for a mission
PLAN_POINTS = 200
#: releases listed on the page
RELEASES_KEEP = 10


def _r(v: float, nd: int = 3) -> float | None:
    """A float for the page: rounded, None if not finite."""
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def _vec(a: Any, nd: int = 3) -> tuple[float | None, ...] | None:
    return None if a is None else tuple(_r(v, nd) for v in np.asarray(a, dtype=float).ravel())


@dataclass(frozen=True)
class ReleaseEvent:
    wall: float                 # time.time() of the release's first tick
    cause: str                  # as logged and counted (companion.safety.causes.cause_text)


@dataclass(frozen=True)
class Snapshot:
    """One tick as the page shows it. Positions are NED metres, angles radians, times ms."""

    seq: int
    wall: float                                  # time.time() when published
    supervisor: str                              # Mode value
    reason: str                                  # why the supervisor is in that mode
    refused: str                                 # the last engage refusal ("" none)
    preflight_refused: str                       # the preflight refusal held in PREFLIGHT ("" none)
    vehicle_mode: str | None                     # ArduSub's mode name (None: no heartbeat yet)
    armed: bool
    position: tuple[float | None, ...] | None    # None until a position source exists
    reference: tuple[float | None, ...] | None   # the reference position at the tick's time
    error_m: float | None                        # |position - reference| (believed, see error_source)
    error_source: str                            # what the position is: "telemetry" or "kalman filter"
    pwm: tuple[int, ...] | None                  # the eight thruster PWMs last sent
    sigma_hat: tuple[float | None, ...] | None   # the L1's disturbance estimate (N, N m)
    solve_ms: float | None
    tick_ms: float
    rtt_ms: float | None
    telemetry_age_ms: float | None
    dead_thrusters: tuple[int, ...]
    releases: tuple[ReleaseEvent, ...]
    trajectory: str
    placement: str
    duration: float
    path_n: int                                   # samples ever appended to the path
    path: tuple[tuple[float | None, ...], ...]    # the last PATH_KEEP: (x, y, z, x_ref, y_ref, z_ref)
    plan_id: int                                  # changes with each mission started
    plan: tuple[tuple[float | None, ...], ...]    # the mission's reference positions (x, y, z)

    def state(self) -> dict[str, Any]:
        """Everything but the path and the plan, JSON-ready."""
        return {
            "seq": self.seq, "wall": self.wall, "supervisor": self.supervisor, "reason": self.reason,
            "refused": self.refused, "preflight_refused": self.preflight_refused,
            "vehicle_mode": self.vehicle_mode, "armed": self.armed,
            "position": self.position, "reference": self.reference, "error_m": self.error_m,
            "error_kind": "believed", "error_source": self.error_source,
            "pwm": self.pwm, "sigma_hat": self.sigma_hat, "solve_ms": self.solve_ms,
            "tick_ms": self.tick_ms, "rtt_ms": self.rtt_ms, "telemetry_age_ms": self.telemetry_age_ms,
            "dead_thrusters": list(self.dead_thrusters),
            "releases": [{"wall": e.wall, "cause": e.cause} for e in self.releases],
            "mission": {"trajectory": self.trajectory, "placement": self.placement,
                        "duration": self.duration},
            "path_n": self.path_n, "plan_id": self.plan_id,
        }

    def path_tail(self, n: int) -> list[tuple[float | None, ...]]:
        return list(self.path[-n:]) if n > 0 else []


@dataclass
class SettingsRequest:
    """A settings change from the page, answered by the tick (``status`` as HTTP)."""

    changes: dict[str, Any]
    who: str = ""
    status: int = 0
    message: str = ""
    done: threading.Event = field(default_factory=threading.Event)

    def answer(self, status: int, message: str) -> None:
        self.status, self.message = status, message
        self.done.set()


class WebLink:
    """The latest :class:`Snapshot` (tick -> web) and the pending requests (web -> tick)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._snapshot: Snapshot | None = None
        self._release: str | None = None
        self._settings: SettingsRequest | None = None
        self.releases_requested = 0

    # -- tick -> web --------------------------------------------------------------------------
    def publish(self, snapshot: Snapshot) -> None:
        with self._lock:
            self._snapshot = snapshot

    def latest(self) -> Snapshot | None:
        with self._lock:
            return self._snapshot

    # -- web -> tick --------------------------------------------------------------------------
    def request_release(self, who: str) -> None:
        """Release pressed: the next tick releases if engaged (always allowed, no token)."""
        with self._lock:
            self._release = who
            self.releases_requested += 1

    def take_release(self) -> str | None:
        """Who pressed Release since the last tick (None: nobody); clears it."""
        with self._lock:
            who, self._release = self._release, None
            return who

    def request_settings(self, request: SettingsRequest) -> None:
        """A settings change for the next tick; one pending at a time (a newer one answers the older 409)."""
        with self._lock:
            old, self._settings = self._settings, request
        if old is not None:
            old.answer(409, "superseded by a newer change")

    def take_settings(self) -> SettingsRequest | None:
        with self._lock:
            req, self._settings = self._settings, None
            return req


def _horizon(ref: Any) -> float:
    """How long a reference moves before it holds (s), for drawing its plan."""
    inner = getattr(ref, "inner", None)
    t = float(getattr(ref, "t_approach", 0.0) or 0.0)
    if hasattr(ref, "t_end"):
        return t + float(ref.t_end)
    if inner is not None:
        return t + _horizon(inner)
    dur = getattr(ref, "duration", None)
    if callable(dur):
        dur = dur()
    try:
        return t + float(dur) if dur is not None and math.isfinite(float(dur)) else t + 60.0
    except (TypeError, ValueError):
        return t + 60.0


class SnapshotPublisher:
    """Builds each tick's :class:`Snapshot` from the companion and its report (in the tick)."""

    def __init__(self, link: WebLink) -> None:
        self.link = link
        self.seq = 0
        self._path: deque[tuple[float | None, ...]] = deque(maxlen=PATH_KEEP)
        self._path_tuple: tuple[tuple[float | None, ...], ...] = ()
        self._path_n = 0
        self._next_path_at = -math.inf
        self._releases: deque[ReleaseEvent] = deque(maxlen=RELEASES_KEEP)
        self._releases_tuple: tuple[ReleaseEvent, ...] = ()
        self._released = 0
        self._reference: Any = None
        self._plan_id = 0
        self._plan: tuple[tuple[float | None, ...], ...] = ()
        self._sigma: tuple[float | None, ...] | None = None
        self._solve_ms: float | None = None

    def _note_releases(self, companion: Any) -> None:
        n = sum(companion.counters.releases.values())
        if n != self._released:
            self._released = n
            self._releases.append(ReleaseEvent(time.time(), companion.supervisor.release_cause))
            self._releases_tuple = tuple(self._releases)

    def _note_plan(self, companion: Any) -> None:
        ref = companion.reference
        if ref is self._reference:
            return
        self._reference = ref
        self._plan_id += 1
        if ref is None:
            self._plan = ()
            return
        t = np.linspace(0.0, _horizon(ref), PLAN_POINTS)
        p = np.asarray(ref.position(t), dtype=float).reshape(-1, 3)
        self._plan = tuple(tuple(_r(v, 2) for v in row) for row in p)

    def publish(self, companion: Any, report: Any) -> Snapshot:
        """The tick's snapshot, into the link."""
        self.seq += 1
        self._note_releases(companion)
        self._note_plan(companion)
        pos = shown_position(report.mode, companion.gates.has_position, report.x)
        has_pos = pos is not None
        ref = report.p_ref_now if report.p_ref_now is not None else (
            report.x_ref[:3] if report.x_ref is not None else None)
        err = None
        if has_pos and report.x_ref is not None:
            err = _r(float(np.linalg.norm(report.x[:3] - report.x_ref[:3])))
        if report.result is not None:
            self._sigma = _vec(report.result.sigma_hat, 2)
            if report.result.solved:
                self._solve_ms = _r(report.result.solve_ms, 3)
        elif report.mode.value != "ACTIVE":
            self._sigma, self._solve_ms = None, None
        if has_pos and report.now >= self._next_path_at:
            self._next_path_at = report.now + 1.0 / PATH_HZ
            r = ref if ref is not None else (None, None, None)
            self._path.append(tuple(_r(v, 2) for v in pos) + tuple(
                None if v is None else _r(v, 2) for v in r))
            self._path_n += 1
            self._path_tuple = tuple(self._path)
        out = companion.output
        vm = companion.vehicle_mode
        cfg = companion.cfg
        health = companion.health
        snap = Snapshot(
            seq=self.seq, wall=time.time(), supervisor=companion.supervisor.mode.value,
            reason=companion.supervisor.reason, refused=companion.supervisor.refused,
            preflight_refused=companion.refusal.line,
            vehicle_mode=None if vm is None else mode_name(vm), armed=bool(companion.armed),
            position=_vec(pos), reference=_vec(ref), error_m=err,
            error_source="kalman filter" if companion.kalman is not None else "telemetry",
            pwm=None if out is None else tuple(int(v) for v in out.last_pwm),
            sigma_hat=self._sigma, solve_ms=self._solve_ms, tick_ms=round(float(report.tick_ms), 3),
            rtt_ms=None if report.rtt_ms is None else _r(report.rtt_ms, 1),
            telemetry_age_ms=None if report.telemetry_age_ms is None else _r(report.telemetry_age_ms, 1),
            dead_thrusters=tuple(sorted(health.failed)) if health is not None else (),
            releases=self._releases_tuple, trajectory=cfg.trajectory, placement=cfg.placement,
            duration=float(cfg.duration), path_n=self._path_n, path=self._path_tuple,
            plan_id=self._plan_id, plan=self._plan)
        self.link.publish(snap)
        return snap
