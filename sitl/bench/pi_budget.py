"""``rov-bench pi``: what the companion's tick costs on a Raspberry Pi 4, from a measurement
(issue 26, item 4).

No Pi is at hand and this VM has no hardware counters, so the estimate is a calibrated ratio.
A workload whose time on a Pi 4 is published (``config/bench/pi4.yaml``: the n-body benchmark,
5 000 000 steps, 158.3 s in CPython and 1.74 s in C at 1.5 GHz) is run here, in both forms.
That gives two per-core ratios, Pi 4 time over this machine's time::

    r_py = (python_s / steps) / (python time per step here)
    r_c  = (c_s / steps)      / (C time per step here)

The tick measured by ``rov-bench loop`` (its JSON: ``tick_call_ms``, the whole call that
holds the loop's thread, Rerun and the page's snapshot included, plus ``between_ms``, the
frames handled just before it, median with median and p99 with p99) is then split into its compiled part, the
controller's solve (``solve_ms``: generated C and HPIPM), and the rest, which is interpreted
(MAVLink parse, filter, checks, reference, output). Each part is scaled by its own ratio::

    tick_pi = (tick - solve) r_py + solve r_c          (median, and p99 with the p99s)

and the bound ``tick_p99 * max(r_py, r_c)`` is printed beside it. The rate that fits is the
highest whose period the tick's p99 fills to at most ``margin`` (30 %). That rate must also be
a whole number of periods in the preset's ``nmpc.dt``: 20, 40, 60 Hz at 0.05 s.

Assumptions, as printed with the result:

- the interpreted part of the tick scales like CPython on n-body, and the compiled part like
  C on n-body. The tick's Python is call- and allocation-heavy, not arithmetic, so this is a
  first-order model, not a prediction to the percent;
- the published page gives neither its programs nor its Python version. The bench runs its own
  plain form of each (one pass over the body pairs per step; C at ``-O2``, no SIMD). If the Pi
  ran an older CPython (Raspberry Pi OS had 3.7 in 2020), ``r_py`` counts that version's
  slowness against the Pi too, so the estimate errs on the slow side;
- the loop's p99 on this VM includes the VM's own scheduling noise, which is scaled with it.

The two n-body forms are checked against each other and against the benchmark's published
energies (-0.169075164 before, -0.169087605 after 1000 steps), so the calibration runs the
benchmark's arithmetic and not something cheaper.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from companion.config import ConfigError, read_yaml
from companion.ui import cliargs

HELP = ("a Raspberry Pi 4's tick from this machine's: n-body (published Pi 4 times) run here in "
        "CPython and C, the ratios applied to a rov-bench loop JSON; the rate that fits")

__all__ = ["HELP", "add_arguments", "run", "nbody_python", "nbody_c", "Pi4", "load_pi4",
           "estimate", "fitting_rate"]

_SOLAR_MASS = 4.0 * math.pi * math.pi
_DAYS = 365.24
#: the Sun, Jupiter, Saturn, Uranus, Neptune: position (AU), velocity (AU/day), mass (solar)
_BODIES = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),
    ((4.84143144246472090e+00, -1.16032004402742839e+00, -1.03622044471123109e-01),
     (1.66007664274403694e-03, 7.69901118419740425e-03, -6.90460016972063023e-05),
     9.54791938424326609e-04),
    ((8.34336671824457987e+00, 4.12479856412430479e+00, -4.03523417114321381e-01),
     (-2.76742510726862411e-03, 4.99852801234917238e-03, 2.30417297573763929e-05),
     2.85885980666130812e-04),
    ((1.28943695621391310e+01, -1.51111514016986312e+01, -2.23307578892655734e-01),
     (2.96460137564761618e-03, 2.37847173959480950e-03, -2.96589568540237556e-05),
     4.36624404335156298e-05),
    ((1.53796971148509165e+01, -2.59193146099879641e+01, 1.79258772950371181e-01),
     (2.68067772490389322e-03, 1.62824170038242295e-03, -9.51592254519715870e-05),
     5.15138902046611451e-05),
)
#: the benchmark's energies before and after 1000 steps (its published output, 9 decimals)
ENERGY_1000 = (-0.169075164, -0.169087605)


def _state() -> tuple[list[list[float]], list[list[float]], list[float]]:
    pos = [list(p) for p, _, _ in _BODIES]
    vel = [[c * _DAYS for c in v] for _, v, _ in _BODIES]
    mass = [m * _SOLAR_MASS for _, _, m in _BODIES]
    # the Sun moves so that the total momentum is zero
    for k in range(3):
        vel[0][k] = -sum(vel[i][k] * mass[i] for i in range(1, 5)) / _SOLAR_MASS
    return pos, vel, mass


def _energy(pos, vel, mass) -> float:
    e = 0.0
    for i in range(5):
        e += 0.5 * mass[i] * sum(c * c for c in vel[i])
        for j in range(i + 1, 5):
            d = math.sqrt(sum((pos[i][k] - pos[j][k]) ** 2 for k in range(3)))
            e -= mass[i] * mass[j] / d
    return e


def nbody_python(steps: int, dt: float = 0.01) -> tuple[float, float, float]:
    """Energy before, energy after ``steps`` steps, and the seconds the steps took (CPython)."""
    pos, vel, mass = _state()
    e0 = _energy(pos, vel, mass)
    pairs = [(pos[i], vel[i], mass[i], pos[j], vel[j], mass[j])
             for i in range(5) for j in range(i + 1, 5)]
    bodies = list(zip(pos, vel))
    t0 = time.perf_counter()
    for _ in range(steps):
        for p1, v1, m1, p2, v2, m2 in pairs:
            dx = p1[0] - p2[0]
            dy = p1[1] - p2[1]
            dz = p1[2] - p2[2]
            d2 = dx * dx + dy * dy + dz * dz
            mag = dt / (d2 * math.sqrt(d2))
            b1 = m1 * mag
            b2 = m2 * mag
            v1[0] -= dx * b2
            v1[1] -= dy * b2
            v1[2] -= dz * b2
            v2[0] += dx * b1
            v2[1] += dy * b1
            v2[2] += dz * b1
        for p, v in bodies:
            p[0] += dt * v[0]
            p[1] += dt * v[1]
            p[2] += dt * v[2]
    seconds = time.perf_counter() - t0
    return e0, _energy(pos, vel, mass), seconds


def _c_source() -> str:
    init = ",\n".join(
        "{{{{{:.17e}, {:.17e}, {:.17e}}}, {{{:.17e}, {:.17e}, {:.17e}}}, {:.17e}}}".format(
            *p, *v, m) for p, v, m in _BODIES)
    return f"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
typedef struct {{ double p[3], v[3], m; }} body;
static body b[5] = {{
{init}
}};
static double energy(void) {{
    double e = 0.0;
    for (int i = 0; i < 5; i++) {{
        e += 0.5 * b[i].m * (b[i].v[0]*b[i].v[0] + b[i].v[1]*b[i].v[1] + b[i].v[2]*b[i].v[2]);
        for (int j = i + 1; j < 5; j++) {{
            double d[3] = {{b[i].p[0]-b[j].p[0], b[i].p[1]-b[j].p[1], b[i].p[2]-b[j].p[2]}};
            e -= b[i].m * b[j].m / sqrt(d[0]*d[0] + d[1]*d[1] + d[2]*d[2]);
        }}
    }}
    return e;
}}
int main(int argc, char **argv) {{
    long steps = argc > 1 ? atol(argv[1]) : 1000;
    const double dt = 0.01, sm = {_SOLAR_MASS!r}, days = {_DAYS!r};
    for (int i = 0; i < 5; i++) {{
        b[i].m *= sm;
        for (int k = 0; k < 3; k++) b[i].v[k] *= days;
    }}
    for (int k = 0; k < 3; k++) {{
        double s = 0.0;
        for (int i = 1; i < 5; i++) s += b[i].v[k] * b[i].m;
        b[0].v[k] = -s / sm;
    }}
    double e0 = energy();
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long n = 0; n < steps; n++) {{
        for (int i = 0; i < 5; i++)
            for (int j = i + 1; j < 5; j++) {{
                double dx = b[i].p[0]-b[j].p[0], dy = b[i].p[1]-b[j].p[1], dz = b[i].p[2]-b[j].p[2];
                double d2 = dx*dx + dy*dy + dz*dz, mag = dt / (d2 * sqrt(d2));
                double bi = b[i].m * mag, bj = b[j].m * mag;
                b[i].v[0] -= dx * bj; b[i].v[1] -= dy * bj; b[i].v[2] -= dz * bj;
                b[j].v[0] += dx * bi; b[j].v[1] += dy * bi; b[j].v[2] += dz * bi;
            }}
        for (int i = 0; i < 5; i++)
            for (int k = 0; k < 3; k++) b[i].p[k] += dt * b[i].v[k];
    }}
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%.17g %.17g %.9f\\n", e0, energy(),
           (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec));
    return 0;
}}
"""


