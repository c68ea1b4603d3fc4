"""The tracking controller used by the companion loop and the benches: NMPC, optionally + L1.

One :meth:`TrackingController.step` per control tick (``control_dt``)::

    x --> L1 law (sigma_hat, tau_L1)                      [every tick, if use_l1]
      --> NMPC (tau_b)                                    [every nmpc_every ticks; held between]
      --> tau = sat(tau_b + tau_L1)                       [what to apply]
      --> L1 predictor advanced with the applied tau      [anti-windup]

The NMPC solves at its own interval ``nmpc.dt`` (a whole number of ticks): ``tau_b`` is then
held over exactly the interval that the OCP assumes (zero-order hold, eq. 12), and the warm
start shifts by whole intervals. The L1 runs at the tick. The paper's piecewise-constant law
is biased by ``e^{A_s Ts}`` and must sample fast; the ``unbiased`` law (``l1.law``, the default
outside the paper preset) recovers a constant disturbance in full at any tick (see
:mod:`companion.control.l1`).

Thrust-level presets (``nmpc.inputs: thrusts``, :mod:`companion.control.nmpc`): the NMPC plans the
thrusts ``f_b`` within the thrusters' bounds (T200 at the battery voltage, failed ones 0), its
input reference is the minimum-norm thrusts of the feed-forward wrench
(``f_ff = P tau_ff``, :attr:`companion.thrust.allocation.Allocator.pseudo_inverse`), and per tick::

    f = f_b + P tau_L1                          if within the thrust bounds, else
    f = f_b + k P tau_L1                        (the largest k in [0, 1] within the bounds)
    tau = B f                                   (what the thrusters make; applied, and fed to L1)

The plan comes first when both do not fit: the NMPC's thrusts are the ones its prediction
counted on, and the L1's share gets the slack they leave, in its own direction. Before, the sum
went through the allocation's bounded least squares (``Allocator.thrusts(B f_b + tau_L1)``),
which gave up parts of both, often the yaw moment, so that around a dead horizontal motor in
strong current the heading ran off (full campaign run 643: 90 deg past the reference, 4.8 m of
error). On the full campaign (1008 runs): L1 + NMPC's feasible failures 18 -> 16 of 404, all its
runs 47 -> 49 of 504 (two more of the infeasible ones), feasible runs with thrust fraction
0.7-1 15 -> 12 of 101.

``ControlResult.f`` carries ``f`` (PWM straight from it: :func:`companion.thrust.allocation.thrusts_to_pwm`
with :attr:`TrackingController.thrusters`). :meth:`TrackingController.set_voltage` and
:meth:`TrackingController.set_failed` change the bounds at run time without regenerating code.

A failed or non-converged NMPC solve is never applied: the tick returns ``ok=False`` with the
safe action, the previous plan's input for this time (or zeros when there is none), and the
caller counts it. ``tau`` is always finite and inside the box.

Heading (``yaw:`` of a preset). The OCP's costs are quadratic in ``psi - psi_R``, so the yaw
the NMPC sees must be near its reference; the telemetry's yaw is wrapped to [-pi, pi] and the
reference yaw is continuous (it may pass 180 deg). At every solve, before the NMPC:

1. the measured yaw is re-expressed as a continuous heading (:func:`continuous_heading`):
   ``psi_c = psi_prev + wrap(psi_meas - psi_prev)`` (no 2 pi jump from one solve to the next,
   also when the vehicle crosses 180 deg), re-anchored at ``psi_R + wrap(psi_meas - psi_R)``
   only if ``|psi_c - psi_R| > pi + hysteresis`` (then the stored plan is dropped: a cold
   start, whose guess is the measured state). x_0 gets ``psi_c``;
2. the yaw reference along the horizon is rate-limited from ``psi_c`` (:func:`govern_yaw`):
   ``psi_k = psi_c + clip(psi_R,k - psi_c, +-rate_max t_k)``, and the reference body
   velocities and feed-forward are formed with that yaw (:func:`companion.mission.reference.body_reference`).
   A large yaw error is thus removed at no more than ``rate_max``, and the plan never asks for
   the yaw rates (several rad/s within the 1 s horizon, from the 50 N m box) at which the
   quadratic yaw damping makes the RK4 step (dt = 0.05 s) unstable and the real-time
   iteration's linearisation meaningless (the cause of ``QP failed: 1/2`` at large yaw errors).

The L1 and the feed-forward use no yaw differences (the model's yaw enters only through
R_zyx(psi) v_c, with v_c = 0 in the controller), so they need no wrapping.

Configuration: :func:`load_controller_config` reads one preset of ``config/controller.yaml``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion.thrust.allocation import Allocator, scale_within
from companion.config import ConfigError, Section, read_yaml
from companion.control.l1 import L1Adaptive, L1Config, parse_l1_config
from companion.model import NU, NX, Vehicle, inverse_dynamics, load_vehicle
from companion.codegen import FastCall, compiled
from companion.control.nmpc import NMPC, OCP, NMPCConfig, RtiBackend, parse_nmpc_config
from companion.mission.reference import (Approach, HoldAfter, Reference, Trajectory, body_reference, near_angle,
                                 rotate_z)
from companion.thrust.thrusters import T200Curve, ThrusterConfig, load_thrusters

__all__ = ["ControllerConfig", "ControlResult", "TrackingController", "load_controller_config",
           "preset_names", "build_controller_code", "feedforward_function", "CONTROLLER_FILE",
           "YawConfig", "parse_yaw_config", "govern_yaw", "continuous_heading",
           "reference_function"]

CONTROLLER_FILE = "controller.yaml"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class YawConfig:
    """Heading handling (module doc): the yaw reference's rate limit from the current heading
    (rad/s; 0 = off) and the hysteresis (rad) beyond pi before the heading is re-anchored."""

    rate_max: float = 0.5
    hysteresis: float = 0.5


def parse_yaw_config(sec: Section) -> YawConfig:
    sec.only(["rate_max", "hysteresis"])
    d = YawConfig()
    return YawConfig(rate_max=sec.number("rate_max", 0.0, 10.0, d.rate_max),
                     hysteresis=sec.number("hysteresis", 0.0, math.pi, d.hysteresis))


@dataclass(frozen=True)
class ControllerConfig:
    preset: str
    control_dt: float
    nmpc_every: int          # ticks per NMPC solve (nmpc.dt / control_dt)
    nmpc: NMPCConfig
    l1: L1Config
    source: str = ""
    yaw: YawConfig = field(default_factory=YawConfig)

    def as_dict(self) -> dict:
        """Plain data for JSON reports."""
        return {"preset": self.preset, "control_dt": self.control_dt,
                "nmpc_every": self.nmpc_every, "nmpc": dataclasses.asdict(self.nmpc),
                "l1": dataclasses.asdict(self.l1), "yaw": dataclasses.asdict(self.yaw),
                "source": self.source}


def preset_names(path: str | os.PathLike[str] = CONTROLLER_FILE) -> list[str]:
    return read_yaml(path).keys()


def load_controller_config(path: str | os.PathLike[str] = CONTROLLER_FILE,
                           preset: str = "tracking") -> ControllerConfig:
    """One preset of the controller YAML, validated; bad fields give a one-line ConfigError."""
    root = read_yaml(path)
    if preset not in root.data:
        raise ConfigError(f"{root.file}: unknown preset {preset!r} (known: {', '.join(root.keys())})")
    sec = root.section(preset)
    sec.only(["control_dt", "nmpc", "l1", "yaw"])
    control_dt = sec.number("control_dt", 0.0, 1.0, lo_open=True)
    nmpc = parse_nmpc_config(sec.section("nmpc"))
    every = round(nmpc.dt / control_dt)
    if every < 1 or abs(every * control_dt - nmpc.dt) > 1e-9:
        raise sec.section("nmpc").fail(
            "dt", f"= {nmpc.dt:g}: must be a whole multiple of control_dt = {control_dt:g}")
    l1 = parse_l1_config(sec.section("l1"))
    yaw = parse_yaw_config(sec.section("yaw", {}))
    return ControllerConfig(preset, control_dt, every, nmpc, l1, root.file, yaw)


@dataclass
class ControlResult:
    """What one tick decided. ``tau`` is what to apply: finite, saturated, safe when not ok."""

    tau: np.ndarray
    tau_b: np.ndarray
    tau_l1: np.ndarray
    sigma_hat: np.ndarray
    ok: bool
    status: str
    solve_ms: float          # NMPC solve time on ticks that solved, else 0
    solved: bool = False     # this tick ran the NMPC
    f: np.ndarray | None = None   # thrust-level presets: the thrusts (n,), tau = B f; else None


def govern_yaw(psi_ref: np.ndarray, r_ref: np.ndarray, r_dot_ref: np.ndarray, psi_now: float,
               t_nodes: np.ndarray, rate_max: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The yaw reference along the horizon, rate-limited from the current heading::

        psi_k = psi_now + clip(psi_R,k - psi_now, -rate_max t_k, rate_max t_k)

    (``t_k`` the node times from now). Where the clip is active the reference moves at
    ``+-rate_max`` (``r_k = +-rate_max``, ``r'_k = 0``); elsewhere it is the reference's own.
    ``rate_max = 0`` turns the limit off. Inputs are continuous angles (not wrapped)."""
    if rate_max <= 0.0:
        return psi_ref, r_ref, r_dot_ref
    lim = rate_max * t_nodes
    d = psi_ref - psi_now
    hi, lo = d > lim, d < -lim
    if not (hi.any() or lo.any()):
        return psi_ref, r_ref, r_dot_ref
    clipped = hi | lo
    psi = psi_now + np.clip(d, -lim, lim)
    r = np.where(hi, rate_max, np.where(lo, -rate_max, r_ref))
    return psi, r, np.where(clipped, 0.0, r_dot_ref)


