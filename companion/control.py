"""The tracking controller used by the companion loop and the benches: NMPC, optionally + L1.

One :meth:`TrackingController.step` per control tick (``control_dt``)::

    x --> L1 law (sigma_hat, tau_L1)                      [every tick, if use_l1]
      --> NMPC (tau_b)                                    [every nmpc_every ticks; held between]
      --> tau = sat(tau_b + tau_L1)                       [what to apply]
      --> L1 predictor advanced with the applied tau      [anti-windup]

The NMPC solves at its own interval ``nmpc.dt`` (a whole number of ticks): ``tau_b`` is then
held over exactly the interval that the OCP assumes (zero-order hold, eq. 12), and the warm
start shifts by whole intervals. The L1 runs at the tick, because its piecewise-constant law
is biased by ``e^{A_s Ts}`` (see :mod:`companion.l1`) and must sample fast.

A failed or non-converged NMPC solve is never applied: the tick returns ``ok=False`` with the
safe action, the previous plan's input for this time (or zeros when there is none), and the
caller counts it. ``tau`` is always finite and inside the box.

Configuration: :func:`load_controller_config` reads one preset of ``config/controller.yaml``.
"""

from __future__ import annotations

import os
import dataclasses
from dataclasses import dataclass

import numpy as np

from companion.config import ConfigError, read_yaml
from companion.l1 import L1Adaptive, L1Config, parse_l1_config
from companion.model import NU, NX, Vehicle, inverse_dynamics, load_vehicle
from companion.nmpc import (NMPC, OCP, FastCall, NMPCConfig, RtiBackend, compiled,
                            parse_nmpc_config)
from companion.reference import HoldAfter, Reference, Trajectory

__all__ = ["ControllerConfig", "ControlResult", "TrackingController", "load_controller_config",
           "preset_names", "build_controller_code", "feedforward_function", "CONTROLLER_FILE"]

CONTROLLER_FILE = "controller.yaml"


@dataclass(frozen=True)
class ControllerConfig:
    preset: str
    control_dt: float
    nmpc_every: int          # ticks per NMPC solve (nmpc.dt / control_dt)
    nmpc: NMPCConfig
    l1: L1Config
    source: str = ""

    def as_dict(self) -> dict:
        """Plain data for JSON reports."""
        return {"preset": self.preset, "control_dt": self.control_dt,
                "nmpc_every": self.nmpc_every, "nmpc": dataclasses.asdict(self.nmpc),
                "l1": dataclasses.asdict(self.l1), "source": self.source}


def preset_names(path: str | os.PathLike[str] = CONTROLLER_FILE) -> list[str]:
    return read_yaml(path).keys()


def load_controller_config(path: str | os.PathLike[str] = CONTROLLER_FILE,
                           preset: str = "tracking") -> ControllerConfig:
    """One preset of the controller YAML, validated; bad fields give a one-line ConfigError."""
    root = read_yaml(path)
    if preset not in root.data:
        raise ConfigError(f"{root.file}: unknown preset {preset!r} (known: {', '.join(root.keys())})")
    sec = root.section(preset)
    sec.only(["control_dt", "nmpc", "l1"])
    control_dt = sec.number("control_dt", 0.0, 1.0, lo_open=True)
    nmpc = parse_nmpc_config(sec.section("nmpc"))
    every = round(nmpc.dt / control_dt)
    if every < 1 or abs(every * control_dt - nmpc.dt) > 1e-9:
        raise sec.section("nmpc").fail(
            "dt", f"= {nmpc.dt:g}: must be a whole multiple of control_dt = {control_dt:g}")
    l1 = parse_l1_config(sec.section("l1"))
    return ControllerConfig(preset, control_dt, every, nmpc, l1, root.file)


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


class _AxesState:
    """:meth:`Reference.state` of a :class:`Trajectory` (optionally inside a
    :class:`HoldAfter`) for all three axes at once: the same arithmetic as
    :meth:`companion.reference.Axis.derivs`, in the same order, so the numbers are identical,
    without the per-axis Python loop (this runs on every NMPC solve)."""

    def __init__(self, traj: Trajectory, t_end: float | None) -> None:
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
        self.t_end = t_end

    @staticmethod
    def of(ref: Reference) -> "_AxesState | None":
        if type(ref) is Trajectory:
            return _AxesState(ref, None)
        if type(ref) is HoldAfter and type(ref.inner) is Trajectory:
            return _AxesState(ref.inner, float(ref.t_end))
        return None

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tt = t if self.t_end is None else np.minimum(t, self.t_end)
        tc = tt[:, None]
        wt = self.omega * tc
        s, c = np.sin(wt), np.cos(wt)
        fp = np.where(self.is_sin, s, c)          # the function itself
        fv = np.where(self.is_sin, c, s)          # what its derivative is made of
        p = self.offset + self.rate * tc + self.k_p * fp + self.origin
        v = self.rate + self.k_v * fv
        a = self.k_a * fp
        if self.t_end is not None:
            after = (t > self.t_end)[:, None]
            v, a = np.where(after, 0.0, v), np.where(after, 0.0, a)
        n = t.shape[0]
        x = np.zeros((n, NX))
        x[:, 0:3] = p
        x[:, 6:9] = v
        nu_dot = np.zeros((n, NU))
        nu_dot[:, 0:3] = a
        return x, nu_dot


