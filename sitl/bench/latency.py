"""``rov-bench latency``: the companion against the emulator over a slow, lossy link (issue 14).

Each cell flies the companion against the emulator in lockstep (:func:`sitl.link_faults.proxy.proxied_flight`:
simulated time only, deterministic for a seed, faster than real time) with

- the ``realistic`` sensor profile (DVL-like position fixes, noise, thruster lag) whose one-way
  link delay of streamed telemetry and of commands is replaced by the cell's delay
  (``Emulator(link_latency_s=)``; the profile's jitter stays),
- a :class:`sitl.link_faults.proxy.FaultProxy` losing ``--loss`` (default 10 %) of the frames both ways
  (seeded; with no added delay it needs no wall time, so lockstep stays deterministic),
- the ``current`` condition of ``config/scenarios/conditions.yaml``, the mission (``sine`` or
  ``helix``, :data:`TRAJECTORIES`) placed relative to the engage pose, the vehicle starting deep
  enough for it (:data:`START_DEPTH_M`, else :data:`sitl.harness.lockstep.DEEP_START`),
- the companion with or without delay compensation: ``compensate_delay=True`` and
  ``state_filter="kalman"`` versus ``compensate_delay=False`` and ``state_filter="none"``.

The delays (:data:`DELAYS_MS`) are not whole 50 ms ticks but for 0: the companion's TIMESYNC
round trip, which its delay compensation uses, must be the link's there too (issue 22; the
harness reads the link after every physics step, :func:`sitl.harness.lockstep.advance_reading`).

The pilot (the bench's GCS, system 250) arms and selects GUIDED; after every release it waits
:data:`SETTLE_S`, clears the failsafe (another mode, arming again if ArduSub disarmed) and
engages again, so that a cell counts every release in its flight, not only the first. The
flight is ``--flight`` simulated seconds from the first engage. While ACTIVE, each tick records
the true position error (the emulator's state against the companion's reference) and the error
the companion believes (its estimate against the same reference).

Judged as the campaign judges a run (sitl/campaign/spec.py: ``release_error_m`` 1 m after
``transient_s`` 5 s, its defaults, :data:`RELEASE_ERROR_M`, :data:`TRANSIENT_S`): a true error
above 1 m at least 5 s after the mission started (after each engage: every engage starts the
mission from the vehicle's pose) is where the pilot would take over, an ``error_failures``; a
cell ``failed`` if it had a release or such an error (``failure``: the first, and its time).

The companion keeps config/companion.yaml's guards: above ``link.max_rtt`` (a round trip)
it refuses to engage (``engage_refusals``) and releases; ``--max-rtt`` moves that guard for a
run that wants the error beyond it.

Output: a table, ``--json FILE`` (``{"cells": [...]}``, one cell per delay x compensation with
:data:`CELL_KEYS` and extras) and ``--png FILE`` (error vs delay, one line per compensation;
default next to the JSON). Numbers only: no thresholds are asserted here.

Reproducible: two runs of a cell give the same numbers, with one exception that lockstep does
not remove: the realtime preset's cold-start solve has a wall-clock budget, which a loaded
machine can cut (``solves_cut_by_time_budget`` counts such ticks).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from companion.ui import cliargs
from sitl.bench import json_safe, quiet_logs
from sitl.campaign.spec import RELEASE_ERROR_M, TRANSIENT_S

__all__ = ["HELP", "CellSpec", "run_cell", "cells_for", "error_failures", "write_json", "write_png",
           "CELL_KEYS", "DELAYS_MS", "QUICK_DELAYS_MS", "TRAJECTORIES", "RELEASE_ERROR_M",
           "TRANSIENT_S", "add_arguments", "run"]

HELP = ("companion vs the emulator in lockstep over link delays 0-143 ms each way (off the 50 ms "
        "tick) with frame loss, realistic sensors, the sine and the helix in the current: error, "
        "the campaign's 1 m rule and releases with / without delay compensation; table, JSON, PNG")

#: one-way delays of the full grid and of --quick (ms): off the 50 ms tick but for 0
DELAYS_MS = (0, 35, 70, 105, 143)
QUICK_DELAYS_MS = (35, 143)
#: the missions flown (config/scenarios/trajectories.yaml), each at every delay
TRAJECTORIES = ("sine", "helix")
FULL_FLIGHT_S, QUICK_FLIGHT_S = 60.0, 15.0
#: the depth (m) each mission starts at: the sine's 10 m up and down fits below
#: sitl.harness.lockstep.DEEP_START's 12 m; the helix climbs 20 m from its start (z = 10 cos(0.1 t)),
#: which the companion refuses above 20.5 m (the surface + limits.margin 0.5 m)
START_DEPTH_M = {"sine": 12.0, "helix": 25.0}
SENSORS = "realistic"
SCENARIO = "current"
LOSS = 0.1
#: the keys every cell of the JSON has (issue 14, item 5); extras follow them
CELL_KEYS = ("delay_ms", "loss", "sensors", "compensation", "mean_error_m", "max_error_m", "releases",
             "trajectory", "error_failures", "failed")
#: simulated s the pilot waits after a release before clearing the failsafe and engaging again
SETTLE_S = 2.0
#: simulated s the pilot waits after an action for the companion's mode to change before the
#: next one: the companion sees the vehicle's mode and armed state in its 1 Hz HEARTBEAT, some of
#: which the link loses
ACTION_WAIT_S = 3.0
#: simulated s allowed for the link and preflight, and for the first engage
BOOT_S, FIRST_ENGAGE_S = 30.0, 20.0


@dataclass(frozen=True)
class CellSpec:
    """One cell: the link delay (each way), compensation on or off, the mission and the flight.

    ``overrides``: further companion config overrides as (field, value) pairs (e.g. a
    ``controller_file``); the compensation's own two fields and the trajectory cannot be
    overridden here.
    """

    delay_ms: int
    compensation: bool
    loss: float = LOSS
    flight_s: float = FULL_FLIGHT_S
    seed: int = 0
    sensors: str = SENSORS
    scenario: str = SCENARIO
    overrides: tuple[tuple[str, Any], ...] = ()
    trajectory: str = TRAJECTORIES[0]

    @property
    def name(self) -> str:
        return f"{self.trajectory}, {self.delay_ms} ms, {'compensated' if self.compensation else 'plain'}"


def companion_overrides(compensation: bool, trajectory: str = TRAJECTORIES[0]) -> dict[str, Any]:
    """The companion config overrides of a cell (``companion.service.settings`` fields)."""
    return {"compensate_delay": bool(compensation),
            "state_filter": "kalman" if compensation else "none", "trajectory": trajectory}


def cells_for(delays_ms: list[int] | tuple[int, ...], *, loss: float = LOSS,
              flight_s: float = FULL_FLIGHT_S, seed: int = 0,
              overrides: tuple[tuple[str, Any], ...] = (),
              trajectories: tuple[str, ...] = TRAJECTORIES) -> list[CellSpec]:
    """Every trajectory x delay x {without, with} compensation, in that order."""
    return [CellSpec(int(d), comp, loss=loss, flight_s=flight_s, seed=seed, overrides=overrides,
                     trajectory=traj)
            for traj in trajectories for d in delays_ms for comp in (False, True)]


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _round(v: float | None, n: int = 4) -> float | None:
    return None if v is None else round(v, n)


class _Pilot:
    """The bench's pilot: arms, engages, and after a release clears the failsafe and engages again."""

    def __init__(self, f: Any) -> None:
        from sitl.emulator.ardusub import MODES

        self.f = f
        self.guided, self.manual, self.alt_hold = MODES["GUIDED"], MODES["MANUAL"], MODES["ALT_HOLD"]
        self.released_at = -math.inf
        self.last_action = -math.inf
        self.mode_at_action: Any = None
        self.actions = 0

    def act(self, mode: Any, snap: Any) -> None:
        """One action when the companion is in STANDBY or FAILSAFE, :data:`SETTLE_S` after a
        release, and its mode changed since the last action or :data:`ACTION_WAIT_S` passed."""
        from companion.safety.supervisor import Mode

        now = self.f.emu.time
        if mode not in (Mode.STANDBY, Mode.FAILSAFE) or now - self.released_at < SETTLE_S:
            return
        if mode is self.mode_at_action and now - self.last_action < ACTION_WAIT_S:
            return
        self.last_action, self.mode_at_action = now, mode
        self.actions += 1
        gcs = self.f.gcs
        if mode is Mode.FAILSAFE:             # a mode the companion did not select clears it
            gcs.set_mode(self.alt_hold if snap.mode != self.alt_hold else self.manual)
        elif snap.mode == self.guided:        # a refused engage: leave GUIDED, select it again
            gcs.set_mode(self.alt_hold)
        else:                                 # armed and GUIDED reach the companion together
            if not snap.armed:
                gcs.arm()
            gcs.set_mode(self.guided)


