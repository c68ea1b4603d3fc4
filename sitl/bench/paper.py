"""``rov-bench paper``: the paper's experiment, trajectories x conditions x {NMPC, L1+NMPC}.

Runs every cell of the grid in closed loop (:func:`sitl.closed_loop.simulate`), prints the mean
position error (eq. 42) per cell and the reduction of L1+NMPC over NMPC beside the paper's
reductions (``config/scenarios/paper_results.yaml``), writes ``DIR/paper.json`` and PNG figures
like the paper's Figs. 4-8 / 9-13 (3-D paths, per-axis time histories, error histories, bar
chart of mean errors, force and torque histories).

Deterministic for a given seed: every run builds its own controller and plant, the random
condition draws from ``--seed``, and ``--jobs`` only changes where runs execute, not their
inputs (solve times, naturally, vary).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

from companion.config import ConfigError, read_yaml
from companion.control import load_controller_config, preset_names
from companion.model import load_vehicle
from companion.reference import load_trajectory
from sitl.closed_loop import RunResult, simulate
from sitl.disturbances import load_condition

HELP = "the paper's experiment: sine/helix x 5 conditions x NMPC vs L1+NMPC, table, JSON, figures"

TRAJECTORIES = ["sine", "helix"]
CONDITIONS = ["none", "current", "random", "waves", "model"]
CONTROLLERS = ["nmpc", "l1_nmpc"]
LABELS = {"nmpc": "NMPC", "l1_nmpc": "L1+NMPC"}
PAPER_RESULTS_FILE = "scenarios/paper_results.yaml"
CELL_KEYS = ["trajectory", "condition", "controller", "mean_error_m", "rms_error_m",
             "max_error_m", "final_error_m", "tau_abs_max", "solve_ms_median", "solve_ms_p99",
             "solver_failures"]
PHYSICS_DT = 0.0025
PLOT_DT = 0.05  # history decimation for the figures, s


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder")
    p.add_argument("--duration", type=float, default=100.0, help="simulated seconds per run")
    p.add_argument("--trajectory", nargs="+", default=TRAJECTORIES, metavar="NAME",
                   help=f"trajectories (default: {' '.join(TRAJECTORIES)})")
    p.add_argument("--condition", nargs="+", default=CONDITIONS, metavar="NAME",
                   help=f"conditions (default: {' '.join(CONDITIONS)})")
    p.add_argument("--preset", default="paper", help="controller preset of config/controller.yaml"
                   " (paper, tracking)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random disturbance")
    p.add_argument("--jobs", type=int, default=1, help="parallel runs (results do not depend on it)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def paper_reductions(path: str = PAPER_RESULTS_FILE) -> dict[str, dict[str, float]]:
    root = read_yaml(path)
    root.only(["reduction_pct"])
    sec = root.section("reduction_pct")
    out: dict[str, dict[str, float]] = {}
    for traj in sec.keys():
        ts = sec.section(traj)
        out[traj] = {c: ts.number(c, -100.0, 100.0) for c in ts.keys()}
    return out


def _run_cell(job: tuple) -> tuple[int, dict, dict]:
    """One closed-loop run (in a worker or in-process): returns metrics and decimated histories."""
    index, preset, traj_name, cond_name, controller, duration, seed = job
    cfg = load_controller_config(preset=preset)
    t0 = time.perf_counter()
    res = simulate(load_vehicle(), cfg, load_trajectory(traj_name), load_condition(cond_name),
                   use_l1=(controller == "l1_nmpc"), duration=duration, seed=seed,
                   physics_dt=PHYSICS_DT)
    wall = time.perf_counter() - t0
    cell = {"trajectory": traj_name, "condition": cond_name, "controller": controller,
            **res.metrics}
    failed = [f"t={t:.2f} s {s}" for t, s in zip(res.failures, res.failure_status)]
    return index, {k: cell[k] for k in CELL_KEYS}, {"wall_s": wall, "failed": failed,
                                                     **_decimate(res, cfg.control_dt)}


def _decimate(res: RunResult, dt: float) -> dict:
    k = max(1, int(round(PLOT_DT / dt)))
    return {"t": res.t[::k], "x": res.x[::k], "ref": res.reference[::k],
            "tau": res.tau[::k], "t_tau": res.t[:-1][::k], "error": res.error[::k]}


def reduction_pct(nmpc: float, l1: float) -> float:
    return 100.0 * (1.0 - l1 / nmpc) if nmpc > 0 and np.isfinite(nmpc) and np.isfinite(l1) \
        else float("nan")


def run(args: argparse.Namespace) -> int:
    presets = preset_names()
    if args.preset not in presets:
        raise ConfigError(f"controller.yaml: unknown preset {args.preset!r} "
                          f"(known: {', '.join(presets)})")
    if not args.duration > 0:
        raise ConfigError(f"--duration = {args.duration}: must be > 0 s")
    cfg = load_controller_config(preset=args.preset)
    for name in args.trajectory:
        load_trajectory(name)
    for name in args.condition:
        load_condition(name)
    paper = paper_reductions()

    jobs = []
    for traj in args.trajectory:
        for cond in args.condition:
            for ctrl in CONTROLLERS:
                jobs.append((len(jobs), args.preset, traj, cond, ctrl, args.duration, args.seed))
    print(f"rov-bench paper: preset {args.preset}, {len(jobs)} runs of {args.duration:g} s "
          f"(N = {cfg.nmpc.N}, dt = {cfg.nmpc.dt:g} s, tick {cfg.control_dt:g} s), "
          f"seed {args.seed}, jobs {args.jobs}", flush=True)
    cells: list[dict | None] = [None] * len(jobs)
    hist: list[dict | None] = [None] * len(jobs)
    t_start = time.perf_counter()

    def done(index: int, cell: dict, h: dict) -> None:
        cells[index], hist[index] = cell, h
        n = sum(c is not None for c in cells)
        print(f"[{n:2d}/{len(jobs)}] {cell['trajectory']:6s} {cell['condition']:8s} "
              f"{LABELS[cell['controller']]:8s} mean {cell['mean_error_m']:.4f} m  "
              f"max {cell['max_error_m']:.3f} m  solve {cell['solve_ms_median']:.1f} ms  "
              f"failures {cell['solver_failures']}  ({h['wall_s']:.0f} s)", flush=True)
        for line in h["failed"][:5]:
            print(f"        failed solve: {line}", flush=True)

    if args.jobs > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(args.jobs, len(jobs))) as pool:
            for index, cell, h in pool.imap_unordered(_run_cell, jobs):
                done(index, cell, h)
    else:
        for job in jobs:
            done(*_run_cell(job))
    print(f"all runs done in {time.perf_counter() - t_start:.0f} s", flush=True)

    table = _table(cells, args.trajectory, args.condition, paper)  # type: ignore[arg-type]
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {
        "cells": cells,
        "paper_reduction_pct": paper,
        "config": {"preset": args.preset, "controller": cfg.as_dict(),
                   "duration_s": args.duration, "seed": args.seed, "physics_dt": PHYSICS_DT,
                   "trajectories": args.trajectory, "conditions": args.condition,
                   "vehicle": "vehicle/bluerov2_heavy.yaml"},
    }
    (args.out / "paper.json").write_text(json.dumps(report, indent=2))
    (args.out / "table.txt").write_text(table + "\n")
    print(f"wrote {args.out / 'paper.json'}")
    if not args.no_figures:
        files = _figures(args.out, cells, hist, args.trajectory, args.condition)  # type: ignore
        print(f"wrote {len(files)} figures to {args.out}")
    return 0


def _table(cells: list[dict], trajs: list[str], conds: list[str],
           paper: dict[str, dict[str, float]]) -> str:
    by = {(c["trajectory"], c["condition"], c["controller"]): c for c in cells}
    lines = ["mean position error (eq. 42), m, and reduction of L1+NMPC over NMPC",
             f"{'trajectory':10s} {'condition':9s} {'NMPC':>9s} {'L1+NMPC':>9s} "
             f"{'reduction':>9s} {'paper':>7s}"]
    for tr in trajs:
        for co in conds:
            a, b = by[(tr, co, "nmpc")], by[(tr, co, "l1_nmpc")]
            red = reduction_pct(a["mean_error_m"], b["mean_error_m"])
            pp = paper.get(tr, {}).get(co)
            lines.append(f"{tr:10s} {co:9s} {a['mean_error_m']:9.4f} {b['mean_error_m']:9.4f} "
                         f"{red:8.1f}% {'' if pp is None else f'{pp:6.1f}%':>7s}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------
# Figures (matplotlib, Agg)
# -------------------------------------------------------------------------------------------
COLORS = {"none": "tab:orange", "current": "tab:green", "random": "tab:purple",
          "waves": "tab:blue", "model": "tab:red"}


def _figures(out: Path, cells: list[dict], hist: list[dict], trajs: list[str],
             conds: list[str]) -> list[Path]:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H = {(c["trajectory"], c["condition"], c["controller"]): h for c, h in zip(cells, hist)}
    M = {(c["trajectory"], c["condition"], c["controller"]): c for c in cells}
    files: list[Path] = []

    def save(fig, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    for tr in trajs:
        # Figs. 4 / 9: 3-D paths
        fig = plt.figure(figsize=(12, 5.5))
        for j, ctrl in enumerate(CONTROLLERS):
            ax = fig.add_subplot(1, 2, j + 1, projection="3d")
            ref = H[(tr, conds[0], ctrl)]["ref"]
            ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k-", lw=1.5, label="reference")
            for co in conds:
                x = H[(tr, co, ctrl)]["x"]
                ax.plot(x[:, 0], x[:, 1], x[:, 2], color=COLORS.get(co), lw=1, label=co)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_zlabel("z (m, down)")
            ax.invert_zaxis()
            ax.set_title(f"{tr}: {LABELS[ctrl]}")
            ax.legend(fontsize=7)
        save(fig, f"{tr}_paths3d.png")

        # Figs. 5 / 10: per-axis error time histories
        fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
        for i, name in enumerate("xyz"):
            for co in conds:
                for ctrl, ls in (("nmpc", "--"), ("l1_nmpc", "-")):
                    h = H[(tr, co, ctrl)]
                    axes[i].plot(h["t"], h["x"][:, i] - h["ref"][:, i], ls, lw=0.9,
                                 color=COLORS.get(co), label=f"{co} {LABELS[ctrl]}")
            axes[i].set_ylabel(f"{name} - {name}_R (m)")
            axes[i].grid(alpha=0.3)
        axes[0].legend(fontsize=6, ncol=5)
        axes[-1].set_xlabel("t (s)")
        axes[0].set_title(f"{tr}: per-axis tracking error (dashed NMPC, solid L1+NMPC)")
        save(fig, f"{tr}_axes.png")

        # Figs. 6 / 11: error norm histories
        fig, axes = plt.subplots(len(conds), 1, figsize=(10, 1.9 * len(conds) + 0.6),
                                 sharex=True, squeeze=False)
        for i, co in enumerate(conds):
            ax = axes[i, 0]
            for ctrl, ls in (("nmpc", "--"), ("l1_nmpc", "-")):
                h = H[(tr, co, ctrl)]
                ax.plot(h["t"], h["error"], ls, color=COLORS.get(co), lw=1, label=LABELS[ctrl])
            ax.set_ylabel(f"{co}\n|e| (m)")
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[-1, 0].set_xlabel("t (s)")
        axes[0, 0].set_title(f"{tr}: position error, eq. (42)")
        save(fig, f"{tr}_error.png")

        # Figs. 7 / 12: bar chart of mean errors
        fig, ax = plt.subplots(figsize=(8, 4))
        xs = np.arange(len(conds))
        for j, ctrl in enumerate(CONTROLLERS):
            vals = [M[(tr, co, ctrl)]["mean_error_m"] for co in conds]
            ax.bar(xs + (j - 0.5) * 0.38, vals, 0.38, label=LABELS[ctrl])
        ax.set_xticks(xs, conds)
        ax.set_ylabel("mean position error (m)")
        ax.set_title(f"{tr}: mean error per condition")
        ax.legend()
        ax.grid(alpha=0.3, axis="y")
        save(fig, f"{tr}_bars.png")

        # Figs. 8 / 13: force and torque histories
        fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
        names = ["X (N)", "Y (N)", "Z (N)", "K (N m)", "M (N m)", "N (N m)"]
        for i in range(6):
            ax = axes[i % 3, i // 3]
            for co in conds:
                for ctrl, ls in (("nmpc", "--"), ("l1_nmpc", "-")):
                    h = H[(tr, co, ctrl)]
                    ax.plot(h["t_tau"], h["tau"][:, i], ls, color=COLORS.get(co), lw=0.7,
                            label=f"{co} {LABELS[ctrl]}")
            ax.set_ylabel(names[i])
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=6, ncol=2)
        axes[-1, 0].set_xlabel("t (s)")
        axes[-1, 1].set_xlabel("t (s)")
        fig.suptitle(f"{tr}: applied force and torque (dashed NMPC, solid L1+NMPC)")
        save(fig, f"{tr}_wrench.png")
    return files