class TrackingController:
    """NMPC (+ L1 when ``use_l1``) tracking ``trajectory`` on the controller's model ``vehicle``."""

    def __init__(self, vehicle: Vehicle, config: ControllerConfig, trajectory: Trajectory,
                 use_l1: bool) -> None:
        self.vehicle = vehicle
        self.config = config
        self.trajectory = trajectory
        self.use_l1 = bool(use_l1)
        self.nmpc = NMPC(vehicle, config.nmpc)
        self.tau_max = np.array(config.nmpc.tau_max)
        self.l1 = L1Adaptive(vehicle, config.l1, config.control_dt, self.tau_max)
        self._tau_id = FastCall(feedforward_function(vehicle, config.nmpc))  # v_c = 0
        self._node_offsets = config.nmpc.dt * np.arange(config.nmpc.N + 1)
        self._ref_for: Reference | None = None
        self._ref_fast: _AxesState | None = None
        self.reset(np.concatenate([trajectory.eta0, np.zeros(6)]))

    def reset(self, x0: np.ndarray) -> None:
        self.nmpc.reset()
        self.l1.reset(x0)
        self._tick = 0
        self.tau_b = np.zeros(NU)
        self._status = "not solved"
        self._ok = True

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference states at the NMPC nodes (N+1, 12) and reference inputs (N, 6)."""
        if self.trajectory is not self._ref_for:
            self._ref_for, self._ref_fast = self.trajectory, _AxesState.of(self.trajectory)
        ts = t + self._node_offsets
        if self._ref_fast is not None:
            x_ref, nu_dot = self._ref_fast.state(ts)
        else:
            x_ref, nu_dot = self.trajectory.state(ts)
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
        return x_ref, tau_ref

    def step(self, t: float, x: np.ndarray) -> ControlResult:
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            self._tick += 1
            z = np.zeros(NU)
            return ControlResult(z, self.tau_b.copy(), z, self.l1.sigma_hat.copy(), False,
                                 "non-finite state", 0.0)
        if self.use_l1:
            tau_l1, sigma_hat = self.l1.update(x)
        else:
            tau_l1, sigma_hat = np.zeros(NU), np.zeros(NU)
        solve_ms, solved = 0.0, False
        if self._tick % self.config.nmpc_every == 0:
            x_ref, tau_ref = self.reference(t)
            r = self.nmpc.solve(t, x, x_ref, tau_ref)
            solve_ms, solved = r.solve_ms, True
            self._ok, self._status = r.ok, r.status
            if r.ok:
                self.tau_b = r.tau
            else:
                fb = self.nmpc.fallback(t)
                self.tau_b = np.zeros(NU) if fb is None else fb
        self._tick += 1
        tau = np.clip(self.tau_b + tau_l1, -self.tau_max, self.tau_max)
        ok = self._ok
        if not np.all(np.isfinite(tau)):
            tau, ok = np.zeros(NU), False
        if self.use_l1:
            self.l1.propagate(x, tau)
        return ControlResult(tau, self.tau_b.copy(), tau_l1, sigma_hat, ok,
                             self._status, solve_ms, solved)


def feedforward_function(vehicle: Vehicle, nmpc: NMPCConfig):
    """tau_ff along the horizon: the inverse dynamics mapped over the N nodes; on the fast path
    compiled and cached like the QP data (:func:`companion.nmpc.compiled`)."""
    fn = inverse_dynamics(vehicle).map(nmpc.N)
    if nmpc.solver == "rti":
        fn, _ = compiled(fn)
    return fn


def build_controller_code(cfg) -> dict:
    """Generate and compile the NMPC code of a service config ahead of time (cached on disk).

    ``cfg`` names the vehicle file and the controller file and preset (``vehicle``,
    ``controller_file``, ``controller_preset``), as :class:`companion.settings.CompanionConfig`
    does; the companion later finds the same code in the cache. Returns the build info
    (compiled, cached, compile_s, path); a preset on the full solver has nothing to compile.
    """
    ctrl = load_controller_config(cfg.controller_file, cfg.controller_preset)
    if ctrl.nmpc.solver != "rti":
        return {"solver": ctrl.nmpc.solver, "compiled": False, "cached": False,
                "compile_s": 0.0, "path": "", "note": "nothing to compile for this solver"}
    vehicle = load_vehicle(cfg.vehicle)
    backend = RtiBackend(OCP(vehicle, ctrl.nmpc))
    feedforward_function(vehicle, ctrl.nmpc)   # small; cached beside the QP data
    return {"solver": "rti", **backend.build_info}
