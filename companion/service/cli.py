"""``rov-companion``: run the autopilot service, compile its solver, or restore a vehicle.

    rov-companion [run] [--config FILE] [--connect URL] [--engage-now] [--rerun spawn|save FILE|connect URL]
    rov-companion build [--config FILE]
    rov-companion restore-vehicle [--connect URL]

Bad input (a config, a connection string, a signing key) ends with one line on stderr and exit
status 2. A vehicle that cannot be controlled safely does not end ``run``: it stays in PREFLIGHT,
says the one-line fix (journal, STATUSTEXT, the page, the status line) and reads the parameters
again once one changes (companion.service.refusal).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.ui import cliargs
from companion.config import ConfigError
from companion.ui.console import add_log_file, position_text, setup_logging, shown_position
from companion.safety.handback import SafeModeRequest
from companion.vehicle.link import Link, LinkError
from companion.service.loop import RateLoop
from companion.vehicle.ardusub import PWM_NEUTRAL, is_passthrough, mode_name, motor_function, passthrough_motor
from companion.vehicle.preflight import PreflightError
from companion.service.sdnotify import Notifier
from companion.service.settings import OUTPUTS, TRAJECTORIES, load_companion_config

__all__ = ["main", "run_service", "restore_vehicle"]

log = logging.getLogger("rov-companion")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=cliargs.input_file, default=Path("companion.yaml"), metavar="FILE",
                   help="service config, relative to the current folder (default: companion.yaml of "
                        "the config folder, /etc/rov-companion on the Pi)")
    p.add_argument("--connect", default=None, metavar="URL",
                   help="pymavlink connection string (BlueOS: tcp:127.0.0.1:5777, rov-sitl: tcp:127.0.0.1:5760)")
    p.add_argument("--source-system", type=cliargs.int_in(1, 255, "a MAVLink system id"), default=None,
                   metavar="ID", help="MAVLink system id to send as, 1-255 (default: link.source_system, 255)")
    p.add_argument("--signing-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key file (mode 600; overrides link.signing_key): sign what "
                        "is sent, refuse unsigned or wrongly signed vehicle frames")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--log-file", type=cliargs.output_file, default=None, metavar="FILE",
                   help="also log to FILE (rotated at 5 MB, 3 kept; the BlueOS extension's logs folder)")


def build_parser() -> argparse.ArgumentParser:
    presets = cliargs.preset_names()
    parser = cliargs.Parser(prog="rov-companion", description=cliargs.plain(__doc__.splitlines()[0]))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                help="run (the default), build or restore-vehicle")
    run = sub.add_parser("run", help="run the service (default)",
                         description="run the autopilot service (the default command)")
    for p in (parser, run):
        _common(p)
        p.add_argument("--engage-now", action="store_true",
                       help="engage once as soon as the vehicle is armed (bench use), instead of on GUIDED")
        p.add_argument("--rerun", nargs="+", metavar=("spawn|save|connect", "ARG"), default=None,
                       action=cliargs.RerunSpec,
                       help="live telemetry: 'spawn', 'save FILE.rrd' (its folder must exist) or "
                            "'connect [URL]'")
        p.add_argument("--duration", type=cliargs.positive_float, default=None, metavar="S",
                       help="stop after S seconds (> 0; default: run until SIGTERM)")
        p.add_argument("--trajectory", default=None, choices=TRAJECTORIES, metavar="NAME",
                       help=cliargs.choices_help("override mission.trajectory", TRAJECTORIES))
        p.add_argument("--preset", default=None, choices=presets, metavar="NAME",
                       help=cliargs.choices_help("override controller.preset", presets))
        p.add_argument("--no-l1", action="store_true", help="NMPC alone")
        p.add_argument("--output", choices=OUTPUTS, default=None,
                       help=cliargs.choices_help("override output.mode", OUTPUTS))
        p.add_argument("--status-period", type=cliargs.non_negative_float, default=1.0, metavar="S",
                       help="s between status lines (default 1; 0: none)")
    b = sub.add_parser("build", help="compile the NMPC code ahead of time (cached on disk)",
                       description="compile the NMPC code ahead of time (cached on disk)")
    _common(b)
    r = sub.add_parser("restore-vehicle", help="put SERVO1..8_FUNCTION back to Motor1..8 after a crash",
                       description="put SERVO1..8_FUNCTION back to Motor1..8 after a crash")
    _common(r)
    r.add_argument("--timeout", type=cliargs.positive_float, default=10.0, metavar="S",
                   help="s to wait for the vehicle (default 10)")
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
        from companion.vehicle.link import parse_endpoint

        parse_endpoint(args.connect)
    return load_companion_config(args.config, **overrides)


def _telemetry(spec: list[str] | None):
    if not spec:
        return None
    from companion.ui.telemetry import RerunTelemetry

    return RerunTelemetry.from_spec(spec)


def status_text(companion: Any, rep: Any, overruns: int) -> str:
    """The one-line status, in the pilot's words: supervisor mode, armed, the vehicle's mode,
    position and the believed tracking error (none in PREFLIGHT: :func:`shown_position`), loop
    overruns, a held preflight refusal."""

    vm = companion.vehicle_mode
    shown = shown_position(rep.mode, companion.gates.has_position, rep.x)
    err = None
    if shown is not None and rep.x_ref is not None:
        err = float(np.linalg.norm(rep.x[:3] - rep.x_ref[:3]))
    pos = position_text(shown, believed_error=err)
    lat = ""
    if getattr(rep, "rtt_ms", None) is not None:
        lat += f"  rtt {rep.rtt_ms:.0f} ms"
    if getattr(rep, "telemetry_age_ms", None) is not None:
        lat += f"  age {rep.telemetry_age_ms:.0f} ms"
    item = getattr(rep, "mission_item", None)
    item = f"  {item}" if item else ""
    refusal = getattr(getattr(companion, "refusal", None), "line", "")
    if refusal:
        item += f"  refused: {refusal}"
    return (f"{companion.supervisor.mode.value:9s} {'armed' if companion.armed else 'disarmed':8s} "
            f"{mode_name(vm) if vm is not None else '-':8s} {pos}{lat}  overruns {overruns}{item}")


def start_web(companion: Any):
    """The companion's web page (``web.enabled``) in its own thread; None when off or when it
    cannot listen (one ERROR line: the service flies the same without it)."""
    cfg = companion.cfg
    if not cfg.web_enabled:
        return None
    from companion.web.app import create_app
    from companion.web.server import WebError, WebServer

    app, _stats = create_app(companion.web, lambda: companion.cfg)
    server = WebServer(app, cfg.web_host, cfg.web_port)
    try:
        server.start()
    except WebError as exc:
        log.error("%s: flying without the page", exc)
        return None
    return server


def run_service(args: argparse.Namespace) -> int:
    from companion.ui.console import StatusLine
    from companion.service.companion import Companion
    from companion.safety.supervisor import Mode

    cfg = _load(args)
    # a preflight refusal holds the service in PREFLIGHT, saying the fix, until the parameter is
    # fixed (companion.service.refusal): no exit for systemd to restart into the same refusal
    companion = Companion(cfg, engage_now=args.engage_now, telemetry=_telemetry(args.rerun),
                          stay_up_on_refusal=True)
    notifier = Notifier()
    web = None

    def keepalive() -> None:     # a long first compile under systemd: still starting, not hung
        notifier.send("EXTEND_TIMEOUT_USEC=10000000")
        notifier.watchdog()

    notifier.status("building the controller")
    companion.build.keepalive = keepalive
    companion.prepare(StatusLine())
    companion.link.keepalive = notifier.watchdog      # alive (not healthy) while a wait blocks
    web = start_web(companion)
    stop = {"signal": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["signal"] = signum
        companion.stop_requested = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    start = time.monotonic()
    status = StatusLine(every=args.status_period or 1.0)
    last_status = [-1e9]

    def tick(now: float) -> None:
        if args.duration is not None and now - start >= args.duration:
            companion.stop_requested = True
        rep = companion.tick(now)
        if companion.blocking_work:
            companion.blocking_work = False
            loop.resync()
        notifier.watchdog()       # the loop is alive, whatever the mode (waiting for a link too)
        if args.status_period and now - last_status[0] >= min(args.status_period, 0.2):
            last_status[0] = now
            line = status_text(companion, rep, loop.stats.overruns)
            status.show(line)
            notifier.status(line)

    def should_stop() -> bool:
        if not companion.stop_requested:
            return False
        mode = companion.supervisor.mode
        return mode not in (Mode.ACTIVE, Mode.RELEASING) and not (
            companion.output is not None and companion.output.in_passthrough and companion.link.is_open)

    loop = RateLoop(cfg.period, tick, should_stop=should_stop, between=companion.between_ticks)
    notifier.ready()
    notifier.status(f"waiting for the autopilot on {cfg.connect}")
    log.info("connecting to %s at %.0f Hz, output %s, engage %s", cfg.connect, cfg.rate_hz, cfg.output,
             "as soon as the vehicle is armed" if args.engage_now
             else f"when the pilot selects {mode_name(cfg.engage_mode)} while armed")
    try:
        loop.run(max_seconds=(args.duration + 10.0) if args.duration is not None else None)
    finally:
        notifier.stopping()
        companion.shutdown()
        if web is not None:
            web.stop()
        status.close()
        if companion.telemetry is not None:
            companion.telemetry.close()
    st = loop.stats
    durations = st.durations * 1e3 if st.durations.size else np.zeros(1)
    releases = ", ".join(f"{c} x{n}" for c, n in companion.counters.releases.items()) or "none"
    unsigned, bad_sig = companion.link.refused
    print(f"rov-companion: {st.ticks} ticks, {st.overruns} overruns, tick median "
          f"{np.median(durations):.2f} ms p99 {np.percentile(durations, 99):.2f} ms, "
          f"solver failures {companion.counters.solver_failures}, telemetry rejected "
          f"{companion.gates.rejected}, releases: {releases}; link: {companion.link.bad_frames} bad "
          f"frames, {companion.link.foreign} from other systems, {unsigned} unsigned and {bad_sig} "
          f"wrongly signed refused", file=sys.stderr)
    return 0


def restore_vehicle(args: argparse.Namespace) -> int:
    """Neutral on channels 9-16; the vehicle disarmed or in MANUAL (asked for, and confirmed);
    then SERVO1..8_FUNCTION from RCIN9..16 back to Motor1..8."""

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
            if is_passthrough(fn):
                fix[f"SERVO{s}_FUNCTION"] = float(motor_function(passthrough_motor(fn)))
        if not fix:
            print("rov-companion: SERVO1..8_FUNCTION already drive Motor1..8: nothing to restore")
            return 0
        link.send_motor_pwm({ch: PWM_NEUTRAL for ch in range(9, 17)})
        # ArduSub gets its motors back only disarmed or in MANUAL: armed in GUIDED it would fly
        # them to its stale target (companion.safety.handback)
        request = SafeModeRequest(link, cfg.release_mode)

        def safe() -> bool:
            return request.step(time.monotonic(), link.vehicle_armed, link.vehicle_mode)

        if not link.wait(safe, args.timeout / 2, on_message=request.on_message):
            print(f"rov-companion: error: the vehicle is armed in {mode_name(link.vehicle_mode or 0)} and did not "
                  f"switch to {mode_name(cfg.release_mode)}: not giving ArduSub its motors back (it would fly "
                  f"them); select {mode_name(cfg.release_mode)} or disarm, then run restore-vehicle again",
                  file=sys.stderr)
            return 1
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
    from companion.control.controller import build_controller_code

    cfg = _load(args)
    t = time.monotonic()
    info = build_controller_code(cfg)
    print(f"rov-companion: controller code ready in {time.monotonic() - t:.1f} s: {info}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(logging.DEBUG if args.verbose else logging.INFO)
    if args.log_file is not None:
        add_log_file(args.log_file)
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
