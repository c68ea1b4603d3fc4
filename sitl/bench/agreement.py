"""``rov-bench agreement``: the campaign's fast loop against the real service in lockstep (issue 22.1).

Each :class:`Condition` is flown twice:

- through the campaign, :func:`sitl.campaign.sim.fly` of the :class:`~sitl.campaign.spec.RunSpec`
  :func:`run_spec` builds (the companion's defaults: its preset, L1, rate, filter and delay
  compensation, battery voltage, ``max_failed_solves`` and ``limits.max_tilt``; no model error,
  the trajectory's own heading, the motor dead from the start);
- through the service: the real :class:`~companion.service.companion.Companion` (default
  config/companion.yaml but the trajectory) against the emulator in lockstep
  (:func:`sitl.harness.lockstep.flight`), set up by :func:`lockstep_setup`.

What each :class:`~sitl.campaign.spec.RunSpec` field is in lockstep:

===================== ==================================================================================
RunSpec               lockstep
===================== ==================================================================================
trajectory            the companion's ``mission.trajectory`` (relative placement: its t = 0 point at the
                      engage pose, which starts at :data:`START_DEPTH_M`, deep enough for it)
sensors               ``Emulator(sensors=)``: the same profile of config/sitl.yaml
delay_s               ``Emulator(link_latency_s=)`` = the profile's one-way latency + ``delay_s``: streamed
                      telemetry, TIMESYNC answers and commands, in simulated time (the profile's
                      telemetry and command latencies must be equal; its jitter stays)
current_speed/dir     ``Emulator(scenario=Condition(kind="current", velocity=(vN, vE, 0)))``, switched on
                      at the mission's first tick (:meth:`sitl.world.plant.Plant.set_condition`): before
                      engage the vehicle waits at rest, as the campaign's starts at rest
failed_thruster       ``Emulator(fail_thruster=[(motor, 0, "zero")])``: no thrust whatever it is sent
failure_t_s           0 only (dead from boot; neutral until engage, so dead from the mission's start)
battery_v             the emulator's pack held at that voltage (no sag, no drain:
                      :func:`held_battery`), which the companion reads and allocates at
rate_hz, estimator,   the companion's own config (the RunSpec takes them from it: :func:`run_spec`)
preset, controller
heading_deg           NaN only: the trajectory's own (a start heading turns a relative mission in
                      lockstep but not the campaign's absolute reference)
model_error           0 only: the emulator's truth plant is the nominal vehicle
noise_seed            ``Emulator(seed=)`` (other random streams: equal in distribution, not in draws)
===================== ==================================================================================

One difference remains by construction: the campaign starts at the trajectory's ``eta0``, off its
reference (sine 1.7 m, helix 1.7 m), while the service places a relative mission at the engage
pose (no initial error). Both transients are excluded from the judgement (``transient_s``).

Judged the same way (:func:`judge`): ``passed`` = no release (the companion's causes, in
lockstep any transition out of ACTIVE during the flight) and no true position error above
:data:`RELEASE_ERROR_M` at or after :data:`TRANSIENT_S` of the mission; ``error`` = the mean true
position error (truth against the reference at the same instant) from :data:`TRANSIENT_S` to the
end. They agree (:func:`agree`) when both pass or both fail and
``|e_sim - e_lockstep| <= max(0.1 e_lockstep, 0.05 m)``.

Output: a table (one line per condition), ``--json FILE``; exit status 1 when a condition
disagrees. ``--quick`` flies :data:`QUICK` (10 s flights), the CI subset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from companion.ui import cliargs
from sitl.bench import json_safe, quiet_logs
from sitl.campaign.spec import RELEASE_ERROR_M, TRANSIENT_S

__all__ = ["HELP", "Condition", "CONDITIONS", "QUICK", "Verdict", "run_spec", "lockstep_setup",
           "held_battery", "judge", "agree", "fly_sim", "fly_lockstep", "compare", "table",
           "add_arguments", "run", "RELEASE_ERROR_M", "TRANSIENT_S", "START_DEPTH_M"]

HELP = ("the campaign's fast loop against the real companion in lockstep on the same conditions "
        "(delays off the tick, sine and helix, ideal and realistic sensors, currents to 0.8 m/s, a "
        "dead motor): same pass / fail and error after the transient within 10 %% or 5 cm")

#: the agreement tolerance on the mean error after the transient: relative, absolute (m)
REL_TOL, ABS_TOL = 0.10, 0.05
#: where each mission starts in lockstep (m deep): the sine's 10 m up and down, the helix's 20 m climb
START_DEPTH_M = {"sine": 12.0, "helix": 25.0}
FULL_S, QUICK_S = 30.0, 10.0
#: simulated s allowed for boot (STANDBY) and for the mission to start after the pilot engages
BOOT_S, ENGAGE_S = 30.0, 10.0


@dataclass(frozen=True)
class Condition:
    """One condition flown both ways: mission, sensor profile, extra one-way link delay (ms),
    horizontal current (m/s, towards ``current_deg`` from north), the motor dead from the start
    (0: none), flight length (s) and the seed of the sensor noise."""

    trajectory: str
    sensors: str
    delay_ms: int
    current_m_s: float
    current_deg: float = 0.0
    failed_thruster: int = 0
    duration_s: float = FULL_S
    seed: int = 1

    @property
    def name(self) -> str:
        dead = f", motor {self.failed_thruster} dead" if self.failed_thruster else ""
        return (f"{self.trajectory} {self.sensors} {self.delay_ms} ms {self.current_m_s:g} m/s "
                f"@{self.current_deg:g}{dead}")


def _c(traj: str, sensors: str, delay: int, cur: float, deg: float, motor: int) -> Condition:
    return Condition(traj, sensors, delay, cur, deg, motor)


#: the full set: 22 conditions over delays 0-143 ms each way (all but 0 off the 25 ms grid), both
#: missions and profiles, currents 0-0.8 m/s in eight directions, motor 1 or 5 dead in seven
CONDITIONS: tuple[Condition, ...] = (
    _c("sine", "ideal", 0, 0.0, 0, 0),
    _c("sine", "realistic", 17, 0.2, 45, 0),
    _c("helix", "ideal", 35, 0.4, 90, 0),
    _c("helix", "realistic", 62, 0.0, 0, 1),
    _c("sine", "realistic", 105, 0.3, 200, 0),
    _c("helix", "ideal", 143, 0.1, 300, 0),
    _c("sine", "ideal", 62, 0.6, 135, 0),
    _c("helix", "realistic", 0, 0.8, 30, 0),
    _c("sine", "realistic", 35, 0.0, 0, 5),
    _c("helix", "ideal", 17, 0.5, 250, 5),
    _c("sine", "ideal", 143, 0.8, 315, 0),
    _c("helix", "realistic", 105, 0.2, 180, 1),
    _c("sine", "realistic", 0, 0.4, 270, 1),
    _c("helix", "ideal", 62, 0.7, 60, 0),
    _c("sine", "ideal", 17, 0.1, 10, 5),
    _c("helix", "realistic", 143, 0.3, 120, 0),
    _c("sine", "realistic", 62, 0.8, 90, 5),
    _c("helix", "ideal", 0, 0.6, 330, 1),
    _c("sine", "ideal", 105, 0.5, 160, 0),
    _c("helix", "realistic", 35, 0.0, 0, 0),
    _c("sine", "realistic", 143, 0.2, 240, 0),
    _c("helix", "ideal", 105, 0.8, 200, 5),
)

#: the CI subset (10 s flights): both missions and profiles, delays off the tick, a current of
#: 0.8 m/s and a dead motor, each agreeing in the full bench (the realistic profile's noise and
#: most dead-motor runs do not agree draw for draw: the bench prints them)
QUICK: tuple[Condition, ...] = tuple(dataclasses.replace(c, duration_s=QUICK_S) for c in (
    CONDITIONS[1], CONDITIONS[2], CONDITIONS[10], CONDITIONS[12], CONDITIONS[5]))


# ---------------------------------------------------------------------------------------------
# The two setups
# ---------------------------------------------------------------------------------------------
def _companion_cfg():
    from companion.service.settings import load_companion_config
    return load_companion_config()


def run_spec(c: Condition, index: int = 0):
    """The campaign's :class:`~sitl.campaign.spec.RunSpec` of ``c``: the companion's defaults
    (module doc), no model error, the trajectory's heading, the motor dead from the start."""
    from sitl.campaign.spec import MODEL_PARAMETERS, RunSpec, companion_defaults

    cfg = _companion_cfg()
    d = companion_defaults()
    return RunSpec(index=index, cell=0, seed=0, preset=cfg.controller_preset,
                   controller="l1_nmpc" if cfg.use_l1 else "nmpc", trajectory=c.trajectory,
                   sensors=c.sensors, failed_thruster=int(c.failed_thruster),
                   delay_s=c.delay_ms / 1000.0, current_speed_m_s=float(c.current_m_s),
                   current_direction_deg=float(c.current_deg), model_error=0.0,
                   heading_deg=math.nan, estimator=d["estimator"], rate_hz=d["rate_hz"],
                   battery_v=d["battery_v"], failure_t_s=0.0,
                   model_factors=(1.0,) * len(MODEL_PARAMETERS), noise_seed=int(c.seed),
                   duration_s=float(c.duration_s), release_error_m=RELEASE_ERROR_M,
                   transient_s=TRANSIENT_S, max_failed_solves=int(cfg.max_failed_solves),
                   max_tilt_rad=float(cfg.max_tilt))


