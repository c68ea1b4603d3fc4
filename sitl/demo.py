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

import numpy as np

from companion.ui import cliargs
from companion.config import ConfigError
from companion.ui.console import setup_logging
from sitl.bench.figures import demo_figure, error_stats, format_error_stats
from sitl.harness.process import free_port, sitl_process

__all__ = ["main"]

log = logging.getLogger("rov-demo")


def build_parser() -> argparse.ArgumentParser:
    from companion.service.settings import TRAJECTORIES as ALL
    from sitl.world.disturbances import condition_names

    # autopilot flies a mission uploaded from a GCS, which the demo has not: rov-bench mission does
    TRAJECTORIES = tuple(t for t in ALL if t != "autopilot")

    conditions = condition_names()
    presets = cliargs.preset_names()
    p = cliargs.Parser(prog="rov-demo", description=cliargs.plain(__doc__.split("\n\n")[0]))
    p.add_argument("--duration", type=cliargs.positive_float, default=60.0, metavar="S",
                   help="seconds of flight (> 0, default 60)")
    p.add_argument("--scenario", default="current", choices=conditions, metavar="NAME",
                   help=cliargs.choices_help("disturbance condition", conditions, "current"))
    p.add_argument("--trajectory", default="sine", choices=TRAJECTORIES, metavar="NAME",
                   help=cliargs.choices_help("mission trajectory", TRAJECTORIES, "sine"))
    p.add_argument("--preset", default=None, choices=presets, metavar="NAME",
                   help=cliargs.choices_help("controller preset", presets)
                   + " (default: config/companion.yaml)")
    p.add_argument("--no-l1", action="store_true", help="NMPC alone")
    p.add_argument("--out", type=cliargs.output_dir, default="out/demo", metavar="DIR",
                   help="folder for demo.rrd, demo.png, demo.json (default out/demo)")
    p.add_argument("--depth", type=cliargs.float_in(-1.0, 300.0, " m"), default=12.0, metavar="M",
                   help="start depth, m, in [-1, 300] (default 12: the sine climbs 10 m above its start)")
    p.add_argument("--sensors", default="realistic", metavar="NAME",
                   help="rov-sitl's sensor profile (config/sitl.yaml sensors.profiles; default "
                        "realistic: DVL-like 5 Hz fixes, noise, 30-40 ms of link, T200 lag; ideal: "
                        "the exact state at 50 Hz)")
    p.add_argument("--no-rerun", action="store_true", help="do not write the Rerun recording")
    return p


