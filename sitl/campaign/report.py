"""Campaign report: summary.json, the text table, the worst runs and the figures.

Every failure rate is given twice: over all runs and over the *feasible* runs only (the row's
``feasible``, :func:`sitl.campaign.sim.feasibility`: the wrench the truth vehicle needs over the
judged window is within what its working thrusters give), so that a controller is not charged
for a sea, a model error or a dead motor that no controller could fly through.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sitl.campaign.spec import RELEASE_REASONS

__all__ = ["summary", "table", "figures", "axis_bins", "failure_definition", "envelope", "BINS"]

BINS = 4        # numeric random axes: failure rate in this many equal-width bins


def failure_definition(campaign: dict) -> str:
    """What ``failed`` means in this campaign, in one sentence (summary.json and the table)."""
    stale, solves, limit, pilot = RELEASE_REASONS
    return (f"failed = diverged (non-finite state) or released after the first "
            f"{campaign['transient_s']:g} s (the start from the offset pose is not judged), at "
            f"the first of: {stale} (the newest telemetry older than the companion's "
            f"stale_after), {solves} (more than {campaign['max_failed_solves']} failed solves in "
            f"a row, or one with no plan left: the companion's rule; or the filter diverged), "
            f"{limit} (roll or pitch beyond {campaign['max_tilt_rad']:g} rad: the companion's "
            f"limit), {pilot} (position error beyond {campaign['release_error_m']:g} m: the "
            f"pilot takes over); feasible = the truth vehicle's wrench along the reference over "
            f"the judged window is within its working thrusters' T200 bounds")
QUANTILES = {"p50": 50, "p95": 95, "p99": 99}


def _q(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {k: None for k in (*QUANTILES, "max")}
    out = {k: float(np.percentile(a, q)) for k, q in QUANTILES.items()}   # inf propagates
    out["max"] = float(np.max(a))
    return out


def axis_bins(rows: list[dict], axis: dict) -> list[tuple[str, list[dict]]]:
    """(label, rows) per value (grid / choice) or per bin (uniform) of one varying axis."""
    name, form, values = axis["name"], axis["form"], axis["values"]
    if form == "uniform":
        lo, hi = values
        edges = np.linspace(lo, hi, BINS + 1)
        out = []
        for i in range(BINS):
            last = i == BINS - 1
            sel = [r for r in rows if edges[i] <= r[name] < edges[i + 1]
                   or (last and r[name] == edges[i + 1])]
            out.append((f"{edges[i]:.3g}-{edges[i + 1]:.3g}", sel))
        return out
    return [(_label(name, v), [r for r in rows if r[name] == _norm(name, v)])
            for v in dict.fromkeys(values)]      # a choice may repeat a value (a weight)


def _norm(name: str, v):
    return 0 if name == "failed_thruster" and v in ("none", None) else v


def _label(name: str, v) -> str:
    if name == "failed_thruster":
        return "none" if v in (0, "none", None) else f"motor {v}"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _rates(sel: list[dict]) -> dict:
    """Runs and failure rate over ``sel``, and the same over its feasible runs."""
    ok = [r for r in sel if r.get("feasible", True)]
    return {"runs": len(sel), "failure_rate": (sum(r["failed"] for r in sel) / len(sel)) if sel else None,
            "feasible_runs": len(ok), "feasible_failed_runs": sum(r["failed"] for r in ok),
            "feasible_failure_rate": (sum(r["failed"] for r in ok) / len(ok)) if ok else None}


def varying_axes(campaign: dict) -> list[dict]:
    return [{"name": n, **a} for n, a in campaign["axes"].items() if a["form"] != "fixed"]


def summary(rows: list[dict], campaign: dict, *, workers: int, wall_s: float,
            command: str, worst: int = 10) -> dict:
    """summary.json: runs, workers, wall_s, failed_runs, failure_definition (what failed means),
    per controller (and preset) mean_error_m quantiles p50/p95/p99/max, failure rate, diverged
    runs and released runs by reason, failure rate per axis value (each over all runs and over
    the feasible runs: module doc), the thruster watch's findings, the worst runs with the
    command that reproduces each alone."""
    ctrl: dict[str, dict] = {}
    for key in sorted({(r["preset"], r["controller"]) for r in rows}):
        sel = [r for r in rows if (r["preset"], r["controller"]) == key]
        name = key[1] if len({r["preset"] for r in rows}) == 1 else f"{key[0]}/{key[1]}"
        dead = [r for r in sel if r["failed_thruster"]]
        ctrl[name] = {**_rates(sel), "failed_runs": sum(r["failed"] for r in sel),
                      "thruster_named": {"runs_with_a_dead_motor": len(dead),
                                         "named_right": sum(r.get("thruster_named") == r["failed_thruster"]
                                                            for r in dead),
                                         "named_wrong": sum(bool(r.get("thruster_named")) and
                                                            r.get("thruster_named") != r["failed_thruster"]
                                                            for r in sel)},
                      "diverged_runs": sum(r["diverged"] for r in sel),
                      "released_by": {k: sum(r["release_reason"] == k for r in sel)
                                      for k in RELEASE_REASONS},
                      "solver_failures": sum(r["solver_failures"] for r in sel),
                      "mean_error_m": _q([r["mean_error_m"] for r in sel]),
                      "max_error_after_transient_m": _q([r["max_error_after_transient_m"]
                                                         for r in sel])}
    per_axis: dict[str, list] = {}
    for axis in varying_axes(campaign):
        per_axis[axis["name"]] = []
        for label, sel in axis_bins(rows, axis):
            for c in sorted({r["controller"] for r in rows}):
                s = [r for r in sel if r["controller"] == c]
                per_axis[axis["name"]].append({
                    "bin": label, "controller": c, **_rates(s),
                    "mean_error_p95_m": _q([r["mean_error_m"] for r in s])["p95"]})
    order = sorted(rows, key=lambda r: (-_key(r["max_error_after_transient_m"]),
                                        -_key(r["mean_error_m"])))
    worst_runs = [{**{k: r[k] for k in ("index", "controller", "preset", "mean_error_m",
                                        "max_error_after_transient_m", "failed",
                                        "release_reason", "release_t_s", "feasible",
                                        "thrust_fraction", "trajectory",
                                        "sensors", "failed_thruster", "delay_s",
                                        "current_speed_m_s", "current_direction_deg",
                                        "model_error", "heading_deg")},
                   "command": f"{command} --only {r['index']}"} for r in order[:worst]]
    return {"campaign": campaign["name"], "runs": len(rows), "workers": workers,
            "wall_s": wall_s, "failed_runs": sum(r["failed"] for r in rows),
            "feasible_runs": sum(bool(r.get("feasible", True)) for r in rows),
            "feasible_failed_runs": sum(bool(r["failed"]) for r in rows if r.get("feasible", True)),
            "failure_definition": failure_definition(campaign),
            "controllers": ctrl, "failure_rate_by_axis": per_axis, "worst_runs": worst_runs}


def _key(x) -> float:
    """Sort key of an error: missing / nan lowest, inf (diverged) highest."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return -1.0
    return float(x)


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _f(x) -> str:
    return "-" if x is None else ("inf" if x == math.inf else f"{x:.3f}")