def continuous_heading(psi_meas: float, psi_prev: float | None, psi_ref: float,
                       hysteresis: float) -> tuple[float, bool]:
    """The measured yaw (any branch, e.g. [-pi, pi]) as a continuous heading near the reference:

        psi_c = psi_prev + wrap(psi_meas - psi_prev)          (continuous with the last one)
        if psi_prev is None or |psi_c - psi_ref| > pi + hysteresis:
            psi_c = psi_ref + wrap(psi_meas - psi_ref)        (re-anchored: ``True`` returned)

    The hysteresis keeps a vehicle whose yaw error hovers near +-pi from flipping between the
    two ways round at each solve."""
    if psi_prev is not None:
        c = float(near_angle(psi_meas, psi_prev))
        if abs(c - psi_ref) <= math.pi + hysteresis:
            return c, False
    return float(near_angle(psi_meas, psi_ref)), psi_prev is not None


class _AxesState:
    """:meth:`Reference.sample` and :meth:`Reference.yaw` of a :class:`Trajectory`, optionally
    inside a :class:`HoldAfter`, itself optionally inside an :class:`Approach` (what the service
    flies: the approach from the engage pose, the mission, its hold), for all three axes at once:
    the same arithmetic as :meth:`companion.mission.reference.Axis.derivs`,
    :meth:`HoldAfter.sample` and :meth:`Approach.sample`, in the same order, so the numbers are
    identical, without the per-axis and per-wrapper Python calls (this runs on every NMPC solve)."""

    def __init__(self, traj: Trajectory, t_end: float | None, approach: Approach | None = None
                 ) -> None:
        ax = traj.axes
        self.omega = np.array([a.omega for a in ax], dtype=float)
        self.offset = np.array([a.offset for a in ax], dtype=float)
        self.rate = np.array([a.rate for a in ax], dtype=float)
        self.is_sin = np.array([a.fn == "sin" for a in ax])
        # coefficients as Axis.derivs forms them: amp, amp*omega | -amp*omega, -amp*omega**2
        self.k_p = np.array([a.amp for a in ax], dtype=float)
        self.k_v = np.array([a.amp * a.omega if a.fn == "sin" else -a.amp * a.omega for a in ax])
        self.k_a = np.array([-a.amp * a.omega ** 2 for a in ax])
        self.origin = np.asarray(traj.origin, dtype=float)
        self.heading = float(traj.heading)
        self.psi = traj.psi
        self.t_end = t_end
        self.approach = approach

    def coefficients(self) -> np.ndarray:
        """This trajectory as the coefficient vector of :func:`reference_function`."""
        ps = self.psi
        sin = ps.fn == "sin"
        yaw = {"heading": self.heading, "psi_offset": ps.offset, "psi_rate": ps.rate,
               "psi_amp": ps.amp, "psi_omega": ps.omega, "psi_is_sin": float(sin),
               # as Axis.derivs forms them
               "psi_k_v": ps.amp * ps.omega if sin else -ps.amp * ps.omega,
               "psi_k_a": -ps.amp * ps.omega ** 2,
               "t_end": math.inf if self.t_end is None else self.t_end}
        ap = self.approach
        yaw.update(has_approach=float(ap is not None),
                   t_approach=0.0 if ap is None else ap.t_approach,
                   ap_psi0=0.0 if ap is None else ap.psi0, ap_turn=0.0 if ap is None else ap.turn,
                   ap_yaw_offset=0.0 if ap is None else ap.yaw_offset)
        axes = {"omega": self.omega, "offset": self.offset, "rate": self.rate,
                "is_sin": self.is_sin.astype(float), "k_p": self.k_p, "k_v": self.k_v,
                "k_a": self.k_a, "origin": self.origin,
                "ap_p0": np.zeros(3) if ap is None else ap.p0,
                "ap_d": np.zeros(3) if ap is None else ap.leg}
        return np.concatenate([np.asarray(axes[k], dtype=float) for k in _COEFF_AXES]
                              + [np.array([yaw[k] for k in _COEFF_YAW], dtype=float)])

    @staticmethod
    def of(ref: Reference) -> "_AxesState | None":
        approach = ref if type(ref) is Approach else None
        if approach is not None:
            ref = approach.inner
        if type(ref) is Trajectory:
            return _AxesState(ref, None, approach)
        if type(ref) is HoldAfter and type(ref.inner) is Trajectory:
            return _AxesState(ref.inner, float(ref.t_end), approach)
        return None

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """(p, v, a, psi, r, r_dot) at the times ``t`` (n,): earth frame and yaw."""
        ap = self.approach
        if ap is None:
            return self._inner(t)
        p, v, a, psi, r, rd = self._inner(np.maximum(t - ap.t_approach, 0.0))
        return ap.onto_leg(t, p, v, a) + ap.onto_turn(t, psi, r, rd)

    def _inner(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        tt = t if self.t_end is None else np.minimum(t, self.t_end)
        tc = tt[:, None]
        wt = self.omega * tc
        s, c = np.sin(wt), np.cos(wt)
        fp = np.where(self.is_sin, s, c)          # the function itself
        fv = np.where(self.is_sin, c, s)          # what its derivative is made of
        p = self.offset + self.rate * tc + self.k_p * fp
        v = self.rate + self.k_v * fv
        a = self.k_a * fp
        if self.heading != 0.0:
            p, v, a = (rotate_z(q, self.heading) for q in (p, v, a))
        p = p + self.origin
        psi, r, rd = self.psi.derivs(tt)
        psi = np.broadcast_to(psi + self.heading, t.shape).astype(float)
        r = np.broadcast_to(r, t.shape).astype(float)
        rd = np.broadcast_to(rd, t.shape).astype(float)
        if self.t_end is not None:
            after = t > self.t_end
            v, a = np.where(after[:, None], 0.0, v), np.where(after[:, None], 0.0, a)
            r, rd = np.where(after, 0.0, r), np.where(after, 0.0, rd)
        return p, v, a, psi, r, rd


class TrackingController:
    """NMPC (+ L1 when ``use_l1``) tracking ``trajectory`` on the controller's model ``vehicle``.

    ``thrusters`` (thrust-level presets only; default :func:`companion.thrust.thrusters.load_thrusters`
    of the shipped vehicle): geometry, MOT_n_DIRECTION, battery voltage and failed motors.
    """

    def __init__(self, vehicle: Vehicle, config: ControllerConfig, trajectory: Trajectory,
                 use_l1: bool, thrusters: ThrusterConfig | None = None, *,
                 budget_clock: Callable[[], float] | None = time.perf_counter) -> None:
        self.vehicle = vehicle
        self.config = config
        self.trajectory = trajectory
        self.use_l1 = bool(use_l1)
        self.thrust_level = config.nmpc.inputs == "thrusts"
        self.thrusters: ThrusterConfig | None = thrusters
        self.allocator: Allocator | None = None
        if self.thrust_level:
            self.thrusters = thrusters if thrusters is not None else load_thrusters()
            self.allocator = Allocator(self.thrusters)
            self.B = self.allocator.B
            self.nmpc = NMPC(vehicle, config.nmpc, self.B,
                             (self.allocator.lower, self.allocator.upper))
        else:
            self.nmpc = NMPC(vehicle, config.nmpc)
        # the real-time solver's time budget (None: iterations only, for simulations)
        if hasattr(self.nmpc.backend, "budget_clock"):
            self.nmpc.backend.budget_clock = budget_clock
        self.tau_max = np.array(config.nmpc.tau_max)
        self._neg_tau_max = -self.tau_max
        self.l1 = L1Adaptive(vehicle, config.l1, config.control_dt, self.tau_max)
        self._tau_id = FastCall(feedforward_function(vehicle, config.nmpc))  # v_c = 0
        self._node_offsets = config.nmpc.dt * np.arange(config.nmpc.N + 1)
        # the fast path: the NMPC's parameters in one compiled call (reference_function), when
        # the NMPC solves in C too (the direct RTI backend); else the Python reference path
        self._prep: FastCall | None = None
        self._points: FastCall | None = None
        if getattr(self.nmpc.backend, "direct", None) is not None:
            fn, _ = compiled(reference_function(vehicle, config,
                                                self.nmpc.nu if self.thrust_level else 0))
            self._prep = FastCall(fn)
            self._prep.bind_res(0, self.nmpc.backend.direct.p)   # straight into the QP's input
            self._set_prep_pinv()
            # the tick's report of the reference (reference_state), from the same coefficients
            self._points = FastCall(compiled(reference_points_function())[0])
            self._points.bind_arg(1, self._prep.args[1])
        #: ms of the last solving tick in compiled calls (the parameters, QP data and QP), for
        #: the benches (the step minus this is the Python overhead)
        self.compiled_ms = self._prep_ms = 0.0
        self._ref_for: Reference | None = None
        self._ref_fast: _AxesState | None = None
        self.reset(np.concatenate([trajectory.eta0, np.zeros(6)]))

    # -- thrust bounds at run time (thrust-level presets) ----------------------------------------
    def set_voltage(self, volts: float) -> float | None:
        """Re-bound the thrusts at battery voltage ``volts`` (e.g. BATTERY_STATUS / SYS_STATUS):
        the T200 curve at that voltage gives the NMPC's bounds and the allocation's; nothing is
        recompiled. The voltage is untrusted: a non-finite or non-positive one is ignored
        (None returned, one log line), one outside the published curve range is clamped to it.
        Returns the voltage used; None as well for wrench-level presets (nothing to re-bound)."""
        if not self.thrust_level:
            return None
        v = float(volts)
        if not math.isfinite(v) or v <= 0.0:
            log.warning("battery voltage %r ignored: the thrust bounds stay at %.2f V", volts,
                        self.thrusters.voltage)
            return None
        lo, hi = T200Curve.voltage_range(self.thrusters.curve_path)
        used = min(max(v, lo), hi)
        if used != self.thrusters.voltage:
            self._rebound(dataclasses.replace(self.thrusters, voltage=used))
        return used

    def set_failed(self, motors) -> bool:
        """Exactly ``motors`` (motor numbers 1..n; empty: none) are failed from now on: their
        thrust bounds are [0, 0] in the NMPC and the allocation, so the next solve plans on the
        others; nothing is recompiled. Returns False (and does nothing) for wrench-level
        presets, whose allocation is the caller's. ValueError for a motor that does not exist."""
        if not self.thrust_level:
            return False
        cfg = self.thrusters.with_failed(motors)
        if cfg.failed != self.thrusters.failed:
            log.info("thrust-level NMPC: failed motors now %s", sorted(cfg.failed) or "none")
            self._rebound(cfg)
        return True

    def set_thrusters(self, cfg: ThrusterConfig) -> bool:
        """Re-bound from a whole thruster config (e.g. MOT_n_DIRECTION read from the vehicle:
        ``thrusters.with_directions(dirs)``; its voltage and failed motors too). The geometry
        (B, compiled into the NMPC) must be the controller's: ValueError otherwise. Nothing is
        recompiled. Returns False (nothing done) for wrench-level presets."""
        if not self.thrust_level:
            return False
        if cfg.n != self.thrusters.n or not np.array_equal(cfg.matrix, self.B):
            raise ValueError("set_thrusters: a different thruster geometry needs a new controller")
        self._rebound(cfg)
        return True

    def _rebound(self, cfg: ThrusterConfig) -> None:
        alloc = Allocator(cfg)
        self.nmpc.set_input_bounds(alloc.lower, alloc.upper)
        self.thrusters, self.allocator = cfg, alloc
        self._set_prep_pinv()

    def use_reference_path(self) -> None:
        """From now on the Python reference and feed-forward and CasADi's HPIPM conic: the
        path the compiled one (:func:`reference_function`, :mod:`companion.control.rti_direct`)
        is checked against (same plan to rounding)."""
        self._prep = self._points = None
        if getattr(self.nmpc.backend, "direct", None) is not None:
            self.nmpc.backend.direct = None

    def _set_prep_pinv(self) -> None:
        if self._prep is not None and self.thrust_level:   # column-major (n, 6)
            self._prep.args[6][:] = self.allocator.pseudo_inverse.T.ravel()

    def _compiled_params(self, t: float, x: np.ndarray) -> np.ndarray | None:
        """The NMPC's parameters by the compiled :func:`reference_function` (None when the
        reference is not one it evaluates: the caller takes the Python path). Re-anchors the
        heading as :meth:`step` does."""
        if self._fast_reference() is None:
            return None
        prep = self._prep
        a = prep.args
        a[0][0] = t
        a[2][:] = x
        a[3][0] = 0.0 if self._psi_prev is None else self._psi_prev
        a[4][0] = self._psi_prev is not None
        a[5][:] = self.nmpc.tau_prev
        tc = time.perf_counter()
        prep()
        self._prep_ms = (time.perf_counter() - tc) * 1e3
        p = prep.res[0]
        if prep.res[1][0]:
            # re-anchored by 2 pi: the stored plan is on the other branch; start cold
            self.nmpc.reset()
            self.reanchored += 1
            p[-self.nmpc.nu:] = self.nmpc.tau_prev
        self._psi_prev = float(p[5])
        return p

    def reset(self, x0: np.ndarray) -> None:
        self.nmpc.reset()
        self.l1.reset(x0)
        self._tick = 0
        self.tau_b = np.zeros(NU)
        self.f_b = np.zeros(self.nmpc.nu) if self.thrust_level else None
        self._status = "not solved"
        self._ok = True
        self._psi_prev: float | None = None    # the continuous heading of the last solve
        self.reanchored = 0                    # times the heading was re-anchored (module doc)

    def _fast_reference(self) -> "_AxesState | None":
        """The vectorised form of :attr:`trajectory` (None: not one it evaluates), refreshed
        when the trajectory is swapped, with the compiled functions' coefficients."""
        if self.trajectory is not self._ref_for:
            self._ref_for, self._ref_fast = self.trajectory, _AxesState.of(self.trajectory)
            if self._ref_fast is not None and self._prep is not None:
                self._prep.args[1][:] = self._ref_fast.coefficients()
        return self._ref_fast

    def _sample(self, ts: np.ndarray) -> tuple[np.ndarray, ...]:
        fast = self._fast_reference()
        if fast is not None:
            return fast.sample(ts)
        return self.trajectory.sample(ts) + self.trajectory.yaw(ts)

    def reference_state(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``trajectory.state(ts)`` (n,) (:meth:`Reference.state`): for :data:`N_POINTS` times
        in one compiled call (:func:`reference_points_function`, the same to rounding) where
        the controller has it, else by the vectorised path (the same to the last bit)."""
        ts = np.asarray(ts, dtype=float)
        points = self._points
        if points is not None and ts.shape == (N_POINTS,) and self._fast_reference() is not None:
            points.args[0][:] = ts
            points()
            return (points.res[0].reshape(N_POINTS, NX).copy(),
                    points.res[1].reshape(N_POINTS, NU).copy())
        return body_reference(*self._sample(ts))

    def reference(self, t: float, psi: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reference states at the NMPC nodes (N+1, 12) and reference inputs (N, 6); with
        ``psi`` (the current continuous heading) the yaw is rate-limited from it (:func:`govern_yaw`)."""
        return self._reference(t + self._node_offsets, psi, self._sample(t + self._node_offsets))

    def _reference(self, ts: np.ndarray, psi: float | None, sampled: tuple[np.ndarray, ...]
                   ) -> tuple[np.ndarray, np.ndarray]:
        p, v, a, psi_r, r, rd = sampled
        if psi is not None:
            psi_r, r, rd = govern_yaw(psi_r, r, rd, psi, self._node_offsets,
                                      self.config.yaw.rate_max)
        x_ref, nu_dot = body_reference(p, v, a, psi_r, r, rd)
        N = self.config.nmpc.N
        if self.config.nmpc.input_cost == "feedforward":
            # the map's (12, N) and (6, N) inputs, column-major, are the rows of x_ref, nu_dot
            xa, na, _ = self._tau_id.args
            xa[:] = x_ref[:N].ravel()
            na[:] = nu_dot[:N].ravel()
            self._tau_id()
            tau_ref = self._tau_id.res[0].reshape(N, NU).copy()
        else:
            tau_ref = np.zeros((N, NU))
        if self.thrust_level:   # the minimum-norm thrusts of the feed-forward wrench
            tau_ref = tau_ref @ self.allocator.pseudo_inverse.T
        return x_ref, tau_ref

    def set_delay(self, delay_s: float) -> np.ndarray:
        """The measured delay (s) from a disturbance to its compensation acting bounds the L1's
        bandwidth (:func:`companion.control.l1.delay_bandwidth`); returns the bandwidth used."""
        return self.l1.set_delay(delay_s)

    def step(self, t: float, x: np.ndarray, disturbance: np.ndarray | None = None) -> ControlResult:
        """One tick at ``t`` from the state ``x``. ``disturbance``: the state estimator's
        disturbance wrench (:attr:`companion.estimation.kalman.KalmanEstimator.disturbance`);
        given, the L1 adopts it as ``sigma_hat`` instead of running its own one-sample law on
        ``x`` (:mod:`companion.control.l1`, "Filtered, delayed measurements")."""
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (NX,) or not np.isfinite(x).all():
            self._tick += 1
            z = np.zeros(NU)
            return ControlResult(z, self.tau_b.copy(), z, self.l1.sigma_hat.copy(), False,
                                 "non-finite state", 0.0,
                                 f=np.zeros(self.nmpc.nu) if self.thrust_level else None)
        filtered = disturbance is not None
        if self.use_l1:
            tau_l1, sigma_hat = self.l1.adopt(disturbance) if filtered else self.l1.update(x)
        else:
            tau_l1, sigma_hat = np.zeros(NU), np.zeros(NU)
        solve_ms, solved = 0.0, False
        p = None
        if self._tick % self.config.nmpc_every == 0 and self._prep is not None:
            p = self._compiled_params(t, x)
        if p is not None:
            r = self.nmpc.solve_params(t, p)
            self.compiled_ms = self._prep_ms + self.nmpc.backend.compiled_ms
            solve_ms, solved = r.solve_ms, True
            self._take(r, t)
        elif self._tick % self.config.nmpc_every == 0:
            ts = t + self._node_offsets
            sampled = self._sample(ts)
            psi_c, jumped = continuous_heading(float(x[5]), self._psi_prev, float(sampled[3][0]),
                                               self.config.yaw.hysteresis)
            if jumped:
                # re-anchored by 2 pi: the stored plan is on the other branch; start cold
                self.nmpc.reset()
                self.reanchored += 1
            self._psi_prev = psi_c
            x0 = x.copy()
            x0[5] = psi_c
            x_ref, tau_ref = self._reference(ts, psi_c, sampled)
            r = self.nmpc.solve(t, x0, x_ref, tau_ref)
            self.compiled_ms = getattr(self.nmpc.backend, "compiled_ms", 0.0)
            solve_ms, solved = r.solve_ms, True
            self._take(r, t)
        self._tick += 1
        if self.thrust_level:
            return self._thrust_tick(x, tau_l1, sigma_hat, solve_ms, solved, filtered)
        tau = np.minimum(np.maximum(self.tau_b + tau_l1, self._neg_tau_max), self.tau_max)  # clip
        ok = self._ok
        if not np.isfinite(tau).all():
            tau, ok = np.zeros(NU), False
        if self.use_l1 and not filtered:
            self.l1.propagate(x, tau)
        return ControlResult(tau, self.tau_b.copy(), tau_l1, sigma_hat, ok,
                             self._status, solve_ms, solved)


    def _take(self, r, t: float) -> None:
        """The solve's input as tau_b (f_b), or the safe action when it failed (module doc)."""
        self._ok, self._status = r.ok, r.status
        if r.ok:
            u = r.tau if r.f is None else r.f
        else:
            fb = self.nmpc.fallback(t)
            u = np.zeros(self.nmpc.nu) if fb is None else fb
        if self.thrust_level:
            # a fallback plan may predate new bounds (clip, without np.clip's overhead)
            self.f_b = self.nmpc.clip_input(u)
            self.tau_b = self.B @ self.f_b
        else:
            self.tau_b = u

    def _thrust_tick(self, x: np.ndarray, tau_l1: np.ndarray, sigma_hat: np.ndarray,
                     solve_ms: float, solved: bool, filtered: bool) -> ControlResult:
        """Thrust-level tail of a tick (module doc): f within the bounds, tau = B f."""
        alloc = self.allocator
        ok = self._ok
        g = alloc.pseudo_inverse @ tau_l1 if self.use_l1 else None
        f = self.f_b + g if g is not None else self.f_b.copy()
        if np.maximum(alloc.lower - f, f - alloc.upper).max() > 0.0:
            f = np.clip(self.f_b, alloc.lower, alloc.upper)
            if g is not None and np.isfinite(g).all():
                # the plan first: the L1's share scaled into the slack the plan leaves (clipped
                # again: shares below scale_within's 1e-12 cut, as a failed one's, stay out)
                k = scale_within(f, g, alloc.lower, alloc.upper)
                f = np.minimum(np.maximum(f + k * g, alloc.lower), alloc.upper)
        if not np.isfinite(f).all():
            f, ok = np.zeros(self.nmpc.nu), False
        tau = self.B @ f
        if self.use_l1 and not filtered:
            self.l1.propagate(x, tau)
        return ControlResult(tau, self.tau_b.copy(), tau_l1, sigma_hat, ok, self._status,
                             solve_ms, solved, f=f)


def feedforward_function(vehicle: Vehicle, nmpc: NMPCConfig):
    """tau_ff along the horizon: the inverse dynamics mapped over the N nodes; on the fast path
    compiled and cached like the QP data (:func:`companion.codegen.compiled`)."""
    fn = inverse_dynamics(vehicle).map(nmpc.N)
    if nmpc.solver == "rti":
        fn, _ = compiled(fn)
    return fn


#: layout of the trajectory coefficients that :func:`reference_function` reads
#: (:meth:`_AxesState.coefficients`)
_COEFF_AXES = ("omega", "offset", "rate", "is_sin", "k_p", "k_v", "k_a", "origin",
               "ap_p0", "ap_d")                                                  # 3 each
_COEFF_YAW = ("heading", "psi_offset", "psi_rate", "psi_amp", "psi_omega", "psi_is_sin",
              "psi_k_v", "psi_k_a", "t_end", "has_approach", "t_approach", "ap_psi0", "ap_turn",
              "ap_yaw_offset")
N_COEFFS = 3 * len(_COEFF_AXES) + len(_COEFF_YAW)


def _wrap_sx(a):
    """:func:`companion.mission.reference.wrap_pi` on CasADi symbols (same arithmetic but for
    exact ties, a / 2 pi = k + 1/2, which round up here and to even there)."""
    import casadi as ca
    return a - 2.0 * math.pi * ca.floor(a / (2.0 * math.pi) + 0.5)   # ties: np.round is even


def _trajectory_sx(t_nodes, cf):
    """The reference :class:`_AxesState` evaluates, in CasADi: at the times ``t_nodes`` (m, 1),
    from the coefficient vector ``cf`` (:meth:`_AxesState.coefficients`), the earth-frame
    (P, V, A) (m, 3) and the yaw (psi_R, r, r') (m, 1), the same arithmetic in the same order."""
    import casadi as ca

    m = t_nodes.shape[0]
    ax = {k: cf[3 * i: 3 * i + 3].T for i, k in enumerate(_COEFF_AXES)}      # (1, 3) rows
    yw = {k: cf[3 * len(_COEFF_AXES) + i] for i, k in enumerate(_COEFF_YAW)}
    has_ap, T_ap = yw["has_approach"], yw["t_approach"]
    ts = ca.if_else(has_ap, ca.fmax(t_nodes - T_ap, 0.0), t_nodes)   # the inner reference's time
    tt = ca.fmin(ts, yw["t_end"])
    tc = ca.repmat(tt, 1, 3)
    wt = ca.repmat(ax["omega"], m, 1) * tc
    sn, cs = ca.sin(wt), ca.cos(wt)
    is_sin = ca.repmat(ax["is_sin"], m, 1)
    fp = ca.if_else(is_sin, sn, cs)
    fv = ca.if_else(is_sin, cs, sn)
    rows = lambda k: ca.repmat(ax[k], m, 1)   # noqa: E731
    P = rows("offset") + rows("rate") * tc + rows("k_p") * fp
    V = rows("rate") + rows("k_v") * fv
    A = rows("k_a") * fp
    ch, sh = ca.cos(yw["heading"]), ca.sin(yw["heading"])

    def rot(q, c, s):   # rotate_z of (m, 3) rows
        return ca.horzcat(c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1], q[:, 2])

    P, V, A = rot(P, ch, sh), rot(V, ch, sh), rot(A, ch, sh)
    P = P + rows("origin")
    pw = yw["psi_omega"] * tt
    ps, pc = ca.sin(pw), ca.cos(pw)
    psin = yw["psi_is_sin"]
    psi_r = (yw["psi_offset"] + yw["psi_rate"] * tt
             + yw["psi_amp"] * ca.if_else(psin, ps, pc)) + yw["heading"]
    r = yw["psi_rate"] + yw["psi_k_v"] * ca.if_else(psin, pc, ps)
    rd = yw["psi_k_a"] * ca.if_else(psin, ps, pc)
    after = ts > yw["t_end"]
    V = ca.if_else(ca.repmat(after, 1, 3), 0.0, V)
    A = ca.if_else(ca.repmat(after, 1, 3), 0.0, A)
    r, rd = ca.if_else(after, 0.0, r), ca.if_else(after, 0.0, rd)
    # -- the approach's straight leg (Approach.sample, Approach.yaw) --------------------------
    psi_r = psi_r + ca.if_else(has_ap, yw["ap_yaw_offset"], 0.0)
    during = ca.logic_and(has_ap, t_nodes < T_ap)
    u = ca.fmin(ca.fmax(t_nodes / ca.if_else(T_ap > 0.0, T_ap, 1.0), 0.0), 1.0)   # min_jerk
    pos_T = T_ap > 0.0
    sb = ca.if_else(pos_T, u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u), 0.0)
    dsb = ca.if_else(pos_T, 30.0 * u * u * (1.0 - u) ** 2 / T_ap, 0.0)
    ddsb = ca.if_else(pos_T, 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (T_ap * T_ap), 0.0)
    dur3 = ca.repmat(during, 1, 3)
    P = ca.if_else(dur3, rows("ap_p0") + ca.repmat(sb, 1, 3) * rows("ap_d"), P)
    V = ca.if_else(dur3, ca.repmat(dsb, 1, 3) * rows("ap_d"), V)
    A = ca.if_else(dur3, ca.repmat(ddsb, 1, 3) * rows("ap_d"), A)
    turn = yw["ap_turn"]
    psi_r = ca.if_else(during, yw["ap_psi0"] + sb * turn, psi_r)
    r = ca.if_else(during, dsb * turn, r)
    rd = ca.if_else(during, ddsb * turn, rd)
    return P, V, A, psi_r, r, rd