def nbody_c(steps: int, workdir: Path, compiler: str | None = None) -> tuple[float, float, float]:
    """The same in C (``gcc -O2``): energy before, after, and the seconds the steps took.
    Raises ConfigError (one line) when there is no C compiler or it fails."""
    cc = compiler or os.environ.get("CC") or "gcc"
    if shutil.which(cc) is None:
        raise ConfigError(f"no C compiler {cc!r}: rov-bench pi compiles the C n-body (install gcc)")
    src, exe = workdir / "nbody.c", workdir / "nbody"
    if not exe.exists():
        src.write_text(_c_source())
        done = subprocess.run([cc, "-O2", "-o", str(exe), str(src), "-lm"], capture_output=True,
                              text=True, timeout=120)
        if done.returncode != 0:
            first = (done.stderr.strip().splitlines() or ["no message"])[0]
            raise ConfigError(f"{cc} could not compile the C n-body: {first}")
    out = subprocess.run([str(exe), str(int(steps))], capture_output=True, text=True, timeout=600,
                         check=True).stdout.split()
    return float(out[0]), float(out[1]), float(out[2])


@dataclass(frozen=True)
class Pi4:
    """The published Pi 4 run (``config/bench/pi4.yaml``)."""

    board: str
    steps: int
    c_s: float
    python_s: float
    margin: float