def held_battery(sitl_cfg: Any, volts: float) -> Any:
    """``sitl_cfg`` (a SitlConfig) with its pack held at ``volts``: full at that open-circuit
    voltage, no internal resistance, a capacity no flight drains (the campaign's fixed
    ``battery_v``)."""
    from sitl.world.battery import BatteryModel

    return dataclasses.replace(sitl_cfg, battery=BatteryModel(
        full_v=float(volts), empty_v=float(volts) - 1.0, capacity_ah=1e9,
        internal_resistance_ohm=0.0, hotel_current_a=sitl_cfg.battery.hotel_current_a, charge=1.0))


@dataclass(frozen=True)
class LockstepSetup:
    """The emulator's keyword arguments, the companion's config overrides and the current to
    switch on at the mission's start (:func:`lockstep_setup`)."""

    emulator: dict[str, Any]
    overrides: dict[str, Any]
    current: Any                    # sitl.world.disturbances.Condition


def lockstep_setup(c: Condition) -> LockstepSetup:
    """What ``c`` (as :func:`run_spec` flies it) is in lockstep (the module doc's table)."""
    from sitl.campaign.sim import _current, matched_tuning
    from sitl.emulator.core import load_sitl_config, sensor_profile
    from sitl.harness.lockstep import DEEP_START
    from sitl.world.disturbances import Condition as Water

    spec = run_spec(c)
    if spec.model_error != 0.0 or math.isfinite(spec.heading_deg) or spec.failure_t_s != 0.0:
        raise ValueError(f"{c.name}: lockstep flies no model error, the trajectory's heading and a "
                         f"motor dead from the start only")
    sitl_cfg = load_sitl_config()
    prof = sensor_profile(sitl_cfg, spec.sensors)
    if prof.telemetry_latency_s != prof.command_latency_s:
        raise ValueError(f"sensor profile {prof.name}: lockstep's link delay is one value each way; "
                         f"its telemetry and command latencies differ")
    x0 = DEEP_START.copy()
    x0[2] = START_DEPTH_M[spec.trajectory]
    vc = _current(spec)
    water = Water("agreement", "current", vc) if spec.current_speed_m_s > 0 else Water("none")
    emulator: dict[str, Any] = {
        "config": held_battery(sitl_cfg, spec.battery_v), "sensors": spec.sensors,
        "seed": spec.noise_seed, "x0": x0, "scenario": "none",
        "link_latency_s": prof.telemetry_latency_s + spec.delay_s,
        "params": {"FS_PILOT_INPUT": 0}}
    if spec.failed_thruster:
        emulator["fail_thruster"] = [(spec.failed_thruster, 0.0, "zero")]
    # the companion's filter set for the emulated thrusters, as the campaign sets it
    lag = matched_tuning(None, prof).actuator_lag
    return LockstepSetup(emulator, {"trajectory": spec.trajectory, "tuning": {"actuator_lag": lag}}, water)


