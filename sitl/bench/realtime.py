"""``rov-bench loop``: the companion's real-time loop against rov-sitl (own process), real time.

Measures, while the companion is ACTIVE on the sine: tick start lateness against its deadline
(period jitter), the spread of tick-to-tick intervals, overruns, the tick's own duration (wall
and CPU time: the difference is time the process was not running), and the
latency from reading telemetry (start of the tick, when ATTITUDE/LOCAL_POSITION_NED are taken
from the socket) to the override handed to the socket. Targets: zero overruns at
20 Hz, p99 latency under 5 ms. First it measures an empty sleep loop at the same period: the
wake-up lateness the machine itself imposes (on a shared VM it is not zero).

The page's cost is measured in the same run (``--page-readers``, ``--segment``): ACTIVE time is
cut into segments that alternate between no web server at all and the page served with N
stream readers in another process (:class:`PageSegments`), so that both see the same machine
load; the tick's median and p99 on and off, and their difference, go in the JSON's ``page``.

The process's resident set is sampled once a second while ACTIVE (``memory``): at engage, at the
end, and whether it grows over the second half of the flight (issue 26.5: fly ``--duration 600``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Any

import numpy as np

HELP = "real-time loop jitter, overruns and telemetry -> override latency against rov-sitl"

#: what serving the page to two browsers may add to the tick (issue 24, item 6)
PAGE_TARGETS_MS = {"median": 0.3, "p99": 1.0}


#: ``--frames``: where the frames are handled (the service's way first)
FRAMES = ("between", "tick")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from companion.ui import cliargs
    from sitl.world.disturbances import condition_names

    presets = cliargs.preset_names()
    conditions = condition_names()
    p.add_argument("--duration", type=cliargs.positive_float, default=30.0, metavar="S",
                   help="seconds ACTIVE (default 30)")
    p.add_argument("--rate", type=cliargs.float_in(1.0, 200.0, " Hz"), default=None, metavar="HZ",
                   help="loop rate, Hz, in [1, 200] (default: config)")
    p.add_argument("--preset", default=None, choices=presets, metavar="NAME",
                   help=cliargs.choices_help("controller preset", presets) + " (default: config)")
    p.add_argument("--scenario", default="current", choices=conditions, metavar="NAME",
                   help=cliargs.choices_help("disturbance condition", conditions, "current"))
    p.add_argument("--sensors", default="realistic", choices=("ideal", "realistic"), metavar="NAME",
                   help=cliargs.choices_help("rov-sitl's sensor profile", ("ideal", "realistic"), "realistic"))
    p.add_argument("--page-readers", type=cliargs.int_in(0, 8, "browsers"), default=2, metavar="N",
                   help="in alternating segments of the run, serve the companion's web page with N "
                        "stream readers on it (another process, as N browsers), and not at all; "
                        "prints the tick's difference (default 2; 0: never the page)")
    p.add_argument("--segment", type=cliargs.positive_float, default=5.0, metavar="S",
                   help="seconds of each page-on and page-off segment (default 5)")
    p.add_argument("--frames", default="between", choices=FRAMES, metavar="WHERE",
                   help="where MAVLink frames are decoded and handled: between (those read by "
                        "5 ms before the tick, just before it: the service's) or tick (all at the "
                        "tick's start, the peer to compare with; default between)")
    p.add_argument("--json", type=cliargs.output_file, default="out/bench/loop.json", metavar="FILE",
                   help="write the results here (default out/bench/loop.json)")


def _stats(ms: np.ndarray) -> dict[str, float]:
    if ms.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


#: MB per minute of resident set that counts as growing (1 MB over a 10-minute flight; issue 26.5)
RSS_GROWTH_MB_PER_MIN = 0.1


def rss_mb() -> float:
    """This process's resident set now (VmRSS of /proc/self/status), MB; nan where unreadable."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return float("nan")


