"""``rov-demo``: the companion flying the paper's sine in the ocean current, against rov-sitl.

Starts ``rov-sitl`` as its own process on a free loopback port, arms the vehicle from a
GCS client (as a pilot would), runs ``rov-companion`` (in this process, engage-now) at its real
rate, shows a live status line, and ends with a summary, a Rerun recording and a PNG plot.
Everything stays on 127.0.0.1 and stops by itself.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from companion.config import ConfigError
from sitl.process import sitl_process

__all__ = ["main"]

log = logging.getLogger("rov-demo")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rov-demo", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="seconds of flight (default 60)")
    p.add_argument("--scenario", default="current", help="disturbance condition (default current)")
    p.add_argument("--trajectory", default="sine", help="mission trajectory (default sine)")
    p.add_argument("--preset", default=None, help="controller preset (default: config/companion.yaml)")
    p.add_argument("--no-l1", action="store_true", help="NMPC alone")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for demo.rrd, demo.png, demo.json")
    p.add_argument("--depth", type=float, default=12.0,
                   help="start depth, m (default 12: the sine climbs 10 m above its start)")
    p.add_argument("--no-rerun", action="store_true", help="do not write the Rerun recording")
    return p


def _plot(path: Path, t: np.ndarray, x: np.ndarray, ref: np.ndarray, err: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "r--", label="reference")
    ax.plot(x[:, 0], x[:, 1], x[:, 2], "b", label="vehicle")
    ax.set_xlabel("x N (m)")
    ax.set_ylabel("y E (m)")
    ax.set_zlabel("z D (m)")
    ax.invert_zaxis()
    ax.legend()
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.plot(t, err)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("position error (m)")
    ax2.grid(True)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    from companion.loop import RateLoop
    from companion.service import Companion
    from companion.settings import load_companion_config
    from companion.supervisor import Mode
    from sitl.testing import MavClient

    if not (args.duration > 0):
        raise ConfigError(f"--duration {args.duration}: must be > 0 s")
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = dict(trajectory=args.trajectory, controller_preset=args.preset,
                     use_l1=False if args.no_l1 else None)
    load_companion_config("companion.yaml", **overrides)   # bad config: one line, before starting
    from sitl.disturbances import load_condition

    load_condition(args.scenario)      # unknown scenario: one-line error before anything starts
    telemetry = None
    with sitl_process(scenario=args.scenario, duration=args.duration + 60,
                      extra=["--depth", f"{args.depth:g}"]) as (sitl, url):
        port = int(url.rsplit(":", 1)[1])
        print(f"rov-demo: rov-sitl on {url} (scenario {args.scenario})", flush=True)
        cfg = load_companion_config("companion.yaml", connect=url, **overrides)
        if not args.no_rerun:
            from companion.telemetry import RerunTelemetry

            telemetry = RerunTelemetry.from_spec(["save", str(args.out / "demo.rrd")])
        companion = Companion(cfg, engage_now=True, telemetry=telemetry)
        history: list[tuple[float, np.ndarray, np.ndarray]] = []
        start = time.monotonic()
        engaged_at: list[float] = []
        with MavClient(port, source_system=250) as gcs:
            gcs.wait("HEARTBEAT")
            ack = gcs.arm()
            print(f"rov-demo: armed (ACK result {ack.result}); the companion engages now", flush=True)
            last_line = [0.0]

            def tick(now: float) -> None:
                rep = companion.tick(now)
                if companion.blocking_work:
                    companion.blocking_work = False
                    loop.resync()
                if rep.mode is Mode.ACTIVE and rep.x_ref is not None:
                    if not engaged_at:
                        engaged_at.append(now)
                    history.append((now - engaged_at[0], rep.x.copy(), rep.x_ref.copy()))
                    if engaged_at and now - engaged_at[0] >= args.duration:
                        companion.stop_requested = True
                if now - last_line[0] >= 0.5:
                    last_line[0] = now
                    err = np.linalg.norm(rep.x[:3] - rep.x_ref[:3]) if rep.x_ref is not None else float("nan")
                    flown = now - engaged_at[0] if engaged_at else 0.0
                    sys.stdout.write(f"\r  {rep.mode.value:9s} t={flown:5.1f}/{args.duration:.0f} s  "
                                     f"pos={np.array2string(rep.x[:3], precision=2, floatmode='fixed')}  "
                                     f"error={err:6.3f} m  tick={rep.tick_ms:5.1f} ms  "
                                     f"overruns={loop.stats.overruns}   ")
                    sys.stdout.flush()

            def should_stop() -> bool:
                if engaged_at and companion.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING):
                    if not companion.stop_requested:
                        log.error("rov-demo: the companion released: %s", companion.supervisor.release_cause)
                    return True
                if time.monotonic() - start > args.duration + 60:
                    log.error("rov-demo: time limit reached")
                    return True
                if sitl.poll() is not None:
                    log.error("rov-demo: rov-sitl exited")
                    return True
                return companion.stop_requested and companion.supervisor.mode not in (
                    Mode.ACTIVE, Mode.RELEASING)

            loop = RateLoop(cfg.period, tick, should_stop=should_stop)
            loop.run()
            print(flush=True)
            companion.shutdown()
            try:
                gcs.disarm()
            except (AssertionError, ConnectionError):
                log.warning("rov-demo: no disarm ACK")
        if not history:
            print("rov-demo: error: the companion never engaged", file=sys.stderr)
            return 1
        t = np.array([h[0] for h in history])
        x = np.array([h[1] for h in history])
        ref = np.array([h[2] for h in history])
        err = np.linalg.norm(x[:, :3] - ref[:, :3], axis=1)
        d = np.array(loop.stats.durations) * 1e3
        summary = {
            "trajectory": args.trajectory, "scenario": args.scenario, "duration_s": float(t[-1]),
            "controller": f"{companion.controller_cfg.preset}{' + L1' if cfg.use_l1 else ''}",
            "rate_hz": cfg.rate_hz, "mean_error_m": float(err.mean()), "max_error_m": float(err.max()),
            "final_error_m": float(err[-1]), "overruns": loop.stats.overruns, "ticks": loop.stats.ticks,
            "tick_ms_median": float(np.median(d)), "tick_ms_p99": float(np.percentile(d, 99)),
            "solver_failures": companion.counters.solver_failures,
            "releases": companion.counters.releases,
        }
        (args.out / "demo.json").write_text(json.dumps(summary, indent=2))
        _plot(args.out / "demo.png", t, x, ref, err,
              f"{args.trajectory} in {args.scenario}: mean error {err.mean():.3f} m ({summary['controller']})")
        print(f"rov-demo: flew {t[-1]:.1f} s of {args.trajectory} in {args.scenario}: mean position "
              f"error {err.mean():.3f} m, max {err.max():.3f} m, overruns {loop.stats.overruns}/"
              f"{loop.stats.ticks}, tick median {summary['tick_ms_median']:.1f} ms p99 "
              f"{summary['tick_ms_p99']:.1f} ms, solver failures {summary['solver_failures']}")
        wrote = [str(args.out / n) for n in ("demo.json", "demo.png")]
        if telemetry is not None:
            telemetry.close()
            wrote.append(str(args.out / "demo.rrd"))
        print(f"rov-demo: wrote {', '.join(wrote)}")
        early = {c: n for c, n in companion.counters.releases.items() if c != "stop requested"}
        if early:
            print(f"rov-demo: error: the companion released before the end: {early}", file=sys.stderr)
            return 1
        return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"rov-demo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nrov-demo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