def _body_reference_sx(P, V, A, psi, r, rd):
    """:func:`companion.mission.reference.body_reference` in CasADi, on (m, 3) and (m, 1)
    columns: X_R (12, m) and nu_dot_R (6, m)."""
    import casadi as ca

    c, s_ = ca.cos(-psi), ca.sin(-psi)
    u_b = c * V[:, 0] - s_ * V[:, 1]
    v_b = s_ * V[:, 0] + c * V[:, 1]
    a_u = c * A[:, 0] - s_ * A[:, 1]
    a_v = s_ * A[:, 0] + c * A[:, 1]
    z = ca.SX.zeros(P.shape[0], 1)
    XR = ca.horzcat(P, z, z, psi, u_b, v_b, V[:, 2], z, z, r).T
    nu_dot = ca.horzcat(a_u + r * v_b, a_v - r * u_b, A[:, 2], z, z, rd).T
    return XR, nu_dot


#: the times :func:`reference_points_function` evaluates in one call (the tick's report: the
#: reference at the controller's look-ahead time and now)
N_POINTS = 2


def reference_points_function() -> "ca.Function":
    """``Reference.state`` at :data:`N_POINTS` times, compiled: (ts, coefficients) ->
    (X_R (12, m), nu_dot_R (6, m)), the trajectory of :class:`_AxesState` (no yaw governor):
    what the service reports as the reference each tick, without the Python path's calls."""
    import casadi as ca

    ts = ca.SX.sym("ts", N_POINTS)
    cf = ca.SX.sym("coefficients", N_COEFFS)
    XR, nu_dot = _body_reference_sx(*_trajectory_sx(ts, cf))
    return ca.Function("reference_points", [ts, cf], [ca.densify(XR), ca.densify(nu_dot)],
                       ["ts", "coefficients"], ["x_ref", "nu_dot"])


