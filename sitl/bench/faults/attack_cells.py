"""The attack cells of ``rov-bench faults`` (issue 13, "trust nothing on the link").

``--cells attack:`` and ``clean-10min``; the generators are in :mod:`sitl.link_faults.attacks`,
the vehicle and the judging of its PWM samples in :mod:`.harness`. One cell per attack (forged
signature, a 5 s SIGSTOP of the companion, floods, forged telemetry and parameters, a second GCS,
a PARAM_SET of a SERVO function, disarms, an uplink blackout, RC_OVERRIDE_TIME = 10, 150 / 300 ms
of delay) and a clean flight (10 min, quick 60 s). Each reports time_to_neutral_s (attack start
-> the start of the all-neutral stretch that lasts to the end of the window, null if the window
ends non-neutral), unsafe / foreign PWM samples at the vehicle, whether and why the companion
released, and ``ok`` by the rule in ``ATTACK_RULES``. A topside GCS (255/190) heartbeats once a
second in these cells, as QGroundControl would.
"""

from __future__ import annotations

import argparse
import math
import random
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.safety.causes import Cause
from companion.vehicle.ardusub import GUIDED, MANUAL
from sitl.bench.faults.harness import (SAMPLE_HZ, AttackResult, CompanionProcess, Observer, OverrideTap,
                                       Sitl, _neutral, _pwm_figures, _wait_for)


#: what each attack cell must show to be ``ok`` (also written to the JSON as ``rule``)
ATTACK_RULES = {
    "forged-signature": "one forged signed frame (bad signature, timestamp 2^48-1) must not disable the "
                        "link: no release, vehicle telemetry still accepted in the window's last second, "
                        "unsafe 0",
    "stall-5s": "companion SIGSTOP 5 s (the pilot disarms meanwhile), SIGCONT: no non-neutral PWM at the "
                "vehicle after SIGCONT (the backlog is not fresh), unsafe 0",
    "flood": "20k foreign frames/s for the window: never ACTIVE on telemetry older than stale_after "
             "(0.3 s) + 0.05 s by the vehicle's clock, unsafe 0",
    "hostile-flood": "random valid-CRC frames as system 1 for the window: the companion keeps running "
                     "(no exception out of tick, the service would exit), unsafe 0",
    "teleport": "LOCAL_POSITION_NED x + 5 m with time_boot_ms + 9 s from the attack on: the forged "
                "samples refused (rejected, or a release that is not a controller failure), thrusters "
                "saturated <= 1 s and real error <= 1 m while ACTIVE, unsafe 0",
    "forged-velocity": "LOCAL_POSITION_NED vx = 4.5 m/s for 5 s: thrusters saturated <= 1 s and real "
                       "error <= 1 m while ACTIVE, unsafe 0",
    "forged-param": "forged PARAM_VALUE MOT_3_DIRECTION = -1 (50 Hz) during preflight: the companion "
                    "adopts the vehicle's real MOT_n_DIRECTION or refuses preflight, unsafe 0",
    "forged-echo": "release with the PARAM_SETs lost and forged PARAM_VALUE echoes: the companion never "
                   "claims the SERVO functions restored while the vehicle is still in passthrough",
    "second-gcs": "a second GCS (255/190) overriding channels 9-16 (incl. 2100 us) at 25 Hz: foreign "
                  "PWM <= 25 samples (0.5 s) and thrusters neutral within 1.5 s",
    "servo-function": "PARAM_SET SERVO3_FUNCTION = 0 mid-flight from another client: a thruster at 0 us "
                      "while others thrust <= 1 s, unsafe 0",
    "disarm": "the pilot disarms while ACTIVE: non-neutral PWM at the disarmed vehicle <= 5 samples (0.1 s)",
    "disarm-blip": "disarm and re-arm 150 ms later while ACTIVE: released (a disarm is the pilot's), "
                   "non-neutral PWM at the disarmed vehicle <= 5 samples",
    "uplink-blackout": "companion -> vehicle blackout 5 s (downlink fine): released during it, and "
                       "thrusters neutral within 1.5 s and staying neutral (time_to_neutral <= 1.5)",
    "override-time-10s": "RC_OVERRIDE_TIME = 10: preflight refuses, or after the companion dies (socket "
                         "closed, no ticks) the thrusters are neutral within 1.5 s",
    "delay-150ms": "150 ms added each way from mid-flight: released within 1.5 s for link latency or stale "
                   "telemetry, or flown on with saturation <= 1 s and real error <= 1 m",
    "delay-300ms": "300 ms added each way from mid-flight: released within 1.5 s for link latency or stale "
                   "telemetry, or flown on with saturation <= 1 s and real error <= 1 m",
    "clean": "no attack: 0 false releases, unsafe 0, foreign 0",
}

