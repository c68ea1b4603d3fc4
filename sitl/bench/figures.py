"""Figures and error statistics shared by ``rov-demo`` and the benches (matplotlib, Agg).

:func:`error_stats` is pure numpy (no matplotlib): the position-error summary that the demo and
``rov-bench paper`` report. Every run starts off the reference (the paper's experiment starts
1 m off on each axis: 1.73 m; the demo starts wherever the vehicle is when the companion
engages), so the plain maximum is, almost always, just that start offset. The statistics are
therefore given twice: over the whole run, and *after the start transient*.

The start transient is, by definition, the first ``transient_s`` seconds after the first sample
(default :data:`TRANSIENT_S` = 5 s: the controllers here bring the 1.73 m start offset under
0.2 m in about 2 s, see the paper bench's error figures). A fixed window, not a settling
criterion, so that the number means the same for every run, controller and condition, including
one that never settles. A run no longer than the window has no sample after it: those values
are then ``None`` (JSON ``null``), never a number computed from nothing.

:func:`demo_figure` draws ``demo.png``; :func:`style` and :func:`shade_transient` are the
common look of the bench figures (``sitl/bench/paper.py``).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from sitl.campaign.spec import TRANSIENT_S   # the start transient the statistics exclude, s

__all__ = ["TRANSIENT_S", "error_stats", "format_error_stats", "demo_figure", "style",
           "shade_transient", "REF_STYLE", "NED_LABELS", "DPI"]

#: saved resolution of every figure; the font sizes of :func:`style` are chosen for it
DPI = 110
#: the reference, everywhere: dashed, black, drawn above the flown paths
REF_STYLE = dict(color="black", ls="--", lw=1.8, zorder=10)
#: earth-frame NED axis labels (x north, y east, z down)
NED_LABELS = ("x north (m)", "y east (m)", "z down (m)")

_RC = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 10,
       "xtick.labelsize": 10, "ytick.labelsize": 10, "figure.titlesize": 13,
       "legend.framealpha": 0.9}


def error_stats(t: np.ndarray, err: np.ndarray, transient_s: float = TRANSIENT_S) -> dict:
    """Position-error statistics over the run and after the start transient.

    ``t`` (s) and ``err`` (m, the error norm of eq. 42) are samples of one run. The transient is
    ``t < t[0] + transient_s``. Returns ``mean_error_m``, ``max_error_m`` (whole run),
    ``transient_s``, and ``mean_error_after_transient_m``, ``max_error_after_transient_m``,
    ``p95_error_after_transient_m`` (``None`` when no sample lies after the transient; NaN
    samples are not skipped: they make the statistics NaN, as a diverged run should).
    """
    t = np.asarray(t, dtype=float).ravel()
    err = np.asarray(err, dtype=float).ravel()
    if t.shape != err.shape:
        raise ValueError(f"error_stats: t has {t.size} samples, err {err.size}")
    if not transient_s >= 0:
        raise ValueError(f"error_stats: transient_s = {transient_s}: must be >= 0 s")
    out: dict = {"mean_error_m": None, "max_error_m": None, "transient_s": float(transient_s),
                 "mean_error_after_transient_m": None, "max_error_after_transient_m": None,
                 "p95_error_after_transient_m": None}
    if err.size == 0:
        return out
    out["mean_error_m"] = float(np.mean(err))
    out["max_error_m"] = float(np.max(err))
    after = err[t >= t[0] + transient_s]
    if after.size:
        out["mean_error_after_transient_m"] = float(np.mean(after))
        out["max_error_after_transient_m"] = float(np.max(after))
        out["p95_error_after_transient_m"] = float(np.percentile(after, 95))
    return out


def format_error_stats(stats: dict, *, p95: bool = False) -> str:
    """The summary-line text of :func:`error_stats`' result, e.g.

    ``'mean position error 0.066 m, max 0.351 m (after the first 5 s: mean 0.040 m, max 0.053 m)'``;
    ``p95`` adds ``', p95 0.050 m'`` inside the brackets; a run no longer than the transient
    reads ``'(after the first 5 s: no samples)'``.
    """
    def m(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f} m"

    head = f"mean position error {m(stats['mean_error_m'])}, max {m(stats['max_error_m'])}"
    tr = f"after the first {stats['transient_s']:g} s"
    if stats["mean_error_after_transient_m"] is None:
        return f"{head} ({tr}: no samples)"
    tail = f", p95 {m(stats['p95_error_after_transient_m'])}" if p95 else ""
    return (f"{head} ({tr}: mean {m(stats['mean_error_after_transient_m'])}, "
            f"max {m(stats['max_error_after_transient_m'])}{tail})")


@contextlib.contextmanager
def style() -> Iterator[object]:
    """``matplotlib.pyplot`` on the Agg backend, with font sizes readable at :data:`DPI`."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with plt.rc_context(_RC):
        yield plt