def reference_function(vehicle: Vehicle, config: ControllerConfig, thrusts: int = 0
                       ) -> "ca.Function":
    """Everything a solving tick does before the QP, in one compiled function::

        (t, coefficients, x (12), psi_prev, has_prev, u_prev (nu)[, pinv (n, 6)])
            -> (params = [x0, vec(X_R), vec(u_R), u_prev], jumped)

    The same arithmetic as the Python path, to rounding: the trajectory sampled at the NMPC's
    nodes (:class:`_AxesState`, from the coefficient vector of :meth:`_AxesState.coefficients`),
    the measured yaw as a continuous heading (:func:`continuous_heading`; ``jumped`` = 1 when
    it was re-anchored: the caller starts cold), x0 = x with that heading, the yaw reference
    governed from it (:func:`govern_yaw`), the level reference
    (:func:`companion.mission.reference.body_reference`), the feed-forward
    (:func:`feedforward_function`, ``input_cost: feedforward``; else zeros) and, with
    ``thrusts`` = n > 0 (thrust-level presets), its minimum-norm thrusts through the
    allocation's pseudo-inverse ``pinv`` (an input: it changes when a thruster fails)."""
    import casadi as ca

    n = config.nmpc
    N = n.N
    SX = ca.SX
    t = SX.sym("t")
    cf = SX.sym("coefficients", N_COEFFS)
    x = SX.sym("x", NX)
    psi_prev, has_prev = SX.sym("psi_prev"), SX.sym("has_prev")
    nu = thrusts or NU
    u_prev = SX.sym("u_prev", nu)
    Pinv = SX.sym("pinv", nu, NU)
    # -- the trajectory at the nodes (_AxesState.sample) ------------------------------------
    t_nodes = t + ca.DM(n.dt * np.arange(N + 1))                               # (N+1, 1)
    P, V, A, psi_r, r, rd = _trajectory_sx(t_nodes, cf)
    # -- the continuous heading (continuous_heading) ---------------------------------------
    h = config.yaw.hysteresis
    psi_m = x[5]
    cont = psi_prev + _wrap_sx(psi_m - psi_prev)
    keep = ca.logic_and(has_prev, ca.fabs(cont - psi_r[0]) <= math.pi + h)
    psi_c = ca.if_else(keep, cont, psi_r[0] + _wrap_sx(psi_m - psi_r[0]))
    jumped = ca.logic_and(ca.logic_not(keep), has_prev)
    x0 = ca.vertcat(x[:5], psi_c, x[6:])
    # -- the yaw governed from it (govern_yaw) ----------------------------------------------
    psi = psi_r
    rate = config.yaw.rate_max
    if rate > 0.0:
        lim = ca.DM(rate * (n.dt * np.arange(N + 1)))
        d = psi - psi_c
        hi, lo = d > lim, d < -lim
        clipped = ca.logic_or(hi, lo)
        psi = ca.if_else(clipped, psi_c + ca.fmin(ca.fmax(d, -lim), lim), psi)
        r = ca.if_else(hi, rate, ca.if_else(lo, -rate, r))
        rd = ca.if_else(clipped, 0.0, rd)
    # -- the level reference (body_reference) and the feed-forward --------------------------
    XR, nu_dot = _body_reference_sx(P, V, A, psi, r, rd)                     # (12 | 6, N+1)
    if n.input_cost == "feedforward":
        UR = inverse_dynamics(vehicle).map(N)(XR[:, :N], nu_dot[:, :N], ca.DM.zeros(3, N))
    else:
        UR = SX.zeros(NU, N)
    ins = [t, cf, x, psi_prev, has_prev, u_prev]
    names = ["t", "coefficients", "x", "psi_prev", "has_prev", "u_prev"]
    if thrusts:
        UR = Pinv @ UR
        ins.append(Pinv)
        names.append("pinv")
    out = ca.densify(ca.vertcat(x0, ca.vec(XR), ca.vec(UR), u_prev))
    return ca.Function("rti_reference", ins, [out, jumped], names, ["params", "jumped"])