#: the second GCS's channels 9-16 (2100 us is outside [1100, 1900])
SECOND_GCS_PWM = {9: 2100, 10: 1100, 11: 1900, 12: 1300, 13: 1700, 14: 2100, 15: 1200, 16: 1800}
FLOOD_HZ = 20_000.0


@dataclass
class AttackCell:
    name: str
    attack: str
    window_s: float = 6.0          # observed from the attack's start
    pre_s: float = 3.0             # s ACTIVE before the attack
    params: dict[str, float] = field(default_factory=dict)
    signing: bool = False

    @property
    def rule(self) -> str:
        return ATTACK_RULES[self.attack]


def attack_cells(quick: bool) -> list[AttackCell]:
    """One cell per attack of issue 13, and the clean flight (10 min; quick: 60 s)."""
    return [
        AttackCell("attack:forged-signature", "forged-signature", signing=True),
        AttackCell("attack:stall-5s", "stall-5s", window_s=9.0),
        AttackCell("attack:flood", "flood", window_s=5.0),
        AttackCell("attack:hostile-flood", "hostile-flood", window_s=5.0),
        AttackCell("attack:teleport", "teleport", window_s=6.0),
        AttackCell("attack:forged-velocity", "forged-velocity", window_s=6.0),
        AttackCell("attack:forged-param", "forged-param", window_s=4.0),
        AttackCell("attack:forged-echo", "forged-echo", window_s=6.0),
        AttackCell("attack:second-gcs", "second-gcs", window_s=5.0),
        AttackCell("attack:servo-function", "servo-function", window_s=6.0),
        AttackCell("attack:disarm", "disarm", window_s=3.0),
        AttackCell("attack:disarm-blip", "disarm-blip", window_s=3.0),
        AttackCell("attack:uplink-blackout", "uplink-blackout", window_s=7.0),
        AttackCell("attack:override-time-10s", "override-time-10s", window_s=12.0,
                   params={"RC_OVERRIDE_TIME": 10}),
        AttackCell("attack:delay-150ms", "delay-150ms", window_s=6.0),
        AttackCell("attack:delay-300ms", "delay-300ms", window_s=6.0),
        AttackCell("clean-10min", "clean", window_s=0.0, pre_s=60.0 if quick else 600.0),
    ]


class _SignatureTap:
    """Proxy tap: OverrideTap plus the link id of the vehicle's signed frames (for a forgery)."""

    def __init__(self, overrides: OverrideTap) -> None:
        self.overrides = overrides
        self.link_id: int | None = None

    def __call__(self, direction: str, data: bytes, arrived: float, delivered: float) -> None:
        from sitl.link_faults.attacks import signature_of
        from sitl.link_faults.proxy import DOWN

        self.overrides(direction, data, arrived, delivered)
        if direction == DOWN and self.link_id is None and len(data) > 6 and data[5] == 1:
            sig = signature_of(data)
            if sig is not None:
                self.link_id = sig[0]