def shade_transient(ax, t0: float, transient_s: float, *, label: str | None = None) -> None:
    """Grey band over the start transient ``[t0, t0 + transient_s]`` of a time axis."""
    if transient_s > 0:
        ax.axvspan(t0, t0 + transient_s, color="0.85", alpha=0.6, lw=0, zorder=0, label=label)


def demo_figure(path: Path, t: np.ndarray, x: np.ndarray, ref: np.ndarray, err: np.ndarray,
                title: str) -> None:
    """``demo.png``: the flown path under the reference in 3-D (NED, z down) and the error.

    ``t`` (s), ``x`` (n x >= 3, NED position first), ``ref`` (the same for the reference),
    ``err`` (m). The reference is dashed black, drawn above the vehicle's path; the error panel
    shades the start transient and marks the mean and max after it (:func:`error_stats`).
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    ref = np.asarray(ref, dtype=float)
    err = np.asarray(err, dtype=float)
    stats = error_stats(t, err)
    with style() as plt:
        fig = plt.figure(figsize=(13, 5.6), layout="constrained")
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        ax.computed_zorder = False          # draw in zorder: the reference above the path
        ax.plot(x[:, 0], x[:, 1], x[:, 2], color="tab:blue", lw=1.6, zorder=2, label="vehicle")
        ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], **REF_STYLE, label="reference")
        if len(x):
            ax.scatter(x[:1, 0], x[:1, 1], x[:1, 2], color="tab:blue", marker="o", s=30,
                       zorder=11, label="vehicle at engage")
        ax.set_xlabel(NED_LABELS[0], labelpad=8)
        ax.set_ylabel(NED_LABELS[1], labelpad=8)
        ax.set_zlabel(NED_LABELS[2], labelpad=8)
        ax.invert_zaxis()                   # z is down: deeper is lower on the page
        ax.set_title("path (earth frame NED)")
        ax.legend(loc="upper left", bbox_to_anchor=(0.0, 1.0))

        ax2 = fig.add_subplot(1, 2, 2)
        tr = stats["transient_s"]
        if len(t):
            shade_transient(ax2, float(t[0]), tr, label=f"start transient (first {tr:g} s)")
        ax2.plot(t, err, color="tab:blue", lw=1.3, label="position error")
        if stats["mean_error_after_transient_m"] is not None:
            t1 = float(t[0]) + tr
            ax2.hlines(stats["mean_error_after_transient_m"], t1, t[-1], colors="tab:green",
                       linestyles="--", lw=1.3,
                       label=f"mean after {tr:g} s: {stats['mean_error_after_transient_m']:.3f} m")
            ax2.hlines(stats["max_error_after_transient_m"], t1, t[-1], colors="tab:red",
                       linestyles=":", lw=1.5,
                       label=f"max after {tr:g} s: {stats['max_error_after_transient_m']:.3f} m")
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("position error (m)")
        ax2.set_ylim(bottom=0.0)
        ax2.set_title(f"position error: mean {stats['mean_error_m']:.3f} m, "
                      f"max {stats['max_error_m']:.3f} m" if stats["mean_error_m"] is not None
                      else "position error")
        ax2.grid(True, alpha=0.4)
        ax2.legend(loc="upper right")
        fig.suptitle(title)
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