def load_pi4(path: str | os.PathLike[str] = "bench/pi4.yaml") -> Pi4:
    root = read_yaml(path)
    root.only(["board", "steps", "c_s", "python_s", "margin"])
    return Pi4(root.string("board"), root.integer("steps", 1, 10 ** 10),
               root.number("c_s", 1e-6, 1e6), root.number("python_s", 1e-6, 1e6),
               root.number("margin", 0.01, 1.0))


def estimate(loop: dict, r_py: float, r_c: float) -> dict:
    """The tick on the Pi from a ``rov-bench loop`` result (module doc): median and p99 by the
    split, the p99 bound by the larger ratio."""
    def part(key: str, stat: str) -> float:
        entry = loop.get(key)
        v = entry.get(stat) if isinstance(entry, dict) else None
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"the loop JSON has no finite {key}.{stat} (not a rov-bench loop result?)")
        return float(v)
    key = "tick_call_ms" if "tick_call_ms" in loop else "tick_ms"
    out: dict = {"tick_key": key}
    for stat in ("median", "p99"):
        # the frames handled just before the tick (companion.service.loop) hold the same thread
        between = part("between_ms", stat) if "between_ms" in loop else 0.0
        tick = part(key, stat) + between
        out[f"{stat}_between_ms"] = between
        solve = min(part("solve_ms", stat), tick)
        out[f"{stat}_ms"] = (tick - solve) * r_py + solve * r_c
        out[f"{stat}_interpreted_ms"], out[f"{stat}_compiled_ms"] = tick - solve, solve
    out["p99_bound_ms"] = (out["p99_interpreted_ms"] + out["p99_compiled_ms"]) * max(r_py, r_c)
    return out


def fitting_rate(p99_ms: float, margin: float, nmpc_dt: float, max_k: int = 10) -> float | None:
    """The highest rate ``k / nmpc_dt`` (k = 1..max_k) whose period the p99 fills to at most
    ``margin``; None when not even ``1 / nmpc_dt`` fits (a preset with a longer nmpc.dt is
    needed)."""
    best = None
    for k in range(1, max_k + 1):
        rate = k / nmpc_dt
        if p99_ms <= margin * 1e3 / rate:
            best = rate
    return best


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--loop-json", type=Path, default=Path("out/bench/loop.json"), metavar="FILE",
                   help="a rov-bench loop result (default out/bench/loop.json: run "
                        "'rov-bench loop --page-readers 0' first)")
    p.add_argument("--python-steps", type=cliargs.int_in(1000, 10 ** 8, " steps"), default=200000,
                   metavar="N", help="n-body steps timed in CPython (default 200000, about 1 s)")
    p.add_argument("--c-steps", type=cliargs.int_in(1000, 10 ** 9, " steps"), default=5000000,
                   metavar="N", help="n-body steps timed in C (default 5000000, the published count)")
    p.add_argument("--repeats", type=cliargs.int_in(1, 20, " repeats"), default=3, metavar="N",
                   help="the fastest of N timings of each (default 3)")
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/pi.json", metavar="FILE",
                   help="write the results here (default out/bench/pi.json)")


def _read_loop(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file: run 'rov-bench loop --page-readers 0' first, "
                          "or give --loop-json") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable JSON file ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a rov-bench loop result (a JSON object)")
    return data


