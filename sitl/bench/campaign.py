"""``rov-bench campaign``: seeded robustness campaigns on Dask, from a laptop to a cluster.

A campaign file (:mod:`sitl.campaign.spec`) names grid and random axes, controllers, presets,
run length, seeds and a master seed; run ``index`` is one closed-loop simulation
(:func:`sitl.campaign.sim.fly`) fully determined by the file and the index. The runs execute on
``dask.distributed``: an embedded ``LocalCluster`` (``--workers``, default the machine's cores)
or an existing cluster (``--scheduler tcp://HOST:8786``). Each worker builds or loads the
controller code once before its first run (``Client.run``), the client writes every finished
row at once (:class:`sitl.campaign.store.RunStore`), so ``--resume`` continues an interrupted
campaign without redoing or losing a run. At the end: DIR/runs.parquet, DIR/summary.json
(failure rates over all runs and over the feasible ones), DIR/table.txt and the figures
(error_cdf.png, failure_by_axis.png, envelope.png: the pass rate against the current).

Dask and pyarrow come with the ``campaign`` extra; without it the bench says in one line how
to install it (exit 2).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import shlex
import time
from pathlib import Path

from companion.ui import cliargs
from companion.config import ConfigError

HELP = ("robustness campaign on Dask: seeded runs over current, model error, heading, sensors, "
        "delay and failed thrusters; Parquet, summary.json, figures")
INSTALL_HINT = ("rov-bench campaign needs the campaign extra (Dask, pyarrow): "
                "pip install 'bluerov-companion[campaign]'")
QUICK_FILE = "campaigns/quick.yaml"
FULL_FILE = "campaigns/full.yaml"
#: runs in flight per worker (bounded, so a million-run campaign does not build a million futures)
IN_FLIGHT_PER_WORKER = 4

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", default=None, metavar="FILE",
                   help=f"campaign file (default {FULL_FILE} of the config folder; a relative "
                        f"path that does not exist here is looked up there)")
    p.add_argument("--quick", action="store_true",
                   help=f"the quick campaign ({QUICK_FILE}, about 50 runs) when FILE is not given")
    p.add_argument("--workers", type=cliargs.positive_int, default=None, metavar="N",
                   help="local cluster size (default: the machine's cores; results do not depend on it)")
    p.add_argument("--scheduler", default=None, metavar="URL",
                   help="an existing Dask scheduler, e.g. tcp://HOST:8786 (instead of a local cluster)")
    p.add_argument("--out", type=cliargs.output_dir, default=None, metavar="DIR",
                   help="output folder (default out/campaign/NAME)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in DIR: runs already there are kept, not redone")
    p.add_argument("--only", default=None, metavar="INDEXES",
                   help="run just these indexes (3, 0-9, 0-999/5, comma-separated), print their "
                        "rows and write DIR/only.json; the campaign's results are not touched")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _require_extra() -> None:
    for mod in ("dask.distributed", "pyarrow.parquet"):
        try:
            importlib.import_module(mod)
        except ImportError:
            raise ConfigError(INSTALL_HINT) from None


def _campaign_path(args: argparse.Namespace) -> str:
    if args.file is None:
        return QUICK_FILE if args.quick else FULL_FILE
    p = Path(args.file)
    return str(p.resolve()) if p.exists() else args.file


def _client(args: argparse.Namespace):
    """(client, cluster or None, workers): the embedded LocalCluster or the given scheduler."""
    from dask.distributed import Client, LocalCluster

    if args.scheduler:
        try:
            client = Client(args.scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {args.scheduler}: cannot connect: {exc}") from None
        return client, None, len(client.scheduler_info()["workers"])
    n = args.workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster, n


def run(args: argparse.Namespace) -> int:
    _require_extra()
    from sitl.campaign.spec import load_campaign, parse_only

    logging.getLogger("distributed").setLevel(logging.WARNING)   # no cluster start/stop chatter

    path = _campaign_path(args)
    camp = load_campaign(path)
    out = args.out or Path("out/campaign") / camp.name
    command = "rov-bench campaign " + shlex.quote(args.file or path)
    if args.only is not None:
        indexes = parse_only(args.only, camp.runs)
        return _run_only(args, camp, indexes, out)
    from sitl.campaign.store import RunStore

    store = RunStore(out)
    done = store.open(camp.as_dict(), camp.digest, args.resume)
    todo = [i for i in range(camp.runs) if i not in done]
    print(f"rov-bench campaign {camp.name}: {camp.runs} runs ({len(camp.cells)} cells x "
          f"{camp.seeds} seeds x {len(camp.presets)} presets x {len(camp.controllers)} "
          f"controllers) of {camp.duration_s:g} s, master seed {camp.master_seed}; "
          f"{len(done)} already in {out}, {len(todo)} to run", flush=True)
    t0 = time.perf_counter()
    failed = _execute(args, camp, todo, store.write, label=f"campaign {camp.name}")
    wall = time.perf_counter() - t0
    rows = store.rows()
    store.consolidate()
    from sitl.campaign import report

    s = report.summary(rows, camp.as_dict(), workers=failed["workers"], wall_s=wall,
                       command=command)
    s["errors"] = failed["errors"]
    s["resumed_runs"] = len(done)
    text = report.table(s)
    print(text)
    (out / "summary.json").write_text(json.dumps(s, indent=2, default=_json))
    (out / "table.txt").write_text(text + "\n")
    print(f"wrote {out / 'runs.parquet'} ({len(rows)} rows) and {out / 'summary.json'}")
    if not args.no_figures and rows:
        files = report.figures(out, rows, s, camp.as_dict())
        print(f"wrote {len(files)} figures to {out}")
    if len(rows) < camp.runs:
        print(f"{camp.runs - len(rows)} runs missing ({failed['errors']} errors): "
              f"{command} --out {shlex.quote(str(out))} --resume runs them", flush=True)
        return 1
    return 0


def _verdict(r: dict) -> str:
    """ok, or FAILED with why (diverged, released by what and when)."""
    if not r["failed"]:
        return "ok"
    why = ["diverged"] if r["diverged"] else []
    if r["released"]:
        why.append(f"released: {r['release_reason']} at {r['release_t_s']:.2f} s")
    return f"FAILED ({', '.join(why)})"


def _feasible(r: dict) -> str:
    return f"{'feasible' if r['feasible'] else 'INFEASIBLE'} ({100 * r['thrust_fraction']:.0f}% of the thrust)"


def _named(r: dict) -> str:
    if not r["thruster_named"]:
        return "no thruster named"
    return f"thruster {r['thruster_named']} named at {r['thruster_named_t_s']:.2f} s"


def _json(x):
    return None if x != x else str(x)


def _run_only(args, camp, indexes: list[int], out: Path) -> int:
    rows: list[dict] = []
    _execute(args, camp, indexes, rows.append, label=f"campaign {camp.name} --only")
    rows.sort(key=lambda r: r["index"])
    for r in rows:
        print(f"#{r['index']} {r['controller']} ({r['preset']}): mean {r['mean_error_m']:.4f} m, "
              f"p95 {r['p95_error_m']:.4f} m, max after transient "
              f"{r['max_error_after_transient_m']:.4f} m, "
              f"{_verdict(r)}, solver failures {r['solver_failures']}, "
              f"saturated {r['saturation_s']:.2f} s, {_feasible(r)}, {_named(r)} | {r['trajectory']} {r['sensors']} thruster "
              f"{r['failed_thruster'] or 'none'} delay {r['delay_s']:g} s current "
              f"{r['current_speed_m_s']:.3f} m/s to {r['current_direction_deg']:.1f} deg, "
              f"model error {r['model_error']:.3f}, heading {r['heading_deg']:.1f} deg")
    out.mkdir(parents=True, exist_ok=True)
    (out / "only.json").write_text(json.dumps(rows, indent=2, default=_json))
    return 0 if len(rows) == len(indexes) else 1


def _execute(args, camp, indexes: list[int], sink, *, label: str) -> dict:
    """Run ``indexes`` on Dask; ``sink(row)`` gets each row as it arrives (in the client).
    Returns {"workers", "errors"}. A run that raises is logged in one line and not written."""
    from dask.distributed import as_completed

    from companion.ui.console import Progress
    from sitl.campaign.sim import fly, warm
    from sitl.campaign.spec import run_spec

    if not indexes:
        return {"workers": 0, "errors": 0}
    client, cluster, workers = _client(args)
    errors = failures = 0
    try:
        for addr, took in client.run(warm, list(camp.presets)).items():
            log.debug("worker %s: controller code ready in %s", addr, took)
        progress = Progress(len(indexes), label)
        pending = iter(indexes)
        window = max(1, workers) * IN_FLIGHT_PER_WORKER
        first = [client.submit(fly, run_spec(camp, i), pure=False, key=f"run-{camp.digest}-{i}")
                 for _, i in zip(range(window), pending)]
        queue = as_completed(first)
        with progress:
            for fut in queue:
                try:
                    row = fut.result()
                except Exception as exc:  # a bug in one run: report, keep the campaign going
                    errors += 1
                    progress.status.erase()
                    log.error("run %s raised %s: %s", fut.key, type(exc).__name__, exc)
                    progress.status.redraw()
                else:
                    sink(row)
                    failures += bool(row["failed"])
                fut.release()
                progress.advance(1, f"failed {failures}, errors {errors}")
                nxt = next(pending, None)
                if nxt is not None:
                    queue.add(client.submit(fly, run_spec(camp, nxt), pure=False,
                                            key=f"run-{camp.digest}-{nxt}"))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return {"workers": workers, "errors": errors}