def table(s: dict) -> str:
    """The summary as text: per controller quantiles and failures, per axis the failure rates,
    the worst runs with their commands."""
    lines = [f"campaign {s['campaign']}: {s['runs']} runs, {s['failed_runs']} failed; "
             f"{s['feasible_runs']} feasible, {s['feasible_failed_runs']} of them failed; "
             f"{s['workers']} workers, {s['wall_s']:.0f} s",
             s["failure_definition"],
             f"{'controller':18s} {'runs':>5s} {'failed':>7s} {'feasible: failed':>17s} "
             f"{'mean error p50':>15s} {'p95':>7s} {'p99':>7s} {'max':>7s}  (m)  diverged, "
             f"released by " + " / ".join(RELEASE_REASONS) + "; dead motor named right/runs"]
    for name, c in s["controllers"].items():
        q = c["mean_error_m"]
        why = "/".join(str(c["released_by"][k]) for k in RELEASE_REASONS)
        feas = f"{_pct(c['feasible_failure_rate'])} of {c['feasible_runs']}"
        named = c["thruster_named"]
        lines.append(f"{name:18s} {c['runs']:5d} {_pct(c['failure_rate']):>7s} {feas:>17s} "
                     f"{_f(q['p50']):>15s} {_f(q['p95']):>7s} {_f(q['p99']):>7s} {_f(q['max']):>7s}"
                     f"       {c['diverged_runs']}, {why}; {named['named_right']}/"
                     f"{named['runs_with_a_dead_motor']}")
    for axis, entries in s["failure_rate_by_axis"].items():
        bins: dict[str, list[str]] = {}
        for e in entries:
            if e["failure_rate"] is not None:
                bins.setdefault(e["bin"], []).append(
                    f"{e['controller']} {_pct(e['failure_rate'])} "
                    f"({_pct(e['feasible_failure_rate'])} of {e['feasible_runs']} feasible)")
        lines.append(f"failed by {axis}: " + " | ".join(f"{b}: {', '.join(v)}"
                                                       for b, v in bins.items()))
    lines.append("worst runs (max error after the transient):")
    for w in s["worst_runs"]:
        why = f" ({w['release_reason']} at {w['release_t_s']:.2f} s)" if w["release_reason"] else ""
        lines.append(f"  #{w['index']} {w['controller']}{why} max "
                     f"{_f(w['max_error_after_transient_m'])}"
                     f" m, mean {_f(w['mean_error_m'])} m, {w['sensors']}, thruster "
                     f"{w['failed_thruster'] or 'none'}, current {w['current_speed_m_s']:.2f} m/s, "
                     f"model error {w['model_error']:.2f}, delay {w['delay_s']:g} s: {w['command']}")
    return "\n".join(lines)


