"""``rov-bench solver``: how long one controller step takes, on one OCP and one closed loop.

Setups, each flown in closed loop (L1+NMPC) on the same scenario (default: the paper's sine,
no disturbance, 60 s, the ``tracking`` preset's OCP: N = 20, dt = 0.05 s):

- ``ipopt``: the full-convergence solve (the reference);
- ``fast``: the companion's fast path, real-time iteration with HPIPM and compiled QP data;
- ``step``: the whole controller step on the fast path: NMPC + L1 + thrust allocation;
- ``thrusters_step``: the same for the thrust-level preset ``thrusters`` (NMPC over the eight
  thrusts + L1 + thrusts -> PWM, no allocation), flown in its own closed loop in the same run;
- ``l1`` and ``allocation``: those two parts alone;
- ``dompc``: do-mpc on the same OCP (discrete RK4 model, IPOPT), when do-mpc is installed;
- lockstep, per preset (``realtime``, ``thrusters``): the compiled tick (reference function,
  then shift + QP data + HPIPM in one C call, :mod:`companion.control.rti_direct`) against the
  reference path (Python reference, CasADi's HPIPM conic) on the same state at every tick:
  both step times and their ratio, the compiled part and the Python overhead (step minus
  compiled calls), and the largest wrench and thrust differences over the run. acados is not
  installed here; the bench says so.

Prints median / p99 / max per setup with the ratios to IPOPT and do-mpc, and the closed-loop
mean position error; reports the first-use compile time of the generated code and the peak RSS
of a process that runs only the companion's controller (fast path + L1 + allocation).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from companion.ui import cliargs
from companion.control.controller import ControllerConfig, load_controller_config
from companion.model import NX, load_vehicle, rk4
from companion.mission.reference import load_trajectory
from sitl.world.closed_loop import simulate
from sitl.world.disturbances import condition_names, load_condition

HELP = "NMPC solve times: IPOPT vs the real-time fast path (and do-mpc), L1, allocation, RSS"

SETUP_KEYS = ["name", "N", "dt", "median_ms", "p99_ms", "max_ms", "mean_error_m", "fallbacks"]
THRUSTERS_PRESET = "thrusters"   #: the thrust-level preset timed as ``thrusters_step``


def add_arguments(p: argparse.ArgumentParser) -> None:
    presets = cliargs.preset_names()
    trajectories = cliargs.reference_names()
    conditions = condition_names()
    p.add_argument("--json", type=cliargs.output_file, default=None, metavar="FILE", help="write the results here")
    p.add_argument("--preset", default="tracking", choices=presets, metavar="NAME",
                   help=cliargs.choices_help("controller preset whose OCP is timed", presets, "tracking"))
    p.add_argument("--trajectory", default="sine", choices=trajectories, metavar="NAME",
                   help=cliargs.choices_help("reference", trajectories, "sine"))
    p.add_argument("--condition", default="none", choices=conditions, metavar="NAME",
                   help=cliargs.choices_help("disturbance condition", conditions, "none"))
    p.add_argument("--duration", type=cliargs.positive_float, default=60.0, metavar="S",
                   help="simulated seconds per setup (default 60)")
    p.add_argument("--fresh-build", action="store_true",
                   help="compile into an empty cache to measure the first-use compile time")
    p.add_argument("--no-dompc", action="store_true", help="skip do-mpc even if installed")


def with_solver(cfg: ControllerConfig, solver: str) -> ControllerConfig:
    return dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, solver=solver))


def _stats(ms: np.ndarray) -> dict:
    ms = np.asarray(ms, dtype=float)
    if ms.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(np.max(ms))}


def _allocator():
    try:
        from companion.thrust.allocation import Allocator
        from companion.thrust.thrusters import load_thrusters
    except ImportError:  # pragma: no cover - allocation is part of the companion
        return None
    return Allocator(load_thrusters())


def _time_allocation(alloc, taus: np.ndarray) -> np.ndarray:
    out = np.empty(len(taus))
    for i, tau in enumerate(taus):
        t0 = time.perf_counter()
        alloc.wrench_to_pwm(tau)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def _time_thrust_pwm(thrusters, taus: np.ndarray) -> np.ndarray:
    """Time of thrusts -> PWM per tick, on the minimum-norm thrusts of the applied wrenches
    (the closed loop records tau = B f, not f; the map's cost does not depend on the values)."""
    from companion.thrust.allocation import Allocator, thrusts_to_pwm
    fs = taus @ Allocator(thrusters).pseudo_inverse.T
    out = np.empty(len(fs))
    for i, f in enumerate(fs):
        t0 = time.perf_counter()
        thrusts_to_pwm(f, thrusters)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def _time_l1(cfg: ControllerConfig, vehicle, states: np.ndarray, taus: np.ndarray) -> np.ndarray:
    from companion.control.l1 import L1Adaptive
    l1 = L1Adaptive(vehicle, cfg.l1, cfg.control_dt, cfg.nmpc.tau_max)
    l1.reset(states[0])
    out = np.empty(len(taus))
    for i, (x, tau) in enumerate(zip(states, taus)):
        t0 = time.perf_counter()
        l1.update(x)
        l1.propagate(x, tau)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


#: telemetry the estimator is fed per control tick in :func:`_time_estimator` (the companion's
#: requested stream rates, config/companion.yaml; DVL fixes at the realistic profile's 5 Hz)
ESTIMATOR_STREAM_HZ, ESTIMATOR_FIX_HZ, ESTIMATOR_LOOKAHEAD_S = 50.0, 5.0, 0.1


def _time_estimator(vehicle, t: np.ndarray, states: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """What the Kalman filter and the delay compensation add to one control tick (ms each).

    Replays a closed-loop run as the companion would see it: ATTITUDE and LOCAL_POSITION_NED at
    :data:`ESTIMATOR_STREAM_HZ` (states linearly interpolated between the ticks; x, y and the
    velocity change only at :data:`ESTIMATOR_FIX_HZ`, held in between like a DVL's fixes),
    batched per tick and fused as the service does (:class:`companion.estimation.kalman.TickBatch`), the
    tick's wrench (``on_wrench``) and the compensated state ``state(now + lookahead)``. Each
    tick's figure is the wall time of everything the tick does with the filter."""
    from companion.estimation.kalman import KalmanEstimator, TickBatch
    from companion.model import Rzyx

    # the telemetry first (outside the timing): per tick, the (stamp, attitude, position)
    # samples that arrived since the last one
    ts = 1.0 / ESTIMATOR_STREAM_HZ
    fix_every = max(1, round(ESTIMATOR_STREAM_HZ / ESTIMATOR_FIX_HZ))
    per_tick: list[list[tuple[float, np.ndarray, np.ndarray]]] = []
    k, fix = 0, None
    for i in range(len(taus)):
        tick = []
        while k * ts <= t[i] + 1e-9:
            s = k * ts
            j = min(int(np.searchsorted(t, s, side="right")) - 1, len(t) - 2)
            w = (s - t[j]) / (t[j + 1] - t[j])
            x = (1 - w) * states[j] + w * states[j + 1]
            if fix is None or k % fix_every == 0:
                fix = np.r_[x[0:2], 0.0, Rzyx(*x[3:6]) @ x[6:9]]
            tick.append((s, x[[3, 4, 5, 9, 10, 11]], np.r_[fix[0:2], x[2], fix[3:6]]))
            k += 1
        per_tick.append(tick)
    batch = TickBatch()
    kf = KalmanEstimator(vehicle)
    kf.compile()
    kf.active = True
    out = np.empty(len(taus))
    for i, tau in enumerate(taus):
        t0 = time.perf_counter()
        for s, att, pos in per_tick[i]:
            batch.attitude(s, att)
            batch.position(s, pos)
        batch.fuse_into(kf)                 # as the service: the tick's samples (TickBatch)
        kf.on_wrench(t[i], tau)
        kf.state(t[i] + ESTIMATOR_LOOKAHEAD_S)
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def _lockstep(cfg: ControllerConfig, vehicle, traj, duration: float) -> dict:
    """The compiled tick against the reference path (Python reference and feed-forward,
    CasADi's HPIPM conic: :meth:`TrackingController.use_reference_path`), two controllers
    stepping on the same state at every tick (the reference's wrench drives an RK4 model of the
    vehicle), the order alternating per solve. The cold start gets a 10 s budget so that both
    run the same SQP iterations. The fast step is timed in wall and in thread CPU time (the
    latter leaves out preemption on a busy machine, which dominates its wall p99). Returns the
    solving ticks' times (ms), the compiled part of the fast one's (reference function + shift,
    QP data and HPIPM in C) and the largest wrench and thrust differences (N)."""
    from companion.control.controller import TrackingController
    cfg = dataclasses.replace(cfg, nmpc=dataclasses.replace(cfg.nmpc, max_cpu_time=10.0))
    fast = TrackingController(vehicle, cfg, traj, use_l1=True)
    ref = TrackingController(vehicle, cfg, traj, use_l1=True)
    ref.use_reference_path()
    direct = getattr(fast.nmpc.backend, "direct", None)
    F = rk4(vehicle, cfg.control_dt)
    x = np.concatenate([traj.eta0, np.zeros(6)])
    fast_ms, ref_ms, comp_ms, data_ms, qp_ms, cpu_ms = [], [], [], [], [], []
    d_tau = d_f = 0.0
    flip = False
    for k in range(int(round(duration / cfg.control_dt))):
        t = k * cfg.control_dt
        solving = k % cfg.nmpc_every == 0
        flip ^= solving
        t0 = time.perf_counter()
        if flip:
            a = ref.step(t, x)
            t1 = time.perf_counter()
            c0 = time.thread_time()
            b = fast.step(t, x)
            c1 = time.thread_time()
            t2 = time.perf_counter()
            ta, tb = t1 - t0, t2 - t1
        else:
            c0 = time.thread_time()
            b = fast.step(t, x)
            c1 = time.thread_time()
            t1 = time.perf_counter()
            a = ref.step(t, x)
            t2 = time.perf_counter()
            tb, ta = t1 - t0, t2 - t1
        if b.solved and k > 0:
            fast_ms.append(tb * 1e3)
            cpu_ms.append((c1 - c0) * 1e3)
            ref_ms.append(ta * 1e3)
            comp_ms.append(fast.compiled_ms)
            if direct is not None:
                data_ms.append(direct.info[2])
                qp_ms.append(direct.info[3])
        d_tau = max(d_tau, float(np.max(np.abs(a.tau - b.tau))))
        if a.f is not None:
            d_f = max(d_f, float(np.max(np.abs(a.f - b.f))))
        x = np.array(F(x, a.tau, np.zeros(3))).ravel()
    fast_ms, comp_ms = np.array(fast_ms), np.array(comp_ms)
    med = lambda v: float(np.median(v)) if len(v) else float("nan")   # noqa: E731
    return {"preset": cfg.preset, "compiled": direct is not None,
            "step": _stats(fast_ms), "reference_step": _stats(np.array(ref_ms)),
            # CPU time of the same steps: without the waits for a core of a busy machine
            "step_cpu": _stats(np.array(cpu_ms)),
            "ratio": med(fast_ms) / med(ref_ms),
            "compiled_ms": med(comp_ms), "qp_data_ms": med(data_ms), "hpipm_ms": med(qp_ms),
            "python_overhead_ms": med(fast_ms - comp_ms),
            "python_overhead_p99_ms": float(np.percentile(fast_ms - comp_ms, 99))
            if fast_ms.size else float("nan"),
            "max_dtau_n": d_tau, "max_df_n": d_f, "solves": int(fast_ms.size)}


def _acados_note() -> str:
    try:
        import acados_template  # type: ignore  # noqa: F401
    except ImportError:
        return ("acados: not installed (it builds with cmake, not from PyPI): the side-by-side "
                "is against the reference path (Python + CasADi's HPIPM conic) and IPOPT")
    return "acados: installed, but no acados setup is wired into this bench yet"


def _rss_probe(args: tuple) -> float:
    """In a fresh process: build and run the companion's controller only; peak RSS in MB."""
    preset, traj, duration = args
    from companion.control.controller import TrackingController
    cfg = with_solver(load_controller_config(preset=preset), "rti")
    veh = load_vehicle()
    tr = load_trajectory(traj)
    ctrl = TrackingController(veh, cfg, tr, use_l1=True)
    alloc = _allocator()
    F = rk4(veh, cfg.control_dt)
    x = np.concatenate([tr.eta0, np.zeros(6)])
    for k in range(int(round(duration / cfg.control_dt))):
        r = ctrl.step(k * cfg.control_dt, x)
        if alloc is not None:
            alloc.wrench_to_pwm(r.tau)
        x = np.array(F(x, r.tau, np.zeros(3))).ravel()
    return peak_rss_mb()


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM). Not ru_maxrss: Linux carries the parent's
    peak across fork + exec into it, so a child of a big bench process would report that."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def companion_rss_mb(preset: str, trajectory: str, duration: float) -> float:
    """Peak RSS of a clean interpreter that runs only :func:`_rss_probe`."""
    code = ("import sys; from sitl.bench.solver import _rss_probe; "
            f"print(_rss_probe(({preset!r}, {trajectory!r}, {duration!r})))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def _dompc_setup(cfg: ControllerConfig, vehicle, traj, duration: float) -> dict | None:
    """do-mpc on the same OCP: discrete model x+ = F_RK4(x, tau), N, Q1, R, Q3, box; IPOPT."""
    try:
        import do_mpc  # type: ignore
    except ImportError:
        return None
    import casadi as ca
    from companion.control.nmpc import OCP, shooting_step
    n = cfg.nmpc
    ocp = OCP(vehicle, n)
    F = shooting_step(vehicle, n)
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (NX, 1))
    u = model.set_variable("_u", "tau", (6, 1))
    xr = model.set_variable("_tvp", "x_ref", (NX, 1))
    ur = model.set_variable("_tvp", "tau_ref", (6, 1))
    model.set_rhs("x", F(x, u, ca.DM.zeros(3)))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = n.N
    mpc.settings.t_step = n.dt
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    Qs = np.zeros((NX, NX))
    Qs[:6, :6] = np.diag(n.Q1)
    e = x - xr
    du = u - ur
    mpc.set_objective(lterm=ca.bilin(ca.DM(Qs), e, e) + ca.bilin(ca.DM(n.R), du, du),
                      mterm=ca.bilin(ca.DM(ocp.Q3), e, e))
    mpc.set_rterm(tau=0.0)
    mpc.bounds["lower", "_u", "tau"] = -np.array(n.tau_max)
    mpc.bounds["upper", "_u", "tau"] = np.array(n.tau_max)
    tvp = mpc.get_tvp_template()
    from companion.model import inverse_dynamics
    tau_id = inverse_dynamics(vehicle)
    state = {"t": 0.0}

    def tvp_fun(t_now):
        ts = state["t"] + n.dt * np.arange(n.N + 1)
        X, nd = traj.state(ts)
        for k in range(n.N + 1):
            tvp["_tvp", k, "x_ref"] = X[k]
            if n.input_cost == "feedforward":
                tvp["_tvp", k, "tau_ref"] = np.array(tau_id(X[k], nd[k], np.zeros(3))).ravel()
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    from sitl.world.plant import Plant
    x0 = np.concatenate([traj.eta0, np.zeros(6)])
    plant = Plant(vehicle, None, x0=x0)
    mpc.x0 = x0
    mpc.set_initial_guess()
    ms, errs = [], []
    steps = int(round(duration / n.dt))
    for k in range(steps):
        state["t"] = k * n.dt
        errs.append(float(np.linalg.norm(plant.x[:3] - traj.position(state["t"]))))
        t0 = time.perf_counter()
        tau = np.array(mpc.make_step(plant.x.reshape(-1, 1))).ravel()
        ms.append((time.perf_counter() - t0) * 1e3)
        plant.advance(tau, n.dt)
    errs.append(float(np.linalg.norm(plant.x[:3] - traj.position(steps * n.dt))))
    return {"name": "dompc", "N": n.N, "dt": n.dt, **_stats(np.array(ms)),
            "mean_error_m": float(np.mean(errs)), "fallbacks": 0}


def run(args: argparse.Namespace) -> int:
    base = load_controller_config(preset=args.preset)
    veh = load_vehicle()
    traj = load_trajectory(args.trajectory)
    cond = load_condition(args.condition)
    n = base.nmpc
    print(f"rov-bench solver: preset {args.preset} (N = {n.N}, dt = {n.dt:g} s), "
          f"{args.trajectory}/{args.condition}, {args.duration:g} s closed loop, L1 on", flush=True)

    # first use of the fast path: generate + compile (or load from the cache)
    from companion.control.nmpc import OCP, RtiBackend
    tmp = tempfile.TemporaryDirectory() if args.fresh_build else None
    if tmp is not None:
        os.environ["ROV_CACHE_DIR"] = tmp.name
    t0 = time.perf_counter()
    backend = RtiBackend(OCP(veh, with_solver(base, "rti").nmpc))
    build = dict(backend.build_info, build_s=time.perf_counter() - t0)
    direct = backend.direct.build_info if backend.direct is not None else None
    build["direct"] = direct
    print(f"fast path code: {'compiled' if build['compiled'] else 'interpreted'}"
          f"{' (from cache)' if build['cached'] else ''}, compile {build['compile_s']:.1f} s, "
          f"build {build['build_s']:.1f} s; direct HPIPM call: "
          + (f"compiled{' (from cache)' if direct['cached'] else ''}, compile "
             f"{direct['compile_s']:.1f} s" if direct else
             f"unavailable ({backend.direct_error or 'no HPIPM in the CasADi wheel'})"),
          flush=True)
    del backend

    setups: list[dict] = []
    runs = {}
    for name, solver in (("ipopt", "ipopt"), ("fast", "rti")):
        cfg = with_solver(base, solver)
        t0 = time.perf_counter()
        res = simulate(veh, cfg, traj, cond, use_l1=True, duration=args.duration)
        runs[name] = res
        setups.append({"name": name, "N": n.N, "dt": n.dt, **_stats(res.solve_ms),
                       "mean_error_m": res.metrics["mean_error_m"],
                       "fallbacks": res.metrics["solver_failures"]})
        print(f"  {name}: closed loop done in {time.perf_counter() - t0:.0f} s", flush=True)

    fast = runs["fast"]
    alloc = _allocator()
    alloc_ms = _time_allocation(alloc, fast.tau) if alloc is not None else np.zeros(len(fast.tau))
    l1_ms = _time_l1(with_solver(base, "rti"), veh, fast.x[:-1], fast.tau)
    step_ms = fast.step_ms[fast.solved] + alloc_ms[fast.solved]
    setups.append({"name": "step", "N": n.N, "dt": n.dt, **_stats(step_ms),
                   "mean_error_m": fast.metrics["mean_error_m"],
                   "fallbacks": fast.metrics["solver_failures"]})
    if THRUSTERS_PRESET in cliargs.preset_names():
        from companion.thrust.thrusters import load_thrusters
        tcfg = load_controller_config(preset=THRUSTERS_PRESET)
        t0 = time.perf_counter()
        th = simulate(veh, tcfg, traj, cond, use_l1=True, duration=args.duration)
        pwm_ms = _time_thrust_pwm(load_thrusters(), th.tau)
        setups.append({"name": "thrusters_step", "N": tcfg.nmpc.N, "dt": tcfg.nmpc.dt,
                       **_stats(th.step_ms[th.solved] + pwm_ms[th.solved]),
                       "mean_error_m": th.metrics["mean_error_m"],
                       "fallbacks": th.metrics["solver_failures"]})
        print(f"  thrusters_step: closed loop done in {time.perf_counter() - t0:.0f} s", flush=True)
    setups.append({"name": "l1", "N": n.N, "dt": base.control_dt, **_stats(l1_ms),
                   "mean_error_m": fast.metrics["mean_error_m"], "fallbacks": 0})
    # the filter works at the companion's tick (config/companion.yaml loop.rate_hz), not at
    # the bench's control_dt: each tick fuses the samples that arrived since the last one
    from companion.service.settings import load_companion_config
    every = max(1, round(load_companion_config("companion.yaml").period / base.control_dt))
    est_ms = _time_estimator(veh, fast.t[::every], fast.x[::every], fast.tau[::every])
    setups.append({"name": "estimator", "N": n.N, "dt": base.control_dt, **_stats(est_ms),
                   "mean_error_m": fast.metrics["mean_error_m"], "fallbacks": 0})
    if alloc is not None:
        setups.append({"name": "allocation", "N": n.N, "dt": base.control_dt,
                       **_stats(alloc_ms), "mean_error_m": fast.metrics["mean_error_m"],
                       "fallbacks": 0})
    if not args.no_dompc:
        t0 = time.perf_counter()
        with warnings.catch_warnings():   # do-mpc's notices about its optional features
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            d = _dompc_setup(base, veh, traj, args.duration)
        if d is None:
            print("  dompc: do-mpc not installed (pip install '.[bench]'), skipped")
        else:
            setups.append(d)
            print(f"  dompc: closed loop done in {time.perf_counter() - t0:.0f} s", flush=True)

    lock = []
    for preset in (("realtime", THRUSTERS_PRESET) if THRUSTERS_PRESET in cliargs.preset_names()
                   else ("realtime",)):
        t0 = time.perf_counter()
        lock.append(_lockstep(load_controller_config(preset=preset), veh, traj, args.duration))
        print(f"  lockstep {preset}: done in {time.perf_counter() - t0:.0f} s", flush=True)
    acados = _acados_note()

    rss = companion_rss_mb(args.preset, args.trajectory, min(args.duration, 10.0))

    by = {s["name"]: s for s in setups}
    print(f"{'setup':14s} {'median':>8s} {'p99':>8s} {'max':>8s}  {'x IPOPT':>8s} "
          f"{'x do-mpc':>8s} {'mean err':>9s} {'fallbacks':>9s}")
    for s in setups:
        r_ip = by["ipopt"]["median_ms"] / s["median_ms"] if s["median_ms"] > 0 else float("nan")
        r_dm = (by["dompc"]["median_ms"] / s["median_ms"]
                if "dompc" in by and s["median_ms"] > 0 else float("nan"))
        print(f"{s['name']:14s} {s['median_ms']:7.3f}ms {s['p99_ms']:7.3f}ms {s['max_ms']:7.2f}ms "
              f" {r_ip:8.1f} {r_dm:8.1f} {s['mean_error_m']:8.4f}m {s['fallbacks']:9d}")
    print(f"lockstep, {args.duration:g} s, compiled tick vs reference path (same state each tick):")
    print(f"{'preset':10s} {'median':>8s} {'p99':>8s} {'cpu p99':>8s} {'ref med':>8s} "
          f"{'ratio':>6s} "
          f"{'compiled':>9s} {'QP data':>8s} {'HPIPM':>8s} {'Python':>8s} {'|dtau|':>8s} "
          f"{'|df|':>8s}")
    for lk in lock:
        print(f"{lk['preset']:10s} {lk['step']['median_ms']:6.3f}ms {lk['step']['p99_ms']:6.3f}ms "
              f"{lk['step_cpu']['p99_ms']:6.3f}ms "
              f"{lk['reference_step']['median_ms']:6.3f}ms {lk['ratio']:6.2f} "
              f"{lk['compiled_ms']:7.3f}ms {lk['qp_data_ms']:6.3f}ms {lk['hpipm_ms']:6.3f}ms "
              f"{lk['python_overhead_ms']:6.3f}ms {lk['max_dtau_n']:8.1e} {lk['max_df_n']:8.1e}")
    print(acados)
    dev = 100 * (by["fast"]["mean_error_m"] / by["ipopt"]["mean_error_m"] - 1)
    print(f"fast path mean error vs full solve: {dev:+.2f} %;  companion peak RSS {rss:.0f} MB")
    if args.json:
        report = {"setups": [{k: s[k] for k in SETUP_KEYS} for s in setups],
                  "peak_rss_mb": rss, "build": build, "lockstep": lock, "acados": acados,
                  "scenario": {"preset": args.preset, "trajectory": args.trajectory,
                               "condition": args.condition, "duration_s": args.duration}}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    if tmp is not None:
        tmp.cleanup()
    return 0