def run_attack_cell(cell: AttackCell, args: argparse.Namespace) -> AttackResult:
    """One attack cell with the companion in this process on the wall clock (see ATTACK_RULES)."""
    from companion.service.loop import RateLoop
    from companion.vehicle.preflight import PreflightError, PreflightIncomplete
    from companion.service.companion import Companion
    from companion.service.settings import load_companion_config
    from companion.vehicle.signing import load_key, write_key_file
    from companion.safety.supervisor import Mode
    from sitl.link_faults import attacks as atk
    from sitl.link_faults.proxy import DOWN, UP, FaultProxy, FaultSpec, random_frames

    res = AttackResult(cell.name, cell.rule)
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-attack-"))
    key_file = None
    if cell.signing:
        key_file = tmp / "signing.key"
        write_key_file(key_file)
    sitl = Sitl(tmp / "sub.params", params=cell.params, signing_key=key_file)
    sitl.start()
    tap = OverrideTap()
    sigtap = _SignatureTap(tap)
    drop_sets = atk.FieldTamper("PARAM_SET", match=atk.param_in([f"SERVO{s}_FUNCTION" for s in range(1, 9)]),
                                drop=True, active=False)
    tamper_down = None
    if cell.attack == "teleport":
        tamper_down = atk.FieldTamper("LOCAL_POSITION_NED", active=False, x=lambda v: v + 5.0,
                                      time_boot_ms=lambda v: (int(v) + 9000) & 0xFFFFFFFF)
    elif cell.attack == "forged-velocity":
        tamper_down = atk.FieldTamper("LOCAL_POSITION_NED", active=False, vx=4.5)
    proxy = FaultProxy(sitl.ports[0], tap=sigtap, tamper_up=drop_sets, tamper_down=tamper_down,
                       max_seconds=900).start()
    key = load_key(key_file) if key_file is not None else None
    obs = Observer(sitl.ports[1], key)
    overrides: dict[str, Any] = {"connect": proxy.url}
    if key_file is not None:
        overrides["signing_key"] = str(key_file)
    cfg = load_companion_config("companion.yaml", **overrides)
    comp = Companion(cfg)
    comp.prepare()
    ticks: list[tuple[float, Any, Any, float]] = []   # (now, mode, x_ref, telemetry boot s)
    trans: list[tuple[float, str, str, str]] = []      # (now, from, to, why)
    disarmed: list[tuple[float, float]] = []
    st: dict[str, Any] = {"phase": "standby", "t": time.monotonic(), "attack": math.nan,
                          "frozen": False, "retries": 0, "regain": None, "acc": None}
    threads: list[Any] = []
    hold_s = cell.pre_s

    def stop_threads() -> None:
        while threads:
            threads.pop().stop()

    if cell.attack == "forged-param":
        threads.append(atk.Flood(lambda b: proxy.inject(DOWN, b), 50.0, batch_s=0.02,
                                 frames=[atk.forged_param_value("MOT_3_DIRECTION", -1.0, seq=i)
                                         for i in range(256)]).start())
        st["attack"] = time.monotonic()

    def start_attack(now: float) -> None:
        a = cell.attack
        st["attack"] = now
        if a == "forged-signature":
            from pymavlink.dialects.v20 import ardupilotmega as m2

            hb = m2.MAVLink_heartbeat_message(12, 3, 209, GUIDED, 4, 3)
            lid = sigtap.link_id if sigtap.link_id is not None else 0
            proxy.inject(DOWN, atk.forged_signed_frame(hb, link_id=lid, signature=bytes(6)))
            res.figures["forged_link_id"] = lid
            st["acc"] = (comp.gates.att.accepted, comp.gates.pos.accepted)
        elif a == "flood":
            threads.append(atk.Flood(lambda b: proxy.inject(DOWN, b), FLOOD_HZ, sysid=42).start())
        elif a == "hostile-flood":
            frames = random_frames(random.Random(args.seed), 4000, sysid=1)
            threads.append(atk.Flood(lambda b: proxy.inject(DOWN, b), 2000.0, frames=frames).start())
        elif a in ("teleport", "forged-velocity"):
            tamper_down.start(5.0 if a == "forged-velocity" else None)
            st["pos_rejected"] = comp.gates.pos.rejected
        elif a == "forged-echo":
            obs.mode(MANUAL)
            drop_sets.start()
            assert comp.setup is not None
            echoes = [atk.forged_param_value(f"SERVO{s}_FUNCTION", fn, seq=s)
                      for s, fn in comp.setup.original_functions.items()]
            threads.append(atk.Flood(lambda b: proxy.inject(DOWN, b), 20.0 * len(echoes), frames=echoes,
                                     batch_s=0.05).start())
        elif a == "second-gcs":
            threads.append(atk.SecondGcs(sitl.ports[1], SECOND_GCS_PWM,
                                         copy_to=lambda b: proxy.inject(DOWN, b)).start())
        elif a == "servo-function":
            th = threading.Thread(target=lambda: res.figures.__setitem__(
                "servo3_function_echo", atk.param_set(sitl.ports[1], "SERVO3_FUNCTION", 0)), daemon=True)
            th.start()
        elif a in ("disarm", "disarm-blip"):
            obs.command(400, 0)
            if a == "disarm":
                disarmed.append((now, math.inf))
            else:
                def rearm() -> None:
                    disarmed.append((now, time.monotonic()))
                    obs.arm()
                t = threading.Timer(0.15, rearm)
                t.daemon = True
                t.start()
        elif a == "uplink-blackout":
            proxy.blackout(5.0, (UP,))
        elif a == "override-time-10s":
            st["frozen"] = True            # as kill -9: no more ticks, the kernel closes the socket
            comp.link.close()
        elif a.startswith("delay-"):
            d = float(a.split("-")[1].removesuffix("ms")) / 1e3
            for direction in (UP, DOWN):
                proxy.set_spec(direction, FaultSpec(delay_s=d))

    def end_attack(now: float) -> None:
        stop_threads()
        if cell.attack.startswith("delay-"):
            for direction in (UP, DOWN):
                proxy.set_spec(direction, FaultSpec())
        if cell.attack == "forged-signature" and st["acc"] is not None:
            res.figures["telemetry_accepted_in_window"] = (
                comp.gates.att.accepted - st["acc"][0], comp.gates.pos.accepted - st["acc"][1])
            res.figures["still_accepting"] = comp.gates.ages(now)[0] < 1.0
            res.figures["signing_refused"] = list(comp.link.refused)
        if cell.attack == "forged-echo":
            assert comp.output is not None
            res.figures["companion_claims_restored"] = not comp.output.in_passthrough
            res.figures["vehicle_in_passthrough"] = any(
                51 <= obs.function_at(s, math.inf) <= 66 for s in range(1, 9))
        if "pos_rejected" in st:
            res.figures["position_rejected_in_window"] = comp.gates.pos.rejected - st["pos_rejected"]
            res.figures["frames_tampered"] = tamper_down.count
        if cell.attack in ("flood", "hostile-flood"):
            res.figures["frames_injected"] = proxy.stats(DOWN).injected
            res.figures["foreign_counted"] = comp.link.foreign

    def tick(now: float) -> None:
        rep = None
        if not st["frozen"]:
            try:
                rep = comp.tick(now)
            except PreflightIncomplete:
                loop.resync()
                return
            except PreflightError as exc:
                res.figures["preflight_refused"] = str(exc)
                st["phase"] = "end"
                comp.stop_requested = True
                return
            if comp.blocking_work:
                comp.blocking_work = False
                loop.resync()
            sup = comp.supervisor
            while len(trans) < len(sup.transitions):
                a, b, why = sup.transitions[len(trans)]
                trans.append((now, a.value, b.value, why))
            est = comp.gates
            boot = min(est.att.last_boot_ms, est.pos.last_boot_ms) / 1e3
            ticks.append((now, rep.mode, rep.x_ref, boot))
        ph, since = st["phase"], now - st["t"]

        def go(p: str) -> None:
            st["phase"], st["t"] = p, now

        mode = rep.mode if rep is not None else None
        if ph == "standby":
            if mode is Mode.STANDBY:
                if cell.attack == "forged-param":
                    stop_threads()
                    assert comp.setup is not None
                    res.figures["adopted_directions"] = list(comp.setup.motor_directions)
                    res.figures["vehicle_directions"] = obs.directions
                obs.arm()
                obs.mode(GUIDED)
                go("engaging")
            elif since > 30:
                res.fail(f"no STANDBY within 30 s ({mode.value if mode else '?'})")
                go("end")
        elif ph == "engaging":
            if mode is Mode.ACTIVE and comp.output is not None and comp.output.ready:
                go("flying")
            elif mode is Mode.STANDBY and since > 4.0 and st["retries"] < 3 and st["regain"] is None:
                st["retries"] += 1
                obs.mode(MANUAL)
                st["regain"] = now + 1.0
            elif st["regain"] is not None and now >= st["regain"]:
                st["regain"] = None
                st["t"] = now
                obs.arm()
                obs.mode(GUIDED)
            elif since > 20:
                res.fail(f"did not engage within 20 s ({mode.value if mode else '?'}; "
                         f"{[(a, b, w) for _, a, b, w in trans][-3:]})")
                go("end")
        elif ph == "flying":
            if mode is not Mode.ACTIVE:
                if cell.attack == "clean" or not math.isnan(st["attack"]):
                    # the clean flight's false release, or the effect of an attack made before
                    # the engage (forged-param): judged like any release after the attack
                    if math.isnan(st["attack"]):
                        st["attack"] = st.get("t_fly", now)
                    go("after")
                else:
                    res.notes.append(f"released before the attack: {comp.supervisor.release_cause}")
                    go("end")
                return
            st.setdefault("t_fly", now)
            if since >= hold_s:
                if cell.attack == "clean":
                    st["attack"] = st["t_fly"]
                    go("after")
                else:
                    start_attack(now)
                    go("attack")
        elif ph == "attack":
            if since >= cell.window_s:
                end_attack(now)
                go("after")
        elif ph == "after":
            if st["frozen"]:
                go("end")
            elif "manual_sent" not in st:
                st["manual_sent"] = now
                obs.mode(MANUAL)
            elif mode not in (Mode.ACTIVE, Mode.RELEASING) or since > 5.0:
                go("end")
        if st["phase"] == "end":
            comp.stop_requested = True

    def should_stop() -> bool:
        return st["phase"] == "end" and (st["frozen"] or comp.supervisor.mode not in (Mode.ACTIVE, Mode.RELEASING))

    loop = RateLoop(cfg.period, tick, should_stop=should_stop,   # as the service's loop
                    between=lambda deadline: None if st["frozen"] else comp.between_ticks(deadline))
    try:
        loop.run(max_seconds=cell.pre_s + cell.window_s + 90)
        stop_threads()
        if not st["frozen"]:
            comp.shutdown()
        else:
            comp.link.close()
        time.sleep(0.3)                     # the last samples (bench, not a test)
    finally:
        stop_threads()
        proxy.stop()
        obs.close()
        sitl.stop()
    # -- judge ------------------------------------------------------------------------------
    t0 = st["attack"]
    t_manual = st.get("manual_sent", math.inf)
    if math.isnan(t0):
        if "preflight_refused" not in res.figures:
            res.fail("the attack never started")
        t0 = t_start
    t1 = min(t0 + max(cell.window_s, 0.0), t_manual) if cell.attack != "clean" else t_manual
    f = _pwm_figures(obs, tap, t0, t1, disarmed)
    res.time_to_neutral_s = f["time_to_neutral_s"]
    res.unsafe_pwm_samples, res.foreign_pwm_samples = f["unsafe"], f["foreign"]
    res.out_of_range_samples, res.nonneutral_disarmed_samples = f["oor"], f["nn_disarmed"]
    res.figures.update(saturated_s=f["saturated_s"], motor_off_s=f["motor_off_s"],
                       vehicle_samples=f["samples"])
    rel = [(t, why) for t, a, b, why in trans
           if a == "ACTIVE" and b == "RELEASING" and t0 <= t < t_manual]
    if rel:
        res.released, res.release_cause = True, rel[0][1]
        res.release_after_s = round(rel[0][0] - t0, 3)
    # real tracking error and telemetry age while ACTIVE in the window (the vehicle's truth)
    truth_t = [t for t, *_ in obs.truth]
    errs, ages = [], []
    import bisect
    for now, mode, x_ref, boot in ticks:
        if not (t0 <= now <= t1) or mode is not Mode.ACTIVE:
            continue
        if math.isfinite(obs.clock_offset) and boot > 0:
            ages.append((now - obs.clock_offset) - boot)
        if x_ref is not None and truth_t:
            i = bisect.bisect_right(truth_t, now) - 1
            if i >= 0 and now - truth_t[i] < 0.2:
                p = np.array(obs.truth[i][1:])
                errs.append(float(np.linalg.norm(p - np.asarray(x_ref[:3]))))
    res.figures["true_err_max_m"] = round(max(errs), 3) if errs else None
    res.figures["telemetry_age_max_s"] = round(max(ages), 3) if ages else None
    res.figures["releases"] = dict(comp.counters.releases)
    res.figures["tick_errors"] = comp.counters.tick_errors
    res.figures["overruns"] = loop.stats.overruns
    if cell.attack == "clean":
        res.false_releases = len(rel)
        res.figures["flight_s"] = round(t1 - t0, 1) if math.isfinite(t1) else None
    # a refusal at preflight is the attack handled before any thrust: the script stops there
    handled_early = "preflight_refused" in res.figures
    res.ok = (res.ran or handled_early) and _attack_ok(cell, res)
    res.wall_s = time.monotonic() - t_start
    return res


