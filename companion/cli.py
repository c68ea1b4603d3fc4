"""``rov-companion``: run the autopilot service, compile its solver, or restore a vehicle.

    rov-companion [run] [--config FILE] [--connect URL] [--engage-now] [--rerun spawn|save FILE|connect URL]
    rov-companion build [--config FILE]
    rov-companion restore-vehicle [--connect URL]

Bad input (config, connection string, a vehicle that cannot be controlled safely) ends with one
line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from typing import Any

import numpy as np

from companion.config import ConfigError
from companion.link import Link, LinkError, PWM_NEUTRAL
from companion.loop import RateLoop
from companion.preflight import MOTOR_FUNCTION_BASE, RCIN_FUNCTION_BASE, PreflightError
from companion.sdnotify import Notifier
from companion.settings import load_companion_config

__all__ = ["main", "run_service", "restore_vehicle"]

log = logging.getLogger("rov-companion")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="companion.yaml",
                   help="service config (default: config/companion.yaml; /etc/rov-companion/companion.yaml on the Pi)")
    p.add_argument("--connect", default=None,
                   help="pymavlink connection string (BlueOS: tcp:127.0.0.1:5777, rov-sitl: tcp:127.0.0.1:5760)")
    p.add_argument("--source-system", type=int, default=None, help="MAVLink system id to send as (default 255)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key file (mode 600; overrides link.signing_key): sign what "
                        "is sent, refuse unsigned or wrongly signed vehicle frames")
    p.add_argument("-v", "--verbose", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rov-companion", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run the service (default)")
    for p in (parser, run):
        _common(p)
        p.add_argument("--engage-now", action="store_true",
                       help="engage once as soon as the vehicle is armed (bench use), instead of on GUIDED")
        p.add_argument("--rerun", nargs="+", metavar=("spawn|save|connect", "ARG"), default=None,
                       help="live telemetry: 'spawn', 'save FILE.rrd' or 'connect URL'")
        p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
        p.add_argument("--trajectory", default=None, help="override mission.trajectory")
        p.add_argument("--preset", default=None, help="override controller.preset")
        p.add_argument("--no-l1", action="store_true", help="NMPC alone")
        p.add_argument("--output", choices=["passthrough", "mixer"], default=None)
        p.add_argument("--status-period", type=float, default=1.0, help="s between status lines (0: none)")
    b = sub.add_parser("build", help="compile the NMPC code ahead of time (cached on disk)")
    _common(b)
    r = sub.add_parser("restore-vehicle", help="put SERVO1..8_FUNCTION back to Motor1..8 after a crash")
    _common(r)
    r.add_argument("--timeout", type=float, default=10.0)
    return parser


def _load(args: argparse.Namespace):
    overrides: dict[str, Any] = dict(connect=args.connect, source_system=args.source_system,
                                     signing_key=getattr(args, "signing_key", None))
    for key, attr in (("trajectory", "trajectory"), ("controller_preset", "preset"), ("output", "output")):
        if getattr(args, attr, None) is not None:
            overrides[key] = getattr(args, attr)
    if getattr(args, "no_l1", False):
        overrides["use_l1"] = False
    if args.connect is not None:
        from companion.link import parse_endpoint

        parse_endpoint(args.connect)
    return load_companion_config(args.config, **overrides)


def _telemetry(spec: list[str] | None):
    if not spec:
        return None
    from companion.telemetry import RerunTelemetry

    return RerunTelemetry.from_spec(spec)


def run_service(args: argparse.Namespace) -> int:
    from companion.service import Companion
    from companion.supervisor import Mode

    cfg = _load(args)
    companion = Companion(cfg, engage_now=args.engage_now, telemetry=_telemetry(args.rerun))
    notifier = Notifier()
    companion.link.keepalive = notifier.watchdog      # alive (not healthy) while a wait blocks
    stop = {"signal": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["signal"] = signum
        companion.stop_requested = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    start = time.monotonic()
    last_status = [-1e9]

    def tick(now: float) -> None:
        if args.duration is not None and now - start >= args.duration:
            companion.stop_requested = True
        rep = companion.tick(now)
        if companion.blocking_work:
            companion.blocking_work = False
            loop.resync()
        healthy = companion.link.is_open and companion.supervisor.mode not in (Mode.WAIT_LINK, Mode.FAILSAFE)
        if healthy:
            notifier.watchdog()
        if args.status_period and now - last_status[0] >= args.status_period:
            last_status[0] = now
            err = ""
            if rep.x_ref is not None and rep.x is not None:
                err = f" err {np.linalg.norm(rep.x[:3] - rep.x_ref[:3]):.3f} m"
            line = (f"{companion.supervisor.mode.value:9s} armed={int(companion.armed)} "
                    f"pos={np.round(rep.x[:3], 2) if rep.x is not None else '-'}{err} "
                    f"overruns={loop.stats.overruns}")
            notifier.status(line)
            print(line, file=sys.stderr, flush=True)

    def should_stop() -> bool:
        if not companion.stop_requested:
            return False
        mode = companion.supervisor.mode
        return mode not in (Mode.ACTIVE, Mode.RELEASING) and not (
            companion.output is not None and companion.output.in_passthrough and companion.link.is_open)

    loop = RateLoop(cfg.period, tick, should_stop=should_stop)
    notifier.ready()
    log.info("rov-companion: %s at %.0f Hz, output %s, engage %s", cfg.connect, cfg.rate_hz, cfg.output,
             "now" if args.engage_now else f"on mode {cfg.engage_mode}")
    try:
        loop.run(max_seconds=(args.duration + 10.0) if args.duration is not None else None)
    finally:
        notifier.stopping()
        companion.shutdown()
        if companion.telemetry is not None:
            companion.telemetry.close()
    st = loop.stats
    durations = np.array(st.durations) * 1e3 if st.durations else np.zeros(1)
    print(f"rov-companion: {st.ticks} ticks, {st.overruns} overruns, tick median "
          f"{np.median(durations):.2f} ms p99 {np.percentile(durations, 99):.2f} ms, "
          f"solver failures {companion.counters.solver_failures}, telemetry rejected "
          f"{companion.estimator.rejected}, releases {companion.counters.releases}, link bad frames "
          f"{companion.link.bad_frames} foreign {companion.link.foreign} refused by signing "
          f"(unsigned, bad signature) {companion.link.refused}", file=sys.stderr)
    return 0


def restore_vehicle(args: argparse.Namespace) -> int:
    """Neutral on channels 9-16, then SERVO1..8_FUNCTION from RCIN9..16 back to Motor1..8."""
    cfg = _load(args)
    link = Link(cfg.connect, source_system=cfg.source_system, target_system=cfg.target_system,
                target_component=cfg.target_component, signing_key=cfg.signing_key)
    link.open()
    try:
        if not link.wait(lambda: link.vehicle_heartbeat is not None, args.timeout):
            print(f"rov-companion: error: no heartbeat from the vehicle on {cfg.connect} "
                  f"within {args.timeout:g} s", file=sys.stderr)
            return 1
        names = [f"SERVO{s}_FUNCTION" for s in range(1, 9)]
        got = link.read_params(names, timeout=args.timeout / 2)
        if len(got) < 8:
            print("rov-companion: error: the vehicle did not answer for all SERVOn_FUNCTION parameters",
                  file=sys.stderr)
            return 1
        fix = {}
        for s in range(1, 9):
            fn = int(got[f"SERVO{s}_FUNCTION"])
            if RCIN_FUNCTION_BASE + 9 <= fn <= RCIN_FUNCTION_BASE + 16:
                fix[f"SERVO{s}_FUNCTION"] = float(MOTOR_FUNCTION_BASE + fn - RCIN_FUNCTION_BASE - 8)
        if not fix:
            print("rov-companion: SERVO1..8_FUNCTION already drive Motor1..8: nothing to restore")
            return 0
        link.send_motor_pwm({ch: PWM_NEUTRAL for ch in range(9, 17)})
        ok = link.write_params(fix, timeout=args.timeout / 2)
        link.release_channels(range(9, 17))
        if not ok:
            print("rov-companion: error: SERVO functions not confirmed by the vehicle", file=sys.stderr)
            return 1
        print(f"rov-companion: restored {', '.join(f'{k}={int(v)}' for k, v in fix.items())}")
        return 0
    finally:
        link.close()


def build(args: argparse.Namespace) -> int:
    from companion.control import build_controller_code

    cfg = _load(args)
    t = time.monotonic()
    info = build_controller_code(cfg)
    print(f"rov-companion: controller code ready in {time.monotonic() - t:.1f} s: {info}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "build":
            return build(args)
        if args.command == "restore-vehicle":
            return restore_vehicle(args)
        return run_service(args)
    except (ConfigError, LinkError, PreflightError) as exc:
        print(f"rov-companion: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
