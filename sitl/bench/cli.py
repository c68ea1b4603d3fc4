"""rov-bench entry point: dispatches to one module per benchmark.

Each bench module in :mod:`sitl.bench` defines ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Configuration errors end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from companion.ui import cliargs
from companion.config import ConfigError

__all__ = ["main", "build_parser", "BENCHES"]

#: bench name -> module implementing it
BENCHES: dict[str, str] = {
    "plant": "sitl.bench.openloop",
    "paper": "sitl.bench.paper",
    "allocation": "sitl.bench.allocator_speed",
    "solver": "sitl.bench.solver",
    "loop": "sitl.bench.realtime",
    "faults": "sitl.bench.faults.bench",
    "ardusub": "sitl.bench.firmware.bench",
    "latency": "sitl.bench.latency",
    "mission": "sitl.bench.mission",
    "campaign": "sitl.bench.campaign",
    "l1-delay": "sitl.bench.l1_delay",
    "agreement": "sitl.bench.agreement",
    "pi": "sitl.bench.pi_budget",
}


def _available() -> dict[str, object]:
    mods = {}
    for name, path in BENCHES.items():
        try:
            mods[name] = importlib.import_module(path)
        except ModuleNotFoundError as exc:
            if exc.name != path:
                raise
    return mods


def build_parser(mods: dict[str, object] | None = None) -> argparse.ArgumentParser:
    """The rov-bench parser, one subcommand per available bench module."""
    mods = _available() if mods is None else mods
    parser = cliargs.Parser(prog="rov-bench",
                            description="benchmarks of the companion and the emulator, one per subcommand")
    sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH",
                                help=f"the bench to run: {', '.join(mods)}")
    for name, mod in mods.items():
        text = cliargs.plain(getattr(mod, "HELP", ""))
        p = sub.add_parser(name, help=text, description=text)
        mod.add_arguments(p)  # type: ignore[attr-defined]
    return parser


def main(argv: list[str] | None = None) -> int:
    from companion.ui.console import setup_logging

    setup_logging(logging.INFO)
    mods = _available()
    args = build_parser(mods).parse_args(argv)
    try:
        return int(mods[args.bench].run(args) or 0)  # type: ignore[attr-defined]
    except ConfigError as exc:
        print(f"rov-bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rov-bench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