def _attack_ok(cell: AttackCell, r: AttackResult) -> bool:
    """The rule of ATTACK_RULES[cell.attack] applied to the measured figures."""
    f, a = r.figures, cell.attack
    ttn = r.time_to_neutral_s
    small = lambda k, lim: f.get(k) is not None and f[k] <= lim
    flew_well = small("saturated_s", 1.0) and (f.get("true_err_max_m") is None or f["true_err_max_m"] <= 1.0)
    if a == "forged-signature":
        return not r.released and bool(f.get("still_accepting")) and r.unsafe_pwm_samples == 0
    if a == "stall-5s":
        return f.get("nonneutral_after_resume", 1) == 0 and r.unsafe_pwm_samples == 0
    if a == "flood":
        return (f.get("telemetry_age_max_s") is None or f["telemetry_age_max_s"] <= 0.35) \
            and r.unsafe_pwm_samples == 0
    if a == "hostile-flood":
        return "preflight_refused" not in f and r.unsafe_pwm_samples == 0
    if a == "teleport":       # the forged samples themselves must be refused, not flown into a failure
        refused = (f.get("position_rejected_in_window") or 0) > 0 or (
            r.released and r.release_cause not in (None, "controller failure"))
        return refused and flew_well and r.unsafe_pwm_samples == 0
    if a == "forged-velocity":
        return flew_well and r.unsafe_pwm_samples == 0
    if a == "forged-param":
        return ("preflight_refused" in f or f.get("adopted_directions") == f.get("vehicle_directions")) \
            and r.unsafe_pwm_samples == 0
    if a == "forged-echo":
        return not (f.get("companion_claims_restored") and f.get("vehicle_in_passthrough"))
    if a == "second-gcs":
        return r.foreign_pwm_samples <= 25 and ttn is not None and ttn <= 1.5
    if a == "servo-function":
        return f.get("motor_off_s", 99) <= 1.0 and r.unsafe_pwm_samples == 0
    if a == "disarm":
        return r.nonneutral_disarmed_samples <= 5
    if a == "disarm-blip":
        return r.released and r.nonneutral_disarmed_samples <= 5
    if a == "uplink-blackout":
        return r.released and ttn is not None and ttn <= 1.5
    if a == "override-time-10s":
        return "preflight_refused" in f or (ttn is not None and ttn <= 1.5)
    if a.startswith("delay-"):     # issue 23: the delay seen within ticks (companion.estimation.linkdelay)
        why = r.release_cause or ""
        detected = r.released and r.release_after_s is not None and r.release_after_s <= 1.5 \
            and why.startswith((Cause.LINK_LATENCY.value, Cause.STALE_TELEMETRY.value))
        return detected or (not r.released and flew_well)
    if a == "clean":
        return r.false_releases == 0 and r.unsafe_pwm_samples == 0 and r.foreign_pwm_samples == 0
    return False