def run(args: argparse.Namespace) -> int:
    from companion.control.controller import load_controller_config

    pi = load_pi4()
    loop = _read_loop(args.loop_json)
    preset = loop.get("preset")
    if not isinstance(preset, str):
        raise ConfigError(f"{args.loop_json}: no preset (not a rov-bench loop result?)")
    nmpc_dt = float(load_controller_config(preset=preset).nmpc.dt)
    py_s = c_s = math.inf
    with tempfile.TemporaryDirectory(prefix="rov-pi-") as tmp:
        for _ in range(args.repeats):
            py_s = min(py_s, nbody_python(args.python_steps)[2])
            c_s = min(c_s, nbody_c(args.c_steps, Path(tmp))[2])
        check = nbody_python(1000)[:2], nbody_c(1000, Path(tmp))[:2]
    for name, (a, b) in zip(("CPython", "C"), check):
        if abs(a - ENERGY_1000[0]) > 1e-9 or abs(b - ENERGY_1000[1]) > 1e-9:
            raise ConfigError(f"the {name} n-body gives energies {a:.9f} / {b:.9f} after 1000 steps, "
                              f"not the benchmark's {ENERGY_1000[0]} / {ENERGY_1000[1]}")
    r_py = (pi.python_s / pi.steps) / (py_s / args.python_steps)
    r_c = (pi.c_s / pi.steps) / (c_s / args.c_steps)
    est = estimate(loop, r_py, r_c)
    rate = fitting_rate(est["p99_ms"], pi.margin, nmpc_dt)
    rate_bound = fitting_rate(est["p99_bound_ms"], pi.margin, nmpc_dt)
    result = {
        "board": pi.board, "published": {"steps": pi.steps, "c_s": pi.c_s, "python_s": pi.python_s},
        "here": {"python_steps": args.python_steps, "python_s": py_s, "c_steps": args.c_steps, "c_s": c_s},
        "ratio_python": r_py, "ratio_c": r_c,
        "loop": {"file": str(args.loop_json), "rate_hz": loop.get("rate_hz"), "preset": preset,
                 "sensors": loop.get("sensors"), "tick_ms": loop.get("tick_ms"),
                 "solve_ms": loop.get("solve_ms")},
        "pi_tick_ms": est, "margin": pi.margin, "nmpc_dt": nmpc_dt,
        "rate_hz": rate, "rate_hz_by_bound": rate_bound,
        "rate_hz_any_dt": pi.margin * 1e3 / est["p99_ms"] if est["p99_ms"] > 0 else math.inf,
        "assumptions": ["interpreted part of the tick scales like CPython n-body, compiled part "
                        "(solve_ms) like C n-body", "the published programs and Python version "
                        "are unknown: plain forms run here", "the VM's scheduling noise in the "
                        "p99 is scaled with it"],
    }
    print(f"rov-bench pi: {pi.board}, from n-body ({pi.steps} steps: {pi.python_s:g} s CPython, "
          f"{pi.c_s:g} s C, published)")
    print(f"  here: CPython {1e6 * py_s / args.python_steps:.3f} us/step, C "
          f"{1e9 * c_s / args.c_steps:.1f} ns/step -> the Pi 4 is {r_py:.2f}x (interpreted) and "
          f"{r_c:.2f}x (compiled) slower per core")
    t, s = loop.get(est["tick_key"], {}), loop.get("solve_ms", {})
    print(f"  the loop ({args.loop_json}: {preset}, {loop.get('sensors')} sensors, "
          f"{loop.get('rate_hz')} Hz): {est['tick_key']} median {t.get('median', math.nan):.3f} / p99 "
          f"{t.get('p99', math.nan):.3f} ms, of which the solve {s.get('median', math.nan):.3f} / "
          f"{s.get('p99', math.nan):.3f} ms compiled")
    print(f"  on a Pi 4: tick median {est['median_ms']:.2f} ms, p99 {est['p99_ms']:.2f} ms "
          f"(bound, all at the larger ratio: p99 {est['p99_bound_ms']:.2f} ms)")
    def says(r):
        return (f"{r:g} Hz" if r is not None else
                f"none at nmpc.dt {nmpc_dt:g} s (needs a preset with a longer nmpc.dt)")
    print(f"  the highest rate with the p99 within {100 * pi.margin:.0f} % of the period "
          f"(whole periods in nmpc.dt {nmpc_dt:g} s): {says(rate)}; by the bound: {says(rate_bound)}; "
          f"at any nmpc.dt: {result['rate_hz_any_dt']:.1f} Hz")
    print("  assumptions: " + "; ".join(result["assumptions"]))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"  wrote {args.json}")
    return 0