# ---------------------------------------------------------------------------------------------
# Judging
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Verdict:
    passed: bool
    error_m: float                 # mean true position error after the transient (inf: none / diverged)
    why: str = ""                  # the first failure, "" when passed


def judge(t: np.ndarray, err: np.ndarray, releases: list[tuple[float, str]] | tuple = (), *,
          limit: float = RELEASE_ERROR_M, transient: float = TRANSIENT_S) -> Verdict:
    """``t`` (s of the mission) and the true position error ``err`` at each; ``releases``:
    (time, cause). Passed: no release and no error above ``limit`` at ``t >= transient`` (a
    non-finite error counts as above); error: the mean over ``t >= transient``."""
    t = np.asarray(t, dtype=float)
    err = np.asarray(err, dtype=float)
    after = err[t >= transient - 1e-9]
    mean = float(np.mean(after)) if after.size and np.all(np.isfinite(after)) else math.inf
    whys = [(float(tr), f"release: {cause}") for tr, cause in releases]
    with np.errstate(invalid="ignore"):
        over = np.flatnonzero((t >= transient - 1e-9) & ~(err <= limit))
    if over.size:
        whys.append((float(t[over[0]]), f"error {err[over[0]]:.2f} m > {limit:g} m"))
    if not after.size:
        whys.append((math.inf, "nothing flown after the transient"))
    first = min(whys, default=None)
    return Verdict(first is None, mean, "" if first is None else f"{first[1]} at {first[0]:.2f} s")