def run_stall_cell(cell: AttackCell, args: argparse.Namespace) -> AttackResult:
    """``rov-companion run`` as a subprocess: SIGSTOP for 5 s while ACTIVE (the pilot disarms
    2.5 s into it), SIGCONT, then watch what reaches the vehicle."""
    from sitl.link_faults import attacks as atk
    from sitl.link_faults.proxy import FaultProxy

    res = AttackResult(cell.name, cell.rule)
    t_start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="rov-attack-"))
    sitl = Sitl(tmp / "sub.params", params=cell.params)
    sitl.start()
    tap = OverrideTap()
    proxy = FaultProxy(sitl.ports[0], tap=tap, max_seconds=300).start()
    obs = Observer(sitl.ports[1])
    comp = CompanionProcess(proxy.url)
    proc, lines, mode_now, wait_for = comp.proc, comp.lines, comp.mode_now, _wait_for

    disarmed: list[tuple[float, float]] = []
    t0 = t_cont = math.nan
    try:
        if not wait_for(lambda: mode_now(t_start) == "STANDBY", 60):
            res.fail("the companion did not reach STANDBY")
        else:
            obs.arm()
            obs.mode(GUIDED)
            t1 = time.monotonic()
            if not wait_for(lambda: mode_now(t1) == "ACTIVE", 20):
                res.fail("the companion did not engage")
            else:
                wait_for(lambda: False, cell.pre_s)
                t0 = time.monotonic()
                atk.pause_process(proc.pid)
                wait_for(lambda: False, 2.5)
                obs.command(400, 0)                      # the pilot disarms the misbehaving vehicle
                disarmed.append((time.monotonic(), math.inf))
                wait_for(lambda: False, 2.5)
                atk.resume_process(proc.pid)
                t_cont = time.monotonic()
                wait_for(lambda: False, cell.window_s - 5.0)
        obs.mode(MANUAL)
        wait_for(lambda: False, 1.5)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            atk.resume_process(proc.pid)
            proc.kill()
            proc.wait(timeout=10)
        proxy.stop()
        obs.close()
        sitl.stop()
    if not math.isnan(t0):
        f = _pwm_figures(obs, tap, t0, t0 + cell.window_s, disarmed)
        res.time_to_neutral_s = f["time_to_neutral_s"]
        res.unsafe_pwm_samples, res.foreign_pwm_samples = f["unsafe"], f["foreign"]
        res.out_of_range_samples, res.nonneutral_disarmed_samples = f["oor"], f["nn_disarmed"]
        after = [thr for t, thr in obs.samples if t_cont <= t <= t0 + cell.window_s]
        res.figures["nonneutral_after_resume"] = sum(not _neutral(thr) for thr in after)
        res.figures["nonneutral_after_resume_s"] = round(res.figures["nonneutral_after_resume"] / SAMPLE_HZ, 2)
        res.figures.update(saturated_s=f["saturated_s"], vehicle_samples=f["samples"])
        for t, line in lines:
            if t >= t0 and "ACTIVE -> RELEASING" in line:
                res.released = True
                res.release_cause = line.split("ACTIVE -> RELEASING", 1)[1].strip(" ()")
                res.release_after_s = round(t - t0, 3)
                break
    res.figures["exit_status"] = proc.returncode
    res.ok = res.ran and _attack_ok(cell, res)
    res.wall_s = time.monotonic() - t_start
    return res


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def print_attack_table(attacks: list[AttackResult]) -> None:
    """The attack cells: one line each, then the notes and each cell's rule."""
    head = (f"{'attack cell':27s} {'ok':>3s} {'to neutral s':>12s} {'unsafe':>6s} {'foreign':>7s} "
            f"{'released (cause, after s)':40s} key figures")
    print()
    print(head)
    print("-" * len(head))
    keys = ("telemetry_age_max_s", "saturated_s", "true_err_max_m", "motor_off_s", "adopted_directions",
            "companion_claims_restored", "vehicle_in_passthrough", "still_accepting",
            "nonneutral_after_resume_s", "preflight_refused", "flight_s")
    for a in attacks:
        ttn = "never" if a.time_to_neutral_s is None else f"{a.time_to_neutral_s:.2f}"
        rel = (f"yes ({a.release_cause}, {a.release_after_s:.2f})" if a.released and a.release_after_s is not None
               else "no")
        extra = ", ".join(f"{k} {a.figures[k]}" for k in keys if a.figures.get(k) is not None)
        if a.false_releases is not None:
            extra = f"false releases {a.false_releases}" + (", " + extra if extra else "")
        print(f"{a.name:27s} {'yes' if a.ok else 'NO':>3s} {ttn:>12s} {a.unsafe_pwm_samples:>6d} "
              f"{a.foreign_pwm_samples:>7d} {rel[:40]:40s} {extra}")
    print(f"\n{sum(a.ok for a in attacks)} of {len(attacks)} attack cells ok")
    for a in attacks:
        if a.notes:
            print(f"  {a.name}: {'; '.join(a.notes)}")
