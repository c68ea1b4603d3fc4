"""``rov-bench faults``: the companion against rov-sitl through the fault proxy, in real time.

Every cell starts rov-sitl in its own process (two loopback ports: the companion's, behind a
:class:`sitl.link_faults.proxy.FaultProxy`, and the bench's own, where an observer reads the thrusters in
SERVO_OUTPUT_RAW at 50 Hz and a pilot sends arm / mode commands as system 251). This module is the
bench's entry point (``HELP``, :func:`add_arguments`, :func:`run`); the work is in

- :mod:`.harness`: the emulator process, the bench's clients, the companion process, the judging
  of the vehicle's PWM samples, the result dataclasses, JSON writing;
- :mod:`.link_cells`: loss / delay, blackout, emulator restart, companion kill -9;
- :mod:`.attack_cells`: the attack cells (``--cells attack:`` and ``clean-10min``, issue 13);
- :mod:`.handback_cells`: the handback cells (``--cells handback:``, issue 23);
- :mod:`.soak`: ``--soak MINUTES``, a long clean flight under load instead of the cells;
- :mod:`.fuzz`: ``--fuzz N``, N fuzz cases against each target instead of the cells.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

from sitl.bench.faults.attack_cells import (AttackCell, attack_cells, print_attack_table, run_attack_cell,
                                            run_stall_cell)
from sitl.bench.faults.fuzz import run_campaign
from sitl.bench.faults.handback_cells import HandbackCell, handback_cells, print_handback_table, run_handback_cell
from sitl.bench.faults.harness import AttackResult, Result, write_json
from sitl.bench.faults.link_cells import grid, print_link_table, run_cell, run_kill_cell

HELP = ("companion vs rov-sitl through a fault-injecting proxy (loss, delay, blackout, restart, kill -9, "
        "attacks, handback); --fuzz N; --soak MINUTES")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.ui import cliargs

    names = _all_names()
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/faults.json", metavar="FILE",
                   help="write the results here (default out/bench/faults.json)")
    p.add_argument("--quick", action="store_true", help="fewer cells, shorter flights (a couple of minutes)")
    p.add_argument("--flight", type=cliargs.positive_float, default=None, metavar="S",
                   help="s ACTIVE per loss/delay cell (default 15, quick 8)")
    p.add_argument("--seed", type=cliargs.seed, default=1, help="seed of the fault proxy and fuzz (default 1)")
    p.add_argument("--cells", nargs="*", default=None, metavar="TEXT", type=_cell_filter,
                   help="only the cells whose name contains one of these; cells: "
                        + ", ".join(names).replace("%", "%%"))
    p.add_argument("--fuzz", type=cliargs.positive_int, default=None, metavar="N",
                   help="run N fuzz cases (>= 1) per target instead of the fault grid")
    p.add_argument("--soak", type=cliargs.positive_float, default=None, metavar="MINUTES",
                   help="instead of the cells: one clean flight of MINUTES min ACTIVE (realistic sensors, "
                        "10 %% loss, --hogs busy loops at nice 0): false releases and the tick's p99")
    p.add_argument("--hogs", type=cliargs.int_in(0, 16, "a number of hogs"), default=1, metavar="N",
                   help="busy-loop processes at nice 0 during --soak (default 1)")


def _all_names() -> list[str]:
    return [c.name for c in grid(False)] + [c.name for c in attack_cells(False)] \
        + [c.name for c in handback_cells(False)]


def _cell_filter(text: str) -> str:
    """A --cells filter must match at least one cell of the full grid."""
    if not any(text in n for n in _all_names()):
        raise argparse.ArgumentTypeError(
            f"{text!r} matches no cell (cells: {', '.join(_all_names())})")
    return text


def run(args: argparse.Namespace) -> int:
    import logging

    from sitl.bench import quiet_logs

    os.environ.setdefault("MAVLINK20", "1")
    # the companion's and the emulator's warnings only, put back after (an in-process caller,
    # e.g. a test, keeps its own levels)
    with quiet_logs("companion", "sitl", level=logging.WARNING):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    args.json.parent.mkdir(parents=True, exist_ok=True)
    if args.fuzz is not None:
        return run_campaign(args)
    if args.soak is not None:
        from sitl.bench.faults.soak import print_soak, run_soak, soak_payload

        try:
            res = run_soak(args)
        except Exception as exc:  # noqa: BLE001 - reported like a broken cell
            res = AttackResult(f"soak {args.soak:g} min", "")
            res.fail(f"{type(exc).__name__}: {exc}")
        print_soak(res)
        write_json(args.json, soak_payload(res, args))
        print(f"wrote {args.json}")
        return 0 if res.ok else 1
    flight = args.flight if args.flight is not None else (8.0 if args.quick else 15.0)
    cells: list[Any] = grid(args.quick) + attack_cells(args.quick) + handback_cells(args.quick)
    if args.cells:
        cells = [c for c in cells if any(s in c.name for s in args.cells)]
    results = []
    attacks: list[AttackResult] = []
    handbacks: list[AttackResult] = []
    t0 = time.monotonic()
    from companion.ui.console import Progress

    progress = Progress(len(cells), "rov-bench faults")

    def say(line: str) -> None:
        """Print above the live progress line (erased first, drawn again after)."""
        progress.status.erase()
        print(line, flush=True)
        progress.status.redraw()

    with progress:
        for c in cells:
            say(f"rov-bench faults: {c.name} ...")
            if isinstance(c, HandbackCell):
                try:
                    a = run_handback_cell(c, args)
                except Exception as exc:  # noqa: BLE001 - one broken cell is reported, the rest goes on
                    a = AttackResult(c.name, c.rule)
                    a.fail(f"{type(exc).__name__}: {exc}")
                handbacks.append(a)
                state = ("ok" if a.ok else "NOT OK") + ("" if a.ran else ", INCOMPLETE")
                say(f"  {a.wall_s:.0f} s, {state}; {'; '.join(a.notes)}")
                progress.advance(1, f"last: {c.name}, {state}")
                continue
            if isinstance(c, AttackCell):
                try:
                    a = run_stall_cell(c, args) if c.attack == "stall-5s" else run_attack_cell(c, args)
                except Exception as exc:  # noqa: BLE001 - one broken cell is reported, the rest goes on
                    a = AttackResult(c.name, c.rule)
                    a.fail(f"{type(exc).__name__}: {exc}")
                attacks.append(a)
                state = ("ok" if a.ok else "NOT OK") + ("" if a.ran else ", INCOMPLETE")
                say(f"  {a.wall_s:.0f} s, {state}; {'; '.join(a.notes)}")
                progress.advance(1, f"last: {c.name}, {state}")
                continue
            try:
                r = run_kill_cell(args) if c.kind == "kill" else run_cell(c, args, flight)
            except Exception as exc:  # noqa: BLE001 - one broken cell is reported, the grid goes on
                r = Result(c.name)
                r.fail(f"{type(exc).__name__}: {exc}")
            results.append(r)
            state = ("ran" if r.ok else "INCOMPLETE") + (", safe" if r.safe else ", UNSAFE")
            say(f"  {r.wall_s:.0f} s, {state}; {'; '.join(r.notes)}")
            progress.advance(1, f"last: {c.name}, {state}")
    print_link_table(results, t0)
    if attacks:
        print_attack_table(attacks)
    if handbacks:
        print_handback_table(handbacks)
    payload = {"flight_s": flight, "seed": args.seed, "quick": args.quick,
               "cells": [r.__dict__ for r in results], "attacks": [a.__dict__ for a in attacks],
               "handback": [a.__dict__ for a in handbacks]}
    write_json(args.json, payload)
    print(f"wrote {args.json}")
    return 0 if all(r.safe for r in results) and all(a.ok for a in attacks + handbacks) else 1