def judge_row(row: dict[str, Any]) -> Verdict:
    """:func:`judge` on a campaign row: its releases by the companion's causes (the error rule,
    ``pilot stick input``, is judge's own) and its error after the transient."""
    from companion.safety.causes import Cause

    releases = []
    if row["released"] and row["release_reason"] != Cause.PILOT_STICK_INPUT.value:
        releases.append((row["release_t_s"], row["release_reason"]))
    if row["diverged"]:
        return Verdict(False, math.inf, "diverged")
    mean, mx = row["mean_error_after_transient_m"], row["max_error_after_transient_m"]
    why = [] if not releases else [f"release: {releases[0][1]} at {releases[0][0]:.2f} s"]
    if not mx <= RELEASE_ERROR_M:
        t_err = row["release_t_s"] if row["release_reason"] == Cause.PILOT_STICK_INPUT.value else math.nan
        why.append(f"error {mx:.2f} m > {RELEASE_ERROR_M:g} m" +
                   (f" at {t_err:.2f} s" if math.isfinite(t_err) else ""))
    return Verdict(not why, float(mean), "; ".join(why[:1]))


def agree(sim: Verdict, lockstep: Verdict, *, rel: float = REL_TOL, abs_m: float = ABS_TOL
          ) -> tuple[bool, str]:
    """Same pass / fail, and ``|e_sim - e_lockstep| <= max(rel e_lockstep, abs_m)``; (agrees,
    why not)."""
    if sim.passed != lockstep.passed:
        return False, f"sim {'passed' if sim.passed else 'failed'}, lockstep " \
                      f"{'passed' if lockstep.passed else 'failed'}"
    es, el = sim.error_m, lockstep.error_m
    if not (math.isfinite(es) and math.isfinite(el)):
        return (es == el), ("" if es == el else f"error {es:g} vs {el:g} m")
    tol = max(rel * el, abs_m)
    if abs(es - el) > tol:
        return False, f"|{es:.3f} - {el:.3f}| = {abs(es - el):.3f} m > {tol:.3f} m"
    return True, ""