def build_controller_code(cfg) -> dict:
    """Generate and compile the NMPC code of a service config ahead of time (cached on disk).

    ``cfg`` names the vehicle file and the controller file and preset (``vehicle``,
    ``controller_file``, ``controller_preset``), as :class:`companion.service.settings.CompanionConfig`
    does, and the allocation's compiled bounded solve; the companion later finds the same code
    in the cache. Returns the build info
    (compiled, cached, compile_s, path); a preset on the full solver has nothing to compile.
    """
    ctrl = load_controller_config(cfg.controller_file, cfg.controller_preset)
    Allocator(load_thrusters(cfg.vehicle))   # its compiled bounded solve, cached beside
    if ctrl.nmpc.solver != "rti":
        return {"solver": ctrl.nmpc.solver, "compiled": False, "cached": False,
                "compile_s": 0.0, "path": "", "note": "nothing to compile for this solver"}
    vehicle = load_vehicle(cfg.vehicle)
    if ctrl.nmpc.inputs == "thrusts":
        alloc = Allocator(load_thrusters(cfg.vehicle))
        backend = RtiBackend(OCP(vehicle, ctrl.nmpc, alloc.B, (alloc.lower, alloc.upper)))
    else:
        backend = RtiBackend(OCP(vehicle, ctrl.nmpc))
    feedforward_function(vehicle, ctrl.nmpc)   # small; cached beside the QP data
    if backend.direct is not None:   # the tick's compiled reference (TrackingController)
        n = backend.ocp.nu if ctrl.nmpc.inputs == "thrusts" else 0
        compiled(reference_function(vehicle, ctrl, n))
        compiled(reference_points_function())
    return {"solver": "rti", **backend.build_info}