def figures(out: Path, rows: list[dict], s: dict, campaign: dict) -> list[Path]:
    """error_cdf.png (mean error per run, one curve per controller), failure_by_axis.png and
    envelope.png (:func:`envelope`)."""
    from sitl.bench.figures import DPI, style

    files = []
    ctrls = sorted({r["controller"] for r in rows})
    with style() as plt:
        fig, ax = plt.subplots(figsize=(8, 4.8), layout="constrained")
        for c in ctrls:
            e = np.sort([r["mean_error_m"] for r in rows if r["controller"] == c])
            e = np.where(np.isfinite(e), e, np.nan)
            ax.step(e, np.arange(1, e.size + 1) / e.size, where="post", label=c)
        ax.set_xscale("log")
        ax.set_xlabel("mean position error of a run (m)")
        ax.set_ylabel("fraction of runs")
        ax.set_title(f"{s['campaign']}: error CDF, {s['runs']} runs (diverged runs off the right)")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
        p = out / "error_cdf.png"
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        files.append(p)

        axes = list(s["failure_rate_by_axis"].items())
        if axes:
            fig, grid = plt.subplots(len(axes), 1, figsize=(9, 2.4 * len(axes) + 0.8),
                                     squeeze=False, layout="constrained")
            for (name, entries), ax in zip(axes, grid[:, 0]):
                bins = list(dict.fromkeys(e["bin"] for e in entries))
                xs = np.arange(len(bins))
                w = 0.8 / max(len(ctrls), 1)
                for j, c in enumerate(ctrls):
                    vals = [next((100 * e["failure_rate"] for e in entries if e["bin"] == b
                                  and e["controller"] == c and e["failure_rate"] is not None), 0.0)
                            for b in bins]
                    ax.bar(xs + (j - (len(ctrls) - 1) / 2) * w, vals, w, label=c)
                ax.set_xticks(xs, bins)
                ax.set_ylabel("failed (%)")
                ax.set_title(name, loc="left", fontsize=10)
                ax.grid(alpha=0.3, axis="y")
            grid[0, 0].legend(loc="upper right")
            fig.suptitle(f"{s['campaign']}: failure rate (release or divergence) over each axis")
            p = out / "failure_by_axis.png"
            fig.savefig(p, dpi=DPI)
            plt.close(fig)
            files.append(p)
        files.append(_envelope_figure(plt, out / "envelope.png", rows, campaign, s["campaign"]))
    return files