# ---------------------------------------------------------------------------------------------
# Flying
# ---------------------------------------------------------------------------------------------
def fly_sim(c: Condition) -> dict[str, Any]:
    """The campaign's run of ``c``: its verdict and a few of its row's columns."""
    from sitl.campaign import sim

    t0 = time.monotonic()
    row = sim.fly(run_spec(c))
    v = judge_row(row)
    return {"passed": v.passed, "error_m": v.error_m, "why": v.why,
            "max_error_after_transient_m": row["max_error_after_transient_m"],
            "release_reason": row["release_reason"], "rtt_s": row["rtt_s"],
            "thruster_named": row["thruster_named"], "wall_s": round(time.monotonic() - t0, 2)}


def start_offset(trajectory: str) -> np.ndarray:
    """Where the campaign's run starts from its reference (m, earth frame): the trajectory's
    ``eta0`` less its t = 0 point (sine and helix: 1.7 m)."""
    from companion.mission.reference import load_trajectory

    traj = load_trajectory(trajectory)
    p0 = np.asarray(traj.sample(0.0)[0], dtype=float).ravel()[:3]
    return np.asarray(traj.eta0, dtype=float)[:3] - p0


@contextmanager
def placed_off(offset: np.ndarray) -> Iterator[None]:
    """While the block runs the service places its relative mission ``offset`` (earth frame,
    turned with the engage heading) away from the engage pose, so that the vehicle starts
    ``offset`` off its reference as the campaign's run starts at ``eta0``: the one hook into
    the service (its ``plan_mission`` as companion/service/flight.py calls it, wrapped; the
    mission's checks are those of the unshifted placement). Single-threaded use only."""
    import companion.service.flight as service_flight
    from companion.mission.reference import HoldAfter, Trajectory, rotate_z

    plan_mission = service_flight.plan_mission

    def move(ref: Any) -> Any:
        if isinstance(ref, HoldAfter):           # the mission's duration: hold at its end
            return dataclasses.replace(ref, inner=move(ref.inner))
        if not isinstance(ref, Trajectory):
            raise TypeError(f"placed_off: a {type(ref).__name__} reference cannot be shifted")
        return dataclasses.replace(ref, origin=ref.origin - rotate_z(np.asarray(offset, float),
                                                                     ref.heading))

    def shifted(*args: Any, **kwargs: Any) -> Any:
        plan = plan_mission(*args, **kwargs)
        return dataclasses.replace(plan, reference=move(plan.reference))

    service_flight.plan_mission = shifted
    try:
        yield
    finally:
        service_flight.plan_mission = plan_mission


def lift_solver_budget(companion: Any) -> None:
    """The prepared companion's NMPC with the campaign's solver budget
    (:data:`sitl.campaign.sim.SOLVER_BUDGET_S`): iteration counts, not the machine's load,
    decide every solve, as in :func:`sitl.campaign.sim.controller_config`. The budget is read
    at each solve (``OCP.cfg.max_cpu_time``); nothing is rebuilt."""
    from sitl.campaign.sim import SOLVER_BUDGET_S

    nmpc = companion.controller.nmpc
    for holder in (nmpc, nmpc.ocp):
        holder.cfg = dataclasses.replace(holder.cfg, max_cpu_time=SOLVER_BUDGET_S)