def memory_growth(samples: list[tuple[float, float]]) -> dict[str, float | bool]:
    """Resident set over a flight from ``(s since engage, MB)`` samples: at engage, at the end, the
    largest, and the slope of a straight-line fit over the second half (MB per minute, after the
    first half's warm-up: caches, the page's buffers); ``grows`` when that slope is above
    :data:`RSS_GROWTH_MB_PER_MIN`. Fewer than 4 finite samples: nan and not judged (False)."""
    pts = np.array([(t, m) for t, m in samples if math.isfinite(m)], dtype=float).reshape(-1, 2)
    if len(pts) < 4:
        nan = float("nan")
        return {"at_engage_mb": nan, "at_end_mb": nan, "max_mb": nan, "slope_mb_per_min": nan, "grows": False}
    half = pts[pts[:, 0] >= pts[-1, 0] / 2.0]
    if len(half) < 2 or np.ptp(half[:, 0]) <= 0.0:
        half = pts
    slope = float(np.polyfit(half[:, 0], half[:, 1], 1)[0]) * 60.0
    return {"at_engage_mb": float(pts[0, 1]), "at_end_mb": float(pts[-1, 1]), "max_mb": float(pts[:, 1].max()),
            "slope_mb_per_min": slope, "grows": bool(slope > RSS_GROWTH_MB_PER_MIN)}


def _idle_sleep_lateness(period: float, ticks: int) -> np.ndarray:
    """How late an empty sleep-until-deadline loop wakes on this machine (the platform's floor)."""
    late = []
    start = time.monotonic()
    for k in range(ticks):
        deadline = start + k * period
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
        late.append((time.monotonic() - deadline) * 1e3)
    return np.array(late)


#: the stream readers, in a process of their own as browsers are. Each stdin line "PORT" opens N
#: connections to /api/stream and answers "ready" once every one has had its first event; a line
#: "close" closes them and answers "closed"; end of input ends it.
_READERS = r"""
import socket, sys, threading
n = int(sys.argv[1])
def read(s, first):
    try:
        while True:
            data = s.recv(65536)
            if not data:
                return
            if not first.is_set() and b"event: state" in data:
                first.set()
    except OSError:
        return
socks = []
for line in sys.stdin:
    if line.strip() == "close":
        for s in socks:
            s.shutdown(socket.SHUT_RDWR)     # wakes the reading thread, and the server sees the end
            s.close()
        socks = []
        print("closed", flush=True)
        continue
    firsts = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", int(line)), timeout=None)
        s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: bench\r\n\r\n")
        first = threading.Event()
        threading.Thread(target=read, args=(s, first), daemon=True).start()
        socks.append(s)
        firsts.append(first)
    print("ready" if all(f.wait(10) for f in firsts) else "no events", flush=True)
"""