def _label_of(r: dict, name: str) -> str:
    return _label(name, r[name])


def envelope(rows: list[dict], campaign: dict) -> dict:
    """The pass rate against the current speed: {(thruster state, sensors): {controller:
    [(bin label, bin centre m/s, runs, pass rate, feasible runs, pass rate over them)]}}, the
    bins of the current axis (one bin when it does not vary)."""
    axis = next((a for a in varying_axes(campaign) if a["name"] == "current_speed_m_s"), None)
    speeds = [r["current_speed_m_s"] for r in rows]
    out: dict = {}
    for key in sorted({(_label_of(r, "failed_thruster"), r["sensors"]) for r in rows}):
        panel = [r for r in rows if (_label_of(r, "failed_thruster"), r["sensors"]) == key]
        out[key] = {}
        for c in sorted({r["controller"] for r in rows}):
            mine = [r for r in panel if r["controller"] == c]
            bins = axis_bins(mine, axis) if axis is not None else [
                (f"{min(speeds):.3g}", mine)]
            pts = []
            for label, sel in bins:
                lo, _, hi = label.partition("-")
                centre = (float(lo) + float(hi or lo)) / 2 if axis is None or axis["form"] == "uniform" \
                    else float(label)
                rates = _rates(sel)
                pts.append((label, centre, len(sel),
                            None if rates["failure_rate"] is None else 1.0 - rates["failure_rate"],
                            rates["feasible_runs"], None if rates["feasible_failure_rate"] is None
                            else 1.0 - rates["feasible_failure_rate"]))
            out[key][c] = pts
    return out


def _envelope_figure(plt, path: Path, rows: list[dict], campaign: dict, name: str) -> Path:
    """envelope.png: :func:`envelope`, one panel per thruster state x sensor profile, one colour
    per controller (solid: all runs, dashed: the feasible ones)."""
    from sitl.bench.figures import DPI

    env = envelope(rows, campaign)
    states = list(dict.fromkeys(k[0] for k in env))
    sensors = list(dict.fromkeys(k[1] for k in env))
    fig, grid = plt.subplots(len(states), len(sensors), figsize=(4.2 * len(sensors) + 0.6,
                                                                 2.8 * len(states) + 0.8),
                             squeeze=False, sharex=True, sharey=True, layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, st in enumerate(states):
        for j, se in enumerate(sensors):
            ax = grid[i, j]
            for k, (c, pts) in enumerate(env.get((st, se), {}).items()):
                col = colours[k % len(colours)]
                x = [p[1] for p in pts]
                ax.plot(x, [np.nan if p[3] is None else 100 * p[3] for p in pts], "o-",
                        color=col, label=c)
                ax.plot(x, [np.nan if p[5] is None else 100 * p[5] for p in pts], "s--",
                        color=col, alpha=0.7, label=f"{c}, feasible runs")
            ax.set_title(f"thruster {st}, {se} sensors", fontsize=10)
            ax.set_ylim(-5, 105)
            ax.grid(alpha=0.3)
            if i == len(states) - 1:
                ax.set_xlabel("current speed (m/s, bin centre)")
            if j == 0:
                ax.set_ylabel("passed (%)")
    grid[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{name}: pass rate against the current")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