def fly_lockstep(c: Condition) -> dict[str, Any]:
    """``c`` through the service: boot to STANDBY, the pilot arms and selects GUIDED, the
    mission starts (the current switched on), ``duration_s`` of mission flown; every tick's true
    error against the reference at its instant, every release (transition out of ACTIVE)."""
    from companion.safety.supervisor import Mode
    from companion.vehicle.ardusub import GUIDED
    from sitl.harness.lockstep import flight

    t_wall = time.monotonic()
    setup = lockstep_setup(c)
    ts: list[float] = []
    errs: list[float] = []
    releases: list[tuple[float, str]] = []
    rtts: list[float] = []
    notes: list[str] = []
    with placed_off(start_offset(c.trajectory)), \
            flight(emulator=setup.emulator, **setup.overrides) as f:
        lift_solver_budget(f.companion)
        f.run_until(lambda r: r.mode is Mode.STANDBY, BOOT_S)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        sup = f.companion.supervisor
        rep = f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, ENGAGE_S)
        t0 = f.emu.time
        seed = int(c.seed)
        f.emu.call(lambda e: e.plant.set_condition(setup.current, seed))
        seen = len(sup.transitions)
        n = int(round(c.duration_s / f.period))
        for k in range(n + 1):
            if k:
                rep = f.step()
            now = f.emu.time
            for a, b, why in sup.transitions[seen:]:
                if a is Mode.ACTIVE and b is not Mode.ACTIVE:
                    releases.append((now - t0, str(why)))
            seen = len(sup.transitions)
            if rep.mode is Mode.ACTIVE and rep.p_ref_now is not None:
                truth = f.emu.snapshot().x
                ts.append(now - t0)
                errs.append(float(np.linalg.norm(truth[:3] - rep.p_ref_now)))
                if rep.rtt_ms is not None:
                    rtts.append(float(rep.rtt_ms))
            if k % round(1.0 / f.period) == 0:     # what the GCS is sent is not read
                f.gcs.drain()
                if f.topside is not None:
                    f.topside.drain()
        health = f.companion.flight.health
        named = list(health.failures) if health is not None else []
    v = judge(np.array(ts), np.array(errs), releases)
    return {"passed": v.passed, "error_m": v.error_m, "why": v.why,
            "max_error_after_transient_m": float(max((e for t, e in zip(ts, errs)
                                                      if t >= TRANSIENT_S - 1e-9), default=math.nan)),
            "releases": [{"t_s": round(t, 3), "cause": w} for t, w in releases],
            "rtt_ms_median": float(np.median(rtts)) if rtts else None,
            "thruster_named": int(named[0].motor) if named else 0,
            "notes": notes, "wall_s": round(time.monotonic() - t_wall, 2)}


def sim_spread(c: Condition, seeds: int) -> dict[str, Any] | None:
    """The campaign's run of ``c`` over noise seeds ``seed + 1 .. seed + seeds`` (a diagnostic,
    not part of the rule: how much the verdict and the error depend on the sensor noise's
    draws, which the two loops cannot share); None for no seeds."""
    if seeds <= 0:
        return None
    runs = [fly_sim(dataclasses.replace(c, seed=c.seed + k)) for k in range(1, seeds + 1)]
    errs = [r["error_m"] for r in runs]
    return {"seeds": seeds, "passed": sum(r["passed"] for r in runs),
            "error_min_m": float(min(errs)), "error_max_m": float(max(errs))}


def compare(c: Condition, spread: int = 0) -> dict[str, Any]:
    """Fly ``c`` both ways; the JSON object of one condition (``spread``: :func:`sim_spread`)."""
    s = fly_sim(c)
    lk = fly_lockstep(c)
    ok, why = agree(Verdict(s["passed"], s["error_m"]), Verdict(lk["passed"], lk["error_m"]))
    return {"name": c.name, "condition": dataclasses.asdict(c), "sim": s, "lockstep": lk,
            "agree": ok, "disagreement": why, "sim_spread": sim_spread(c, spread)}


# ---------------------------------------------------------------------------------------------
# Output and command line
# ---------------------------------------------------------------------------------------------
def _e(v: float) -> str:
    return f"{v:.3f}" if math.isfinite(v) else "-"


def _spread(sp: dict[str, Any] | None) -> str:
    if not sp:
        return "-"
    return f"{sp['passed']}/{sp['seeds']}, {_e(sp['error_min_m'])}-{_e(sp['error_max_m'])}"