class PageSegments:
    """The page switched on and off in alternating segments of one run (a thread of its own, so
    that starting and stopping the server never runs in a tick): ``off`` (no server), then
    ``on`` (the server, as rov-companion run serves it, and ``readers`` browsers reading its event
    stream from another process), and so on. :attr:`phase` is ``off``, ``on`` or ``switching``;
    a tick is counted in a segment only if the phase was the same at its start and its end."""

    def __init__(self, comp: object, readers: int, segment_s: float) -> None:
        import threading

        from companion.web.app import create_app

        self.comp, self.readers, self.segment_s = comp, readers, segment_s
        # imported and built before the flight: FastAPI's import and the app's build hold the GIL
        # for up to a second, which in a segment switch would stall the ticks into a release
        self.app, _stats = create_app(comp.web, lambda: comp.cfg)          # type: ignore[attr-defined]
        self.phase = "off"
        self.segments: list[tuple[str, float]] = []     # (phase, seconds) as run
        self.web_cpu_ms_per_s: list[float] = []          # the web thread's CPU time, each on segment
        self.web_clock: int | None = None                # its CPU clock while on (None: off)
        self.started = False
        self._stop = threading.Event()
        self._switched = threading.Condition()
        self._readers: Any = None
        self._thread = threading.Thread(target=self._run, name="page-segments", daemon=True)

    def start(self) -> None:
        self.started = True
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def wait_segments(self, n: int, timeout: float) -> bool:
        """Until ``n`` segments have ended (tests); False after ``timeout`` s."""
        with self._switched:
            return self._switched.wait_for(lambda: len(self.segments) >= n, timeout)

    def _ask(self, line: str, answer: str) -> None:
        proc = self._readers
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
        got = proc.stdout.readline().strip()
        if got != answer:
            raise RuntimeError(f"the page's stream readers answered {got!r} to {line!r}")

    def _on(self):
        from companion.web.server import WebServer

        server = WebServer(self.app, "127.0.0.1", 0)
        server.start()
        self._ask(str(server.port), "ready")
        return server

    def _off(self, server) -> None:
        self._ask("close", "closed")
        server.stop()

    def _run(self) -> None:
        import subprocess
        import sys
        import time

        self._readers = subprocess.Popen([sys.executable, "-c", _READERS, str(self.readers)],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        server = None
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                clock = None if server is None else time.pthread_getcpuclockid(server._thread.ident)
                self.web_clock = clock
                cpu0 = None if clock is None else time.clock_gettime(clock)
                self._stop.wait(self.segment_s)
                ended = (self.phase, time.monotonic() - t0)
                if clock is not None:
                    self.web_cpu_ms_per_s.append((time.clock_gettime(clock) - cpu0) * 1e3 / ended[1])
                if self._stop.is_set():
                    self.segments.append(ended)
                    break
                self.phase = "switching"
                self.web_clock = None
                if server is None:
                    server = self._on()
                    self.phase = "on"
                else:
                    self._off(server)
                    server = None
                    self.phase = "off"
                with self._switched:
                    self.segments.append(ended)
                    self._switched.notify_all()
        finally:
            self.phase = "switching"
            if server is not None:
                self._off(server)
            self._readers.stdin.close()         # type: ignore[union-attr]
            self._readers.wait(timeout=10)


def _page_cost(per_phase: dict[str, dict[str, "Column"]], web_in_tick: "Column") -> dict[str, object]:
    """Each measure's statistics with the page off and on, and on minus off; the web thread's CPU
    time inside ticks (an upper bound on the GIL it took from them: robust to the machine's load)."""
    out: dict[str, object] = {}
    for key in ("tick_ms", "tick_call_ms", "tick_cpu_ms"):
        off, on = (_stats(per_phase[p][key].values()) for p in ("off", "on"))
        out[key] = {"off": off, "on": on,
                    "difference": {k: on[k] - off[k] for k in ("median", "p99")}}
    out["ticks"] = {p: len(per_phase[p]["tick_ms"]) for p in ("off", "on")}
    inside = web_in_tick.values()
    out["web_cpu_in_tick_ms"] = {**_stats(inside), "mean": float(inside.mean()) if inside.size else float("nan"),
                                 "ticks_touched": float(np.mean(inside > 0)) if inside.size else float("nan")}
    return out


class Column:
    """A float per tick in an array allocated once, so that the bench's own records do not add
    to the resident set it judges (a list holds a 32-byte float object per entry: at 20 Hz and
    twenty series, 0.77 MB a minute, as much as the whole slope it measured before)."""

    def __init__(self, capacity: int) -> None:
        self._a = np.full(capacity, np.nan)   # written now: np.zeros' pages would be touched
        self.n = 0                            # (and counted) one by one as the run goes

    def append(self, v: float) -> None:
        if self.n < self._a.size:
            self._a[self.n] = v
            self.n += 1

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        return self.values()[i]

    def values(self) -> np.ndarray:
        return self._a[:self.n]


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    from companion.service.loop import RateLoop, lead as loop_lead
    from companion.service.companion import Companion
    from companion.service.flight import TICK_PHASES
    from companion.service.settings import load_companion_config
    from companion.safety.supervisor import Mode
    from sitl.harness.process import sitl_process
    from sitl.harness.clients import MavClient, topside

    # the emulator starts 1.1 m deep, where the relative sine (10 m up and down) would leave the
    # water: the mission check refuses it, so the bench flies it shifted down (mission.fit: shift)
    overrides = dict(rate_hz=args.rate, controller_preset=args.preset, mission_fit="shift")
    load_companion_config("companion.yaml", **overrides)   # bad config: one line, before anything
    idle = _idle_sleep_lateness(period=1.0 / (args.rate or 20.0), ticks=100)
    # no joystick here: ArduSub's pilot-input failsafe off, as in the tests that fly without one
    with sitl_process(scenario=args.scenario, duration=args.duration + 120,
                      extra=["--param", "FS_PILOT_INPUT=0", "--sensors", args.sensors]) as (_proc, url):
        cfg = load_companion_config("companion.yaml", connect=url, **overrides)
        comp = Companion(cfg, engage_now=True)
        comp.prepare()
        page = PageSegments(comp, args.page_readers, args.segment) if args.page_readers else None
        cap = int(math.ceil((args.duration + 60.0) * cfg.rate_hz)) + 10   # the loop's own bound
        per_phase: dict[str, dict[str, Column]] = {
            p: {"tick_ms": Column(cap), "tick_call_ms": Column(cap), "tick_cpu_ms": Column(cap)}
            for p in ("off", "on")}
        inside = Column(cap)        # the web thread's CPU time inside each page-on ACTIVE tick
        durations, walls, latency, starts = Column(cap), Column(cap), Column(cap), Column(cap)
        solve, cpu, between = Column(cap), Column(cap), Column(cap)
        active_since: list[float] = []
        rss: list[tuple[float, float]] = []       # (s since engage, MB), once a second ACTIVE
        phases: dict[str, Column] = {k: Column(cap) for k in TICK_PHASES}
        port = int(url.rsplit(":", 1)[1])
        with MavClient(port, source_system=250) as gcs, topside(port):
            gcs.wait("HEARTBEAT")
            gcs.arm()
            loop: RateLoop

            def tick(now: float) -> None:
                phase = page.phase if page is not None else None
                web_clock = page.web_clock if page is not None else None
                web0 = time.clock_gettime(web_clock) if web_clock is not None else 0.0
                c0, w0 = time.thread_time(), time.perf_counter()
                rep = comp.tick(now)
                cpu_ms = (time.thread_time() - c0) * 1e3
                wall_ms = (time.perf_counter() - w0) * 1e3
                # what the web thread ran while this tick did (an upper bound on the GIL it took)
                web_in_tick = (time.clock_gettime(web_clock) - web0) * 1e3 if web_clock is not None else 0.0
                if comp.blocking_work:
                    comp.blocking_work = False
                    loop.resync()
                if page is not None and not page.started:
                    page.start()                      # the segments run from the first tick
                same = page is not None and phase in per_phase and page.phase == phase
                if same and phase == "on" and rep.mode is Mode.ACTIVE and active_since:
                    inside.append(web_in_tick)        # the GIL the page may have taken from the tick
                if rep.mode is Mode.ACTIVE:
                    if not active_since:
                        active_since.append(now)
                        loop.stats.overruns = 0      # count from engagement on
                        loop.stats.skipped = 0
                    elif same:
                        for key, v in (("tick_ms", rep.tick_ms), ("tick_call_ms", wall_ms),
                                       ("tick_cpu_ms", cpu_ms)):
                            per_phase[phase][key].append(v)
                    starts.append(now)
                    if not rss or now - active_since[0] - rss[-1][0] >= 1.0:
                        rss.append((now - active_since[0], rss_mb()))
                    if rep.latency_ms is not None:
                        latency.append(rep.latency_ms)
                    durations.append(rep.tick_ms)
                    for k in TICK_PHASES:
                        phases[k].append(rep.phases_ms.get(k, 0.0))
                    walls.append(wall_ms)
                    cpu.append(cpu_ms)
                    between.append(rep.between_ms)
                    if rep.result is not None and rep.result.solved:
                        solve.append(rep.result.solve_ms)
                    if now - active_since[0] >= args.duration:
                        comp.stop_requested = True

            def should_stop() -> bool:
                return comp.stop_requested and comp.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING)

            loop = RateLoop(cfg.period, tick, should_stop=should_stop, keep=cap,
                            between=comp.between_ticks if args.frames == "between" else None)
            loop.run(max_seconds=args.duration + 60)
            comp.shutdown()
        if page is not None:
            page.stop()
        lat_all = loop.stats.start_lateness[-len(starts):] * 1e3 if len(starts) else np.zeros(0)
    intervals = np.diff(starts.values()) * 1e3 if len(starts) > 1 else np.zeros(0)
    result = {
        "rate_hz": cfg.rate_hz, "period_ms": cfg.period * 1e3, "preset": comp.controller_cfg.preset,
        "solver": comp.controller_cfg.nmpc.solver, "active_s": float(starts[-1] - starts[0]) if len(starts) else 0.0,
        "ticks": len(starts), "overruns": loop.stats.overruns, "skipped": loop.stats.skipped,
        "start_lateness_ms": _stats(lat_all),
        "interval_ms": {**_stats(intervals), "std": float(intervals.std()) if intervals.size else float("nan")},
        "page_readers": args.page_readers,
        "tick_ms": _stats(durations.values()),
        "tick_call_ms": _stats(walls.values()),     # the whole Companion.tick, the page's snapshot included
        "tick_cpu_ms": _stats(cpu.values()),
        "frames": args.frames,
        # the frames handled just before each tick (--frames between), outside the tick
        "between_ms": _stats(between.values()),
        "idle_sleep_lateness_ms": _stats(idle),
        "latency_ms": _stats(latency.values()),
        "solve_ms": _stats(solve.values()),
        "sensors": args.sensors,
        "phases_ms": {k: _stats(v.values()) for k, v in phases.items()},
        "solver_failures": comp.counters.solver_failures,
        "targets": {"overruns": 0, "latency_p99_ms": 5.0},
        "memory": {**memory_growth(rss), "samples": [[round(t, 1), round(m, 2)] for t, m in rss],
                   "growth_limit_mb_per_min": RSS_GROWTH_MB_PER_MIN},
    }
    if page is not None:
        result["page"] = {"readers": args.page_readers, "segment_s": args.segment,
                          "segments": [{"phase": p, "s": round(t, 2)} for p, t in page.segments],
                          "web_thread_cpu_ms_per_s": _stats(np.array(page.web_cpu_ms_per_s)),
                          **_page_cost(per_phase, inside), "targets_ms": PAGE_TARGETS_MS}
    print(f"rov-bench loop: {result['ticks']} ticks ACTIVE at {cfg.rate_hz:g} Hz ({result['preset']}, "
          f"{result['solver']}), overruns {result['overruns']}")
    for key in ("idle_sleep_lateness_ms", "start_lateness_ms", "interval_ms", "tick_ms", "tick_call_ms",
                "tick_cpu_ms", "between_ms", "latency_ms", "solve_ms"):
        s = result[key]
        print(f"  {key:18s} median {s['median']:8.3f}  p99 {s['p99']:8.3f}  max {s['max']:8.3f}")
    if args.frames == "between":
        print(f"  (between_ms: the frames read by {loop_lead(cfg.period) * 1e3:g} ms before each tick, "
              "handled just before it, outside tick_ms; the loop's thread spends tick_call_ms + "
              "between_ms a period)")
    ph = result["phases_ms"]
    print("  the tick's split (ms; tick_ms is link + state + checks + controller + output, minus the "
          "state's wrench input; tick_call_ms adds rerun and publish):")
    for k in TICK_PHASES:
        print(f"    {k:12s} median {ph[k]['median']:7.3f}  p99 {ph[k]['p99']:7.3f}")
    others = [k for k in TICK_PHASES if k != "controller" and math.isfinite(ph[k]["median"])]
    if others:
        top = max(others, key=lambda k: ph[k]["median"])
        result["largest_besides_controller"] = top
        print(f"  the largest part besides the controller: {top}")
    mem = result["memory"]
    print(f"  resident set (this process: the companion, its page): {mem['at_engage_mb']:.1f} MB at engage, "
          f"{mem['at_end_mb']:.1f} MB after {result['active_s']:.0f} s, max {mem['max_mb']:.1f} MB; "
          f"second half {mem['slope_mb_per_min']:+.3f} MB/min: "
          f"{'GROWS' if mem['grows'] else 'no growth'} (limit {RSS_GROWTH_MB_PER_MIN:g} MB/min)")
    ok = result["overruns"] == 0 and result["latency_ms"]["p99"] < 5.0
    print(f"  targets (0 overruns, p99 latency < 5 ms): {'met' if ok else 'NOT met'}")
    if page is not None:
        cost = result["page"]
        n = cost["ticks"]
        print(f"  the page ({args.page_readers} stream readers) on vs off, in {len(page.segments)} "
              f"segments of {args.segment:g} s ({n['on']} / {n['off']} ticks):")
        for key in ("tick_ms", "tick_call_ms", "tick_cpu_ms"):
            c = cost[key]
            print(f"  {key:18s} off median {c['off']['median']:7.3f} p99 {c['off']['p99']:7.3f}   "
                  f"on median {c['on']['median']:7.3f} p99 {c['on']['p99']:7.3f}   "
                  f"difference {c['difference']['median']:+7.3f} / {c['difference']['p99']:+7.3f}")
        w = cost["web_thread_cpu_ms_per_s"]
        print(f"  web thread CPU while on: median {w['median']:.2f} ms per s (max {w['max']:.2f})")
        i = cost["web_cpu_in_tick_ms"]
        print(f"  web thread CPU inside a tick: {100 * i['ticks_touched']:.1f} % of ticks, mean {i['mean']:.4f} "
              f"ms, p99 {i['p99']:.3f} ms, max {i['max']:.3f} ms")
        d = cost["tick_ms"]["difference"]
        met = d["median"] <= PAGE_TARGETS_MS["median"] and d["p99"] <= PAGE_TARGETS_MS["p99"]
        print(f"  page target (tick_ms median +{PAGE_TARGETS_MS['median']:g} ms, p99 "
              f"+{PAGE_TARGETS_MS['p99']:g} ms): {'met' if met else 'NOT met'}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"  wrote {args.json}")
    return 0