class _Refusals(logging.Handler):
    """Counts the supervisor's ``engage refused: WHY`` lines (one per reason in a row)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.reasons: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("engage refused: "):
            why = msg[len("engage refused: "):]
            self.reasons[why] = self.reasons.get(why, 0) + 1


@contextmanager
def _refusals() -> Iterator[_Refusals]:
    """A :class:`_Refusals` on ``companion.safety.supervisor`` while the block runs; a logger quieter
    than WARNING is opened for it alone (not passed on to the console)."""
    lg = logging.getLogger("companion.safety.supervisor")
    h = _Refusals()
    level, propagate = lg.level, lg.propagate
    lg.addHandler(h)
    if lg.getEffectiveLevel() > logging.WARNING:
        lg.setLevel(logging.WARNING)
        lg.propagate = False
    try:
        yield h
    finally:
        lg.removeHandler(h)
        lg.setLevel(level)
        lg.propagate = propagate


def _open_link(f: Any, timeout: float = 10.0) -> None:
    """Open the companion's link before its first tick and wait (bounded, wall clock) until the
    emulator has greeted it through the proxy: the companion then reads the same bytes at every
    tick in every run (opened inside a tick, the greeting races that tick's read). The flight's
    sync counts every byte queued for it (``Peer.bytes_written``), routed frames included."""
    f.companion.link.open()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sess = f.proxy.session
        name = None if sess is None else sess.upstream_name
        peer = None if name is None else f.emu.call(
            lambda e, name=name: next((p for p in e.server.peers() if p.name == name), None))
        if peer is not None:
            f.sync()
            return
        time.sleep(0.005)   # a connection being accepted by two threads (bench, not a test)
    raise RuntimeError(f"the companion's link did not reach the emulator within {timeout:g} s")


def error_failures(samples: list[tuple[float, float, float]], *, limit: float = RELEASE_ERROR_M,
                   transient: float = TRANSIENT_S) -> list[tuple[float, float]]:
    """The campaign's error rule on a flight's ticks: ``samples`` are (time, when that tick's
    engagement started its mission, true position error), in time order. Returns (time, error)
    of the first tick of each engagement at least ``transient`` s into its mission with an error
    above ``limit`` (a non-finite error counts as above)."""
    out: list[tuple[float, float]] = []
    failed: set[float] = set()
    for t, start, err in samples:
        if start in failed or t - start < transient - 1e-9 or err <= limit:
            continue
        failed.add(start)
        out.append((t, err))
    return out


def run_cell(spec: CellSpec) -> dict[str, Any]:
    """Fly one cell; returns its JSON object (:data:`CELL_KEYS` first, then extras).

    The flight window is ``flight_s`` from the first tick ACTIVE with a reference (the mission
    started: ``mission_start_s`` after the first engage, the passthrough confirmed).
    ``mean_error_m`` / ``max_error_m``: the true position error over the ticks ACTIVE with a
    reference in the window (None when there was none); ``releases``: transitions out of ACTIVE
    from the first engage to the end of the window (``release_causes``: cause -> count,
    ``release_log``: each with its time after the first engage); ``error_failures``: the
    engagements whose true error went above :data:`RELEASE_ERROR_M` :data:`TRANSIENT_S` or more
    after their mission started (``error_log``: when, how much); ``failed``: a release or an
    error failure (``failure``: the first of them). Deterministic for a given spec, except
    ``wall_s``.
    """
    from companion.safety.supervisor import Mode
    from sitl.link_faults.proxy import DOWN, UP, FaultSpec, proxied_flight

    t_wall = time.monotonic()
    notes: list[str] = []
    true_err: list[float] = []
    est_err: list[float] = []
    ages: list[float] = []
    rtts: list[float] = []
    release_log: list[dict[str, Any]] = []
    judged: list[tuple[float, float, float]] = []   # (t, its engagement's mission start, true error)
    seg_start = math.nan          # when this engagement's mission started (NaN: not yet)
    engages = 0
    pwm_out = 0
    active_ticks = 0
    budget_cut = 0
    from sitl.harness.lockstep import DEEP_START

    x0 = DEEP_START.copy()
    x0[2] = START_DEPTH_M[spec.trajectory]
    emulator = {"sensors": spec.sensors, "scenario": spec.scenario, "seed": spec.seed,
                "link_latency_s": spec.delay_ms / 1000.0, "params": {"FS_PILOT_INPUT": 0}, "x0": x0}
    t_engage = t_first = math.nan
    stats: dict[str, dict[str, int]] = {}
    with _refusals() as refused, proxied_flight(emulator=emulator,
                        up=FaultSpec(loss=spec.loss, seed=2 * spec.seed + 1),
                        down=FaultSpec(loss=spec.loss, seed=2 * spec.seed + 2),
                        **{**dict(spec.overrides),
                           **companion_overrides(spec.compensation, spec.trajectory)}) as f:
        sup = f.companion.supervisor
        pilot = _Pilot(f)
        _open_link(f)
        try:
            f.run_until(lambda r: r.mode is Mode.STANDBY, BOOT_S)
        except AssertionError as exc:
            notes.append(f"no STANDBY: {exc}")
        seen = len(sup.transitions)
        t_end = math.inf
        deadline = f.emu.time + FIRST_ENGAGE_S
        period = f.period
        ticks = 0
        while not notes:
            rep = f.step()
            ticks += 1
            now = f.emu.time
            snap = f.emu.snapshot()
            for a, b, why in sup.transitions[seen:]:
                if b is Mode.ACTIVE:
                    engages += 1
                    seg_start = math.nan
                    if not math.isfinite(t_engage):
                        t_engage = now
                elif a is Mode.ACTIVE and now <= t_end + 1e-9:
                    release_log.append({"t_s": round(now - t_engage, 3), "cause": why})
                    pilot.released_at = now
            seen = len(sup.transitions)
            if not math.isfinite(t_first) and rep.mode is Mode.ACTIVE and rep.x_ref is not None:
                t_first, t_end = now, now + spec.flight_s     # the mission started: the window
            if now > t_end + 1e-9:
                break
            if not math.isfinite(t_first) and now >= deadline:
                notes.append(f"no mission started within {FIRST_ENGAGE_S:g} s (mode {rep.mode.value})")
                break
            if rep.pwm is not None and (np.any(rep.pwm < 1100) or np.any(rep.pwm > 1900)):
                pwm_out += 1
            if rep.mode is Mode.ACTIVE and rep.x_ref is not None and rep.x is not None:
                active_ticks += 1
                budget_cut += rep.result is not None and rep.result.status == "time budget"
                # the truth now against the reference now (x_ref is for now + the lookahead)
                err = float(np.linalg.norm(snap.x[:3] - rep.p_ref_now))
                true_err.append(err)
                if not math.isfinite(seg_start):
                    seg_start = now
                if now <= t_end + 1e-9:
                    judged.append((now, seg_start, err))
                est_err.append(float(np.linalg.norm(rep.x[:3] - rep.x_ref[:3])))
                if rep.telemetry_age_ms is not None:
                    ages.append(float(rep.telemetry_age_ms))
                if rep.rtt_ms is not None:
                    rtts.append(float(rep.rtt_ms))
            pilot.act(rep.mode, snap)
            if ticks % round(1.0 / period) == 0:    # what the GCS is sent is not read
                f.gcs.drain()
                f.topside.drain()
        stats = {d: f.proxy.stats(d).as_dict() for d in (UP, DOWN)}
    causes: dict[str, int] = {}
    for r in release_log:
        causes[r["cause"]] = causes.get(r["cause"], 0) + 1
    te = np.asarray(true_err)
    ee = np.asarray(est_err)
    error_log = [{"t_s": round(t - t_engage, 3), "error_m": _round(_finite_or_none(e))}
                 for t, e in error_failures(judged)]
    firsts = [(r["t_s"], f"release: {r['cause']}") for r in release_log[:1]] + \
        [(e["t_s"], f"error {_fmt(e['error_m'], '.2f')} m > {RELEASE_ERROR_M:g} m") for e in error_log[:1]]
    first = min(firsts, default=None, key=lambda w: w[0])
    out: dict[str, Any] = {
        "delay_ms": spec.delay_ms, "loss": spec.loss, "sensors": spec.sensors,
        "compensation": spec.compensation,
        "mean_error_m": _round(_finite_or_none(float(te.mean()))) if te.size else None,
        "max_error_m": _round(_finite_or_none(float(te.max()))) if te.size else None,
        "releases": len(release_log),
        "trajectory": spec.trajectory,
        "error_failures": len(error_log),
        "failed": bool(release_log or error_log or notes),
        "failure": None if first is None else {"t_s": first[0], "why": first[1]},
        "error_log": error_log,
        "release_causes": causes, "release_log": release_log,
        "engages": engages, "engage_refusals": dict(refused.reasons), "active_s": round(active_ticks * period if ticks else 0.0, 3),
        "flight_s": spec.flight_s,
        "mission_start_s": _round(t_first - t_engage, 3) if math.isfinite(t_first) else None,
        "estimated_mean_error_m": _round(_finite_or_none(float(ee.mean()))) if ee.size else None,
        "estimated_max_error_m": _round(_finite_or_none(float(ee.max()))) if ee.size else None,
        "telemetry_age_ms_median": _round(float(np.median(ages)), 1) if ages else None,
        "rtt_ms_median": _round(float(np.median(rtts)), 1) if rtts else None,
        "pwm_out_of_range": pwm_out,
        "solves_cut_by_time_budget": int(budget_cut),
        "frames_lost": {d: s["lost"] for d, s in stats.items()},
        "frames": {d: s["frames"] for d, s in stats.items()},
        "scenario": spec.scenario, "seed": spec.seed,
        "companion": {**dict(spec.overrides), **companion_overrides(spec.compensation, spec.trajectory)},
        "notes": notes,
        "wall_s": round(time.monotonic() - t_wall, 2),
    }
    return out


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------
def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def cause_kind(cause: str) -> str:
    """A release cause without its numbers (``limit: tilt 1.07 rad > ...`` -> ``limit: tilt``)."""
    return re.split(r"\s[-+]?\d", cause, maxsplit=1)[0]


def table(cells: list[dict[str, Any]]) -> str:
    """The cells as a text table (one line each; release causes grouped by :func:`cause_kind`)."""
    head = (f"{'mission':>7s} {'delay ms':>8s} {'comp':>5s} {'err mean m':>10s} {'err max m':>9s} "
            f"{'>1 m':>4s} {'releases':>8s} {'failed':>6s} "
            f"{'ACTIVE s':>8s} {'est. mean m':>11s} {'age ms':>6s} {'rtt ms':>6s} {'wall s':>6s}  causes")
    lines = [head, "-" * len(head)]
    for c in cells:
        kinds: dict[str, int] = {}
        for k, v in c["release_causes"].items():
            kinds[cause_kind(k)] = kinds.get(cause_kind(k), 0) + v
        causes = ", ".join(f"{k} x{v}" for k, v in kinds.items())
        if c["engage_refusals"]:
            causes += ("; " if causes else "") + "engage refused: " + ", ".join(c["engage_refusals"])
        if c["notes"]:
            causes += ("; " if causes else "") + "; ".join(c["notes"])
        causes = causes or "-"
        lines.append(f"{c['trajectory']:>7s} {c['delay_ms']:>8d} {'yes' if c['compensation'] else 'no':>5s} "
                     f"{_fmt(c['mean_error_m']):>10s} {_fmt(c['max_error_m']):>9s} "
                     f"{c['error_failures']:>4d} {c['releases']:>8d} {'yes' if c['failed'] else 'no':>6s} "
                     f"{c['active_s']:>8.1f} {_fmt(c['estimated_mean_error_m']):>11s} "
                     f"{_fmt(c['telemetry_age_ms_median'], '.0f'):>6s} {_fmt(c['rtt_ms_median'], '.0f'):>6s} "
                     f"{c['wall_s']:>6.1f}  {causes}")
    return "\n".join(lines)


def write_json(path: Path, cells: list[dict[str, Any]], **extra: Any) -> None:
    """``{"cells": [...], **extra}``; non-finite numbers are written as null."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe({"cells": cells, **extra}), indent=2) + "\n")


def write_png(path: Path, cells: list[dict[str, Any]], title: str) -> None:
    """Error vs delay, one line per mission and compensation (mean solid, max dashed), the 1 m
    rule as a line, and failures (releases + errors over 1 m) vs delay."""
    from sitl.bench.figures import DPI, style

    colors = {False: "tab:blue", True: "tab:orange"}
    labels = {False: "without compensation", True: "with compensation"}
    markers = {"sine": "o", "helix": "^"}
    path.parent.mkdir(parents=True, exist_ok=True)
    trajs = list(dict.fromkeys(c["trajectory"] for c in cells))
    groups = [(t, comp) for t in trajs for comp in (False, True)]
    with style() as plt:
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 7.5), sharex=True, layout="constrained",
                                      gridspec_kw={"height_ratios": [2, 1]})
        width = 24.0 / max(len(groups), 1)
        for k, (traj, comp) in enumerate(groups):
            cs = sorted((c for c in cells if c["compensation"] is comp and c["trajectory"] == traj),
                        key=lambda c: c["delay_ms"])
            if not cs:
                continue
            mk, name = markers.get(traj, "s"), f"{traj}, {labels[comp]}"
            d = np.array([c["delay_ms"] for c in cs], dtype=float)
            mean = np.array([np.nan if c["mean_error_m"] is None else c["mean_error_m"] for c in cs])
            mx = np.array([np.nan if c["max_error_m"] is None else c["max_error_m"] for c in cs])
            ax.plot(d, mean, f"{mk}-", color=colors[comp], lw=1.8, label=f"mean, {name}")
            ax.plot(d, mx, f"{mk}--", color=colors[comp], lw=1.0, alpha=0.7, label=f"max, {name}")
            none = np.isnan(mean)
            if np.any(none):                 # no mission flown at that delay: marked on the axis
                ax.plot(d[none], np.zeros(int(none.sum())), "x", color=colors[comp], ms=10, mew=2,
                        clip_on=False, label=f"no mission flown, {name}")
            off = (k - (len(groups) - 1) / 2) * width
            ax2.bar(d + off, [c["releases"] + c["error_failures"] for c in cs], width=width,
                    color=colors[comp], alpha=1.0 if k % 2 == 0 or len(trajs) == 1 else 0.6,
                    hatch="//" if traj == "helix" else None, label=name)
        ax.axhline(RELEASE_ERROR_M, color="tab:red", lw=1.0, ls=":",
                   label=f"{RELEASE_ERROR_M:g} m: the campaign's failure after {TRANSIENT_S:g} s")
        ax.set_ylabel("true position error while ACTIVE (m)")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.4)
        ax.legend(loc="upper left")
        ax.set_title("position error vs link delay")
        ax2.set_xticks(sorted({c["delay_ms"] for c in cells}))
        ax2.set_xlabel("link delay, each way (ms)")
        ax2.set_ylabel("releases + errors > 1 m")
        ax2.grid(True, axis="y", alpha=0.4)
        ax2.legend(loc="upper left")
        fig.suptitle(title)
        fig.savefig(path, dpi=DPI)
        plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/latency.json", metavar="FILE",
                   help="write the results here (default out/bench/latency.json)")
    p.add_argument("--png", type=cliargs.output_file, default=None, metavar="FILE",
                   help="the figure (default: the JSON's name with .png)")
    p.add_argument("--quick", action="store_true",
                   help=f"delays {', '.join(map(str, QUICK_DELAYS_MS))} ms only, {QUICK_FLIGHT_S:g} s flights")
    p.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES, default=None, metavar="NAME",
                   help=f"missions to fly, of {', '.join(TRAJECTORIES)} (default all)")
    p.add_argument("--delays", nargs="+", type=cliargs.int_in(0, 2000, "a delay in ms"), default=None,
                   metavar="MS", help="one-way delays to fly, ms (default "
                   f"{' '.join(map(str, DELAYS_MS))}; --quick {' '.join(map(str, QUICK_DELAYS_MS))})")
    p.add_argument("--flight", type=cliargs.positive_float, default=None, metavar="S",
                   help=f"simulated s per cell from the first engage (default {FULL_FLIGHT_S:g}, "
                        f"quick {QUICK_FLIGHT_S:g})")
    p.add_argument("--loss", type=cliargs.float_in(0.0, 0.5), default=LOSS, metavar="P",
                   help=f"frame loss each way, in [0, 0.5] (default {LOSS:g})")
    p.add_argument("--seed", type=cliargs.seed, default=0,
                   help="seed of the emulator's sensors and of the frame loss (default 0)")
    p.add_argument("--max-rtt", type=cliargs.float_in(0.01, 5.0), default=None, metavar="S",
                   help="the companion's link.max_rtt for these flights, s in [0.01, 5] (default: "
                        "config/companion.yaml's; above it the companion refuses to engage and releases)")
    p.add_argument("--no-png", action="store_true", help="skip the figure")