def table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'#':>2s} {'condition':<44s} {'sim':>4s} {'e sim m':>8s} {'lock':>4s} {'e lock m':>8s} "
            f"{'agree':>5s} {'sim seeds: pass, e m':>20s}  why")
    lines = [head, "-" * len(head)]
    for i, r in enumerate(rows):
        s, lk = r["sim"], r["lockstep"]
        why = r["disagreement"] or "; ".join(w for w in (s["why"] and f"sim {s['why']}",
                                                          lk["why"] and f"lockstep {lk['why']}") if w)
        lines.append(f"{i:>2d} {r['name']:<44s} {'pass' if s['passed'] else 'FAIL':>4s} "
                     f"{_e(s['error_m']):>8s} {'pass' if lk['passed'] else 'FAIL':>4s} "
                     f"{_e(lk['error_m']):>8s} {'yes' if r['agree'] else 'NO':>5s} "
                     f"{_spread(r.get('sim_spread')):>20s}  {why or '-'}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=cliargs.output_file, default=None, metavar="FILE",
                   help="also write the results here as JSON")
    p.add_argument("--quick", action="store_true",
                   help=f"the CI subset: {len(QUICK)} conditions of {QUICK_S:g} s "
                        f"(default: all {len(CONDITIONS)} of {FULL_S:g} s)")
    p.add_argument("--only", type=cliargs.int_in(0, len(CONDITIONS) - 1, "a condition number"),
                   nargs="+", default=None, metavar="N",
                   help=f"fly only these conditions of the full set (0-{len(CONDITIONS) - 1})")
    p.add_argument("--spread", type=cliargs.int_in(0, 20, "a number of seeds"), default=None,
                   metavar="N", help="also fly each condition's campaign run over N other noise "
                                     "seeds (a diagnostic column; default 4, --quick 0)")
    p.add_argument("--duration", type=cliargs.float_in(TRANSIENT_S + 1.0, 600.0), default=None,
                   metavar="S", help=f"simulated s per flight, in [{TRANSIENT_S + 1:g}, 600] "
                                     f"(default {FULL_S:g}; --quick {QUICK_S:g})")


def run(args: argparse.Namespace) -> int:
    with quiet_logs():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    if args.quick and args.only is not None:
        from companion.config import ConfigError
        raise ConfigError("--quick and --only exclude each other (--only picks from the full set)")
    conds = list(QUICK) if args.quick else (
        [CONDITIONS[i] for i in dict.fromkeys(args.only)] if args.only is not None else list(CONDITIONS))
    if args.duration is not None:
        conds = [dataclasses.replace(c, duration_s=float(args.duration)) for c in conds]
    print(f"rov-bench agreement: {len(conds)} conditions, each through sim.fly and the service in "
          f"lockstep; passed: no release, no error above {RELEASE_ERROR_M:g} m after "
          f"{TRANSIENT_S:g} s; agree: same verdict, mean error after {TRANSIENT_S:g} s within "
          f"max({REL_TOL * 100:g} %, {ABS_TOL * 100:g} cm)", flush=True)
    spread = args.spread if args.spread is not None else (0 if args.quick else 4)
    t0 = time.monotonic()
    rows = []
    for c in conds:
        r = compare(c, spread)
        rows.append(r)
        print(f"  {c.name}: sim {_e(r['sim']['error_m'])} m {'pass' if r['sim']['passed'] else 'FAIL'} "
              f"({r['sim']['wall_s']:.0f} s), lockstep {_e(r['lockstep']['error_m'])} m "
              f"{'pass' if r['lockstep']['passed'] else 'FAIL'} ({r['lockstep']['wall_s']:.0f} s): "
              f"{'agree' if r['agree'] else 'DISAGREE ' + r['disagreement']}", flush=True)
    wall = time.monotonic() - t0
    n_ok = sum(r["agree"] for r in rows)
    print()
    print(table(rows))
    print(f"\n{n_ok} of {len(rows)} agree; {wall:.0f} s wall "
          f"(sim {sum(r['sim']['wall_s'] for r in rows):.0f} s, "
          f"lockstep {sum(r['lockstep']['wall_s'] for r in rows):.0f} s)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_safe({
            "conditions": rows, "agree": n_ok, "total": len(rows), "quick": bool(args.quick),
            "release_error_m": RELEASE_ERROR_M, "transient_s": TRANSIENT_S,
            "rel_tol": REL_TOL, "abs_tol_m": ABS_TOL, "wall_s": round(wall, 1)}), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if n_ok == len(rows) else 1