def true_error(truth_csv, ticks: list[tuple[float, float, np.ndarray]]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The true position error at each tick: rov-sitl's truth log (vehicle time) interpolated
    at the tick's vehicle time ``now - offset`` (the companion's vehicle clock), against the
    reference at the tick's own time. Returns (error, true positions, reference positions), one
    row per tick, or None without a usable log."""
    try:
        data = np.loadtxt(truth_csv, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError):
        return None
    if data.shape[0] < 2 or not ticks:
        return None
    tv = np.array([now - off for now, off, _ in ticks])
    p = np.column_stack([np.interp(tv, data[:, 0], data[:, c]) for c in (1, 2, 3)])
    ref = np.array([r for _, _, r in ticks])
    return np.linalg.norm(p - ref, axis=1), p, ref


def _result_name(result: int) -> str:
    from pymavlink import mavutil

    entry = mavutil.mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else f"result {result}"


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from companion.ui.console import StatusLine, position_text, shown_position
    from companion.service.loop import RateLoop
    from companion.service.companion import Companion
    from companion.service.settings import load_companion_config
    from companion.safety.supervisor import Mode
    from sitl.harness.clients import MavClient

    if not (args.duration > 0):
        raise ConfigError(f"--duration {args.duration}: must be > 0 s")
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = dict(trajectory=args.trajectory, controller_preset=args.preset,
                     use_l1=False if args.no_l1 else None)
    if args.sensors == "ideal":
        # the paper's exact state at 50 Hz with nothing late: the special case that flies the
        # samples as they are (config/companion.yaml ships the filter and the delay compensation
        # a real vehicle needs)
        overrides.update(state_filter="none", compensate_delay=False)
    load_companion_config("companion.yaml", **overrides)   # bad config: one line, before starting
    from sitl.world.disturbances import load_condition

    load_condition(args.scenario)      # unknown scenario: one-line error before anything starts
    from sitl.emulator.core import load_sitl_config, sensor_profile

    sensor_profile(load_sitl_config("sitl.yaml"), args.sensors)   # unknown profile: one line
    truth_csv = args.out / "truth.csv"
    telemetry = None
    port = free_port()
    url = f"tcp:127.0.0.1:{port}"
    cfg = load_companion_config("companion.yaml", connect=url, **overrides)
    companion = Companion(cfg, engage_now=True)
    # compiled (or loaded from the cache) before the vehicle exists, let alone is armed: ArduSub
    # disarms a vehicle that hears no pilot input for FS_PILOT_TIMEOUT (3 s)
    companion.prepare(StatusLine())
    with sitl_process(scenario=args.scenario, duration=args.duration + 60, port=port,
                      extra=["--depth", f"{args.depth:g}", "--sensors", args.sensors,
                             "--truth", str(truth_csv)]) as (sitl, url):
        print(f"rov-demo: rov-sitl on {url} (scenario {args.scenario}, sensors {args.sensors}, "
              f"start depth {args.depth:g} m)", flush=True)
        if not args.no_rerun:
            from companion.ui.telemetry import RerunTelemetry

            telemetry = RerunTelemetry.from_spec(["save", str(args.out / "demo.rrd")])
            companion.telemetry = telemetry
        history: list[tuple[float, np.ndarray, np.ndarray]] = []
        # for the true error: (companion time, vehicle clock offset, the reference now)
        truth_ticks: list[tuple[float, float, np.ndarray]] = []
        start = time.monotonic()
        engaged_at: list[float] = []
        status = StatusLine()
        failure: list[str] = []
        # the pilot's QGroundControl: the topside (255/190) whose heartbeat the companion needs
        with MavClient(port, source_system=255, source_component=190) as gcs:
            gcs.wait("HEARTBEAT")
            last_line = [-1.0]
            last_heartbeat = [-1.0]
            armed = [False]

            def arm_when_ready() -> None:
                # as a pilot would: arm once the companion has checked the vehicle (STANDBY), so
                # that nothing waits between the arming and the first override (ArduSub disarms
                # a vehicle that hears no pilot input for FS_PILOT_TIMEOUT)
                if armed[0] or companion.supervisor.mode is not Mode.STANDBY:
                    return
                armed[0] = True
                status.erase()
                ack = gcs.arm()
                if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
                    failure.append(f"the vehicle refused to arm ({_result_name(ack.result)})")
                    return
                print("rov-demo: the companion is ready; vehicle armed, engaging", flush=True)

            def tick(now: float) -> None:
                if now - last_heartbeat[0] >= 1.0:
                    last_heartbeat[0] = now
                    gcs.heartbeat()
                rep = companion.tick(now)
                if companion.blocking_work:
                    companion.blocking_work = False
                    loop.resync()
                arm_when_ready()
                if rep.mode is Mode.ACTIVE and rep.x_ref is not None:
                    if not engaged_at:
                        engaged_at.append(now)
                    history.append((now - engaged_at[0], rep.x.copy(), rep.x_ref.copy()))
                    off = companion.gates.clock.offset(now)
                    if off is not None and rep.p_ref_now is not None:
                        truth_ticks.append((now, off, rep.p_ref_now.copy()))
                    if engaged_at and now - engaged_at[0] >= args.duration:
                        companion.stop_requested = True
                if now - last_line[0] >= 0.2:
                    last_line[0] = now
                    shown = shown_position(rep.mode, companion.gates.has_position, rep.x)
                    err = float(np.linalg.norm(rep.x[:3] - rep.x_ref[:3])) \
                        if rep.x_ref is not None and shown is not None else None
                    flown = now - engaged_at[0] if engaged_at else 0.0
                    status.show(f"  {rep.mode.value:9s} t {flown:5.1f}/{args.duration:.0f} s  "
                                f"{position_text(shown, believed_error=err)}  tick {rep.tick_ms:5.1f} ms  "
                                f"overruns {loop.stats.overruns}")

            def should_stop() -> bool:
                if failure:
                    return True
                if engaged_at and companion.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING):
                    if not companion.stop_requested:
                        failure.append(f"the companion released: {companion.supervisor.release_cause}")
                    return True
                if not engaged_at and companion.disarm_reason is not None:
                    failure.append(f"{companion.disarm_reason}, before the companion engaged")
                    return True
                if time.monotonic() - start > args.duration + 60:
                    failure.append("time limit reached")
                    return True
                if sitl.poll() is not None:
                    failure.append("rov-sitl exited")
                    return True
                return companion.stop_requested and companion.supervisor.mode not in (
                    Mode.ACTIVE, Mode.RELEASING)

            loop = RateLoop(cfg.period, tick, should_stop=should_stop, between=companion.between_ticks)
            loop.run()
            status.close()
            companion.shutdown()
            if companion.armed:
                try:
                    gcs.disarm()
                except (AssertionError, ConnectionError):
                    log.warning("no answer to the disarm command")
        if failure:
            print(f"rov-demo: error: {failure[0]}", file=sys.stderr)
        if not history:
            if not failure:
                print("rov-demo: error: the companion never engaged", file=sys.stderr)
            return 1
        t = np.array([h[0] for h in history])
        x = np.array([h[1] for h in history])
        ref = np.array([h[2] for h in history])
        believed = np.linalg.norm(x[:, :3] - ref[:, :3], axis=1)
        true = true_error(truth_csv, truth_ticks)
        if true is not None and len(true[0]) == len(t):
            err, x, ref = true[0], np.c_[true[1], x[:, 3:]], np.c_[true[2], ref[:, 3:]]
        else:
            log.warning("no truth log from rov-sitl: the error shown is the companion's own estimate")
            err = believed
        d = np.array(loop.stats.durations) * 1e3
        summary = {
            "trajectory": args.trajectory, "scenario": args.scenario, "duration_s": float(t[-1]),
            "controller": f"{companion.controller_cfg.preset}{' + L1' if cfg.use_l1 else ''}",
            "sensors": args.sensors, "state_filter": cfg.state_filter,
            "compensate_delay": cfg.compensate_delay,
            "rate_hz": cfg.rate_hz, "mean_error_m": float(err.mean()), "max_error_m": float(err.max()),
            "estimated_mean_error_m": float(believed.mean()),
            **{k: v for k, v in error_stats(t, err).items() if "transient" in k},
            "final_error_m": float(err[-1]), "overruns": loop.stats.overruns, "ticks": loop.stats.ticks,
            "tick_ms_median": float(np.median(d)), "tick_ms_p99": float(np.percentile(d, 99)),
            "solver_failures": companion.counters.solver_failures,
            "releases": companion.counters.releases,
        }
        (args.out / "demo.json").write_text(json.dumps(summary, indent=2))
        demo_figure(args.out / "demo.png", t, x, ref, err,
                    f"{args.trajectory} in {args.scenario}: mean error {err.mean():.3f} m ({summary['controller']})")
        print(f"rov-demo: flew {t[-1]:.1f} s of {args.trajectory} in {args.scenario}: "
              f"{format_error_stats(error_stats(t, err))}, overruns {loop.stats.overruns}/"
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
    setup_logging(logging.WARNING)
    logging.getLogger("companion.codegen").setLevel(logging.INFO)     # the first run's compile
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