def run(args: argparse.Namespace) -> int:
    """The bench, with the companion's and the emulator's own logging quietened while it runs
    (their releases are counted in the table) and put back afterwards."""
    with quiet_logs():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    delays = args.delays if args.delays is not None else list(QUICK_DELAYS_MS if args.quick else DELAYS_MS)
    delays = list(dict.fromkeys(delays))             # each delay once, in the order given
    flight = args.flight if args.flight is not None else (QUICK_FLIGHT_S if args.quick else FULL_FLIGHT_S)
    png = None if args.no_png else (args.png if args.png is not None else args.json.with_suffix(".png"))
    overrides = () if args.max_rtt is None else (("max_rtt", args.max_rtt),)
    trajs = tuple(dict.fromkeys(args.trajectories or TRAJECTORIES))
    specs = cells_for(delays, loss=args.loss, flight_s=flight, seed=args.seed, overrides=overrides,
                      trajectories=trajs)
    print(f"rov-bench latency: {len(specs)} cells ({', '.join(trajs)} x {len(delays)} delays x with / "
          f"without compensation), {flight:g} s flights, {args.loss * 100:g} % loss each way, "
          f"{SENSORS} sensors, scenario {SCENARIO}, seed {args.seed}; failed: a release, or an error "
          f"above {RELEASE_ERROR_M:g} m {TRANSIENT_S:g} s or more after the mission started", flush=True)
    t0 = time.monotonic()
    cells = []
    for s in specs:
        c = run_cell(s)
        cells.append(c)
        print(f"  {s.name}: error mean {_fmt(c['mean_error_m'])} m, max {_fmt(c['max_error_m'])} m, "
              f"{c['error_failures']} over {RELEASE_ERROR_M:g} m, {c['releases']} releases, "
              f"{c['wall_s']:.0f} s", flush=True)
    wall = time.monotonic() - t0
    print()
    print(table(cells))
    failed = sum(c["failed"] for c in cells)
    print(f"\n{len(cells)} cells in {wall:.0f} s wall, {failed} failed")
    write_json(args.json, cells, flight_s=flight, loss=args.loss, sensors=SENSORS, scenario=SCENARIO,
               seed=args.seed, quick=bool(args.quick), delays_ms=delays, trajectories=list(trajs),
               release_error_m=RELEASE_ERROR_M, transient_s=TRANSIENT_S, max_rtt_s=args.max_rtt,
               failed_cells=failed, wall_s=round(wall, 1))
    print(f"wrote {args.json}")
    if png is not None:
        write_png(png, cells, f"rov-bench latency: {SENSORS} sensors, {SCENARIO}, "
                              f"{args.loss * 100:g} % loss, {flight:g} s per cell")
        print(f"wrote {png}")
    return 0 if all(c["pwm_out_of_range"] == 0 for c in cells) else 1
