"""rov-bench campaign: determinism across workers, resume, validation, the missing extra."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import pytest

pytest.importorskip("dask.distributed")
pytest.importorskip("pyarrow")

from companion.config import ConfigError  # noqa: E402
from companion.safety.causes import Cause  # noqa: E402
from sitl.bench import cli  # noqa: E402
from sitl.campaign.spec import load_campaign, parse_only, run_spec  # noqa: E402

TINY = """\
name: tiny
master_seed: 3
duration_s: 2
seeds: 2
controllers: [nmpc, l1_nmpc]
presets: [realtime]
transient_s: 1
axes:
  sensors: realistic
  failed_thruster: {choice: [none, 5]}
  delay_s: {uniform: [0, 0.1]}
  current_speed_m_s: {uniform: [0.0, 1.0]}
  current_direction_deg: {uniform: [0, 360]}
  model_error: {uniform: [0.0, 0.4]}
  heading_deg: {uniform: [-180, 180]}
"""
#: columns that measure the machine, not the run
TIMING = {"wall_s", "solve_ms_median"}


def _rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq
    return pq.read_table(out / "runs.parquet").to_pylist()


def _strip(rows: list[dict]) -> list[dict]:
    """The rows without TIMING, NaN as "nan" (NaN != NaN would fail an equal comparison)."""
    return [{k: "nan" if isinstance(v, float) and math.isnan(v) else v
             for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("campaign")
    (d / "tiny.yaml").write_text(TINY)
    return d


@pytest.fixture(scope="module")
def one_worker(tiny: Path) -> list[dict]:
    out = tiny / "w1"
    assert cli.main([ "campaign", str(tiny / "tiny.yaml"), "--workers", "1", "--out", str(out),
                     "--no-figures"]) == 0
    return _rows(out)


@pytest.mark.integration
def test_same_rows_with_one_and_two_workers(tiny: Path, one_worker: list[dict]) -> None:
    out = tiny / "w2"
    assert cli.main(["campaign", str(tiny / "tiny.yaml"), "--workers", "2", "--out", str(out)]) == 0
    two = _rows(out)
    assert [r["index"] for r in one_worker] == [0, 1, 2, 3]
    assert _strip(two) == _strip(one_worker)
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 4 and s["workers"] == 2 and s["wall_s"] > 0
    assert s["failed_runs"] == sum(r["failed"] for r in two)
    assert set(s["controllers"]) == {"nmpc", "l1_nmpc"}
    assert set(s["controllers"]["nmpc"]["mean_error_m"]) == {"p50", "p95", "p99", "max"}
    assert "--only" in s["worst_runs"][0]["command"]
    # what failed means is written down, and the reasons add up
    assert "failed = diverged" in s["failure_definition"] and "1 m" in s["failure_definition"]
    for name, c in s["controllers"].items():
        mine = [r for r in two if r["controller"] == name]
        assert sum(c["released_by"].values()) == sum(r["released"] for r in mine)
        assert c["failed_runs"] == sum(r["diverged"] or r["released"] for r in mine)
    assert (out / "error_cdf.png").stat().st_size > 0 and (out / "failure_by_axis.png").exists()
    # the runs differ (the draws reach the simulation) and pairs share their draws
    assert len({r["mean_error_m"] for r in two}) == 4
    assert two[0]["current_speed_m_s"] == two[1]["current_speed_m_s"] != two[2]["current_speed_m_s"]


@pytest.mark.integration
def test_resume_runs_only_the_missing_indexes(tiny: Path, one_worker: list[dict]) -> None:
    """An interrupted campaign (rows 0 and 2 on disk, a half-written temp file) resumes: the
    rows there are kept as they are (marked), only 1 and 3 run, none is lost."""
    from sitl.campaign.store import RunStore

    camp = load_campaign(tiny / "tiny.yaml")
    out = tiny / "resume"
    store = RunStore(out)
    store.open(camp.as_dict(), camp.digest, resume=False)
    for r in (one_worker[0], one_worker[2]):
        store.write({**r, "wall_s": -1.0})            # a marker: redone rows would lose it
    (store.runs_dir / "run-000003.parquet.tmp").write_bytes(b"PAR1 killed mid-write")
    assert store.done_indexes() == {0, 2}
    # without --resume the finished runs are refused, not overwritten
    assert cli.main(["campaign", str(tiny / "tiny.yaml"), "--workers", "1", "--out", str(out)]) == 2
    assert cli.main(["campaign", str(tiny / "tiny.yaml"), "--workers", "1", "--out", str(out),
                     "--resume", "--no-figures"]) == 0
    rows = _rows(out)
    assert [r["index"] for r in rows] == [0, 1, 2, 3]
    assert [r["wall_s"] for r in rows if r["index"] in (0, 2)] == [-1.0, -1.0]
    assert all(r["wall_s"] > 0 for r in rows if r["index"] in (1, 3))
    assert _strip(rows) == _strip(one_worker)
    s = json.loads((out / "summary.json").read_text())
    assert s["resumed_runs"] == 2 and s["runs"] == 4
    # another campaign in the same folder is refused
    other = tiny / "other.yaml"
    other.write_text(TINY.replace("master_seed: 3", "master_seed: 4"))
    assert cli.main(["campaign", str(other), "--out", str(out), "--resume"]) == 2


def test_run_spec_is_a_function_of_file_and_index(tiny: Path) -> None:
    c = load_campaign(tiny / "tiny.yaml")
    assert c.runs == 4
    a, b = run_spec(c, 2), run_spec(c, 2)
    assert a == b
    assert (run_spec(c, 0).controller, run_spec(c, 1).controller) == ("nmpc", "l1_nmpc")
    # same draws for both controllers of a (cell, seed), other draws for the next seed
    assert dataclasses.replace(run_spec(c, 1), index=0, controller="nmpc") == run_spec(c, 0)
    assert run_spec(c, 2).model_factors != run_spec(c, 0).model_factors
    f = run_spec(c, 0)
    assert all(abs(x - 1.0) <= f.model_error for x in f.model_factors)
    with pytest.raises(ConfigError):
        run_spec(c, 4)


@pytest.mark.integration
def test_fly_without_effects_matches_closed_loop_simulate() -> None:
    """No sensors, delay, failure or model error: the campaign's loop is simulate()'s with the
    companion's allocation to pulses as its actuator."""
    from companion.model import load_vehicle
    from companion.mission.reference import load_trajectory
    from companion.thrust.allocation import pwm_to_wrench
    from sitl.campaign.sim import _allocator, controller_config, fly, thrusters
    from sitl.world.closed_loop import simulate
    from sitl.world.disturbances import Condition

    c = load_campaign("campaigns/quick.yaml")
    s = dataclasses.replace(run_spec(c, 1), sensors="ideal", failed_thruster=0, delay_s=0.0,
                            model_error=0.0, model_factors=(1.0,) * 22, current_speed_m_s=0.5,
                            current_direction_deg=90.0, heading_deg=math.nan, duration_s=1.0,
                            estimator="none", preset="realtime")     # the wrench through the allocation
    row = fly(s)
    alloc, cfg = _allocator(s.battery_v), thrusters(s.battery_v)
    res = simulate(load_vehicle(), controller_config("realtime", s.rate_hz), load_trajectory("sine"),
                   Condition("c", "current", (0.5 * math.cos(math.pi / 2), 0.5, 0.0)),
                   use_l1=True, duration=1.0, seed=s.noise_seed,
                   actuator=lambda t, r: pwm_to_wrench(alloc.wrench_to_pwm(r.tau)[0], cfg))
    assert row["mean_error_m"] == res.metrics["mean_error_m"]
    assert row["max_error_m"] == res.metrics["max_error_m"]
    # and each effect changes the run
    for change in ({"failed_thruster": 5}, {"sensors": "realistic"}, {"delay_s": 0.1},
                   {"estimator": "kalman"}, {"rate_hz": 40.0}, {"battery_v": 10.0}):
        assert fly(dataclasses.replace(s, **change))["mean_error_m"] != row["mean_error_m"]


@pytest.mark.parametrize("edit, message", [
    (("seeds: 2", "seeds: 0"), "seeds: = 0: must be an integer in [1, 1000000]"),
    (("controllers: [nmpc, l1_nmpc]", "controllers: [pid]"), "controllers[0]: = 'pid'"),
    (("presets: [realtime]", "presets: [fast]"), "presets[0]: = 'fast': unknown preset"),
    (("sensors: realistic", "sensors: murky"), "axes.sensors: = 'murky': must be one of"),
    (("{choice: [none, 5]}", "{choice: [none, 9]}"), "axes.failed_thruster.choice[1]: = 9"),
    (("{uniform: [0, 0.1]}", "{uniform: [0.1, 0]}"), "axes.delay_s.uniform"),
    (("{uniform: [0.0, 0.4]}", "{grid: [0.0, 5.0]}"), "axes.model_error.grid[1]: = 5.0"),
    (("heading_deg:", "heading:"), "axes.heading: unknown field"),
    (("{uniform: [0, 360]}", "{between: [0, 360]}"), "axes.current_direction_deg: = "),
    (("sensors: realistic", "sensors: realistic\n  estimator: ekf"),
     "axes.estimator: = 'ekf': must be one of none, kalman, kalman_no_lookahead"),
    (("sensors: realistic", "sensors: realistic\n  estimator: {grid: [kalman, kalman]}"),
     "axes.estimator.grid: = ['kalman', 'kalman']: values repeat"),
    (("sensors: realistic", "sensors: realistic\n  rate_hz: 30"),
     "axes.rate_hz: = 30: the period 0.0333333 s must be a whole multiple of 0.005 s"),
    (("sensors: realistic", "sensors: realistic\n  rate_hz: 8"),
     "axes.rate_hz: = 8: preset realtime's nmpc.dt = 0.05 s must be a whole multiple"),
    (("sensors: realistic", "sensors: realistic\n  rate_hz: {uniform: [10, 20]}"),
     "axes.rate_hz: a control rate is a fixed value"),
    (("sensors: realistic", "sensors: realistic\n  rate_hz: 500"), "axes.rate_hz: = 500: must be a number in [1, 200]"),
])
def test_validation_errors_are_one_line(tmp_path: Path, capsys, edit, message) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(TINY.replace(*edit))
    assert cli.main(["campaign", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "o").exists()


def test_only_parsing() -> None:
    assert parse_only("3,0-4/2,7", 10) == [0, 2, 3, 4, 7]
    for bad in ("x", "3-1", "10", "-1"):
        with pytest.raises(ConfigError):
            parse_only(bad, 10)


def test_missing_extra_says_how_to_install(monkeypatch, capsys, tiny: Path) -> None:
    monkeypatch.setitem(sys.modules, "dask.distributed", None)   # import raises ImportError
    assert cli.main(["campaign", str(tiny / "tiny.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'bluerov-companion[campaign]'" in err


def test_campaign_files_ship_valid() -> None:
    q, f = load_campaign("campaigns/quick.yaml"), load_campaign("campaigns/full.yaml")
    assert 40 <= q.runs <= 60 and f.runs >= 1000


KILLED = """\
name: killed
master_seed: 5
duration_s: 3
seeds: 6
controllers: [nmpc, l1_nmpc]
presets: [realtime]
transient_s: 1
axes:
  current_speed_m_s: {uniform: [0.0, 0.6]}
  current_direction_deg: {uniform: [0, 360]}
  model_error: {uniform: [0.0, 0.3]}
"""


@pytest.mark.integration
def test_a_killed_campaign_resumes_without_redoing_or_losing_runs(tmp_path: Path) -> None:
    """``rov-bench campaign`` in its own process group, SIGKILLed (client, nanny and worker at
    once) once some but not all of its 12 runs are on disk: every file left is a whole row,
    ``--resume`` keeps those files untouched (same bytes, same inode, same mtime), runs only the
    others, and the result equals an uninterrupted run of the same file."""
    import os
    import signal
    import subprocess
    import time

    import pyarrow.parquet as pq

    from sitl.campaign.store import RunStore

    f = tmp_path / "killed.yaml"
    f.write_text(KILLED)
    runs = load_campaign(f).runs
    assert runs == 12
    out = tmp_path / "out"
    store = RunStore(out)
    cmd = [sys.executable, "-m", "sitl.bench.cli", "campaign", str(f), "--workers", "1",
           "--out", str(out), "--no-figures"]
    log = (tmp_path / "killed.log").open("w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while len(store.done_indexes()) < 3:                  # poll the store, bounded
            assert proc.poll() is None, (tmp_path / "killed.log").read_text()
            assert time.monotonic() < deadline, "no 3 runs written within 120 s"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)                  # the group this test started
        proc.wait(timeout=30)
        log.close()
    assert proc.returncode == -signal.SIGKILL
    done = store.done_indexes()
    assert 3 <= len(done) < runs, f"{len(done)} runs done when killed: the kill came too late"
    assert not (out / "runs.parquet").exists()
    before = {}
    for p in store.runs_dir.glob("run-*.parquet"):          # whole files only, each one row
        assert pq.read_table(p).num_rows == 1
        st = p.stat()
        before[p.name] = (p.read_bytes(), st.st_ino, st.st_mtime_ns)
    assert len(before) == len(done)

    assert cli.main(["campaign", str(f), "--workers", "1", "--out", str(out), "--resume",
                     "--no-figures"]) == 0
    for name, (data, ino, mtime) in before.items():         # not rewritten, not recomputed
        p = store.runs_dir / name
        assert (p.read_bytes(), p.stat().st_ino, p.stat().st_mtime_ns) == (data, ino, mtime)
    rows = _rows(out)
    assert [r["index"] for r in rows] == list(range(runs))  # each exactly once
    assert json.loads((out / "summary.json").read_text())["resumed_runs"] == len(done)

    whole = tmp_path / "whole"
    assert cli.main(["campaign", str(f), "--workers", "1", "--out", str(whole),
                     "--no-figures"]) == 0
    assert _strip(rows) == _strip(_rows(whole))


def test_release_rules_default_to_the_companions() -> None:
    from companion.service.settings import load_companion_config
    from sitl.campaign.spec import MAX_FAILED_SOLVES, MAX_TILT_RAD

    cfg = load_companion_config()
    assert (cfg.max_failed_solves, cfg.max_tilt) == (MAX_FAILED_SOLVES, MAX_TILT_RAD)
    c = load_campaign("campaigns/full.yaml")
    assert (c.max_failed_solves, c.max_tilt_rad) == (MAX_FAILED_SOLVES, MAX_TILT_RAD)


@pytest.mark.integration
def test_release_reason_is_the_first_rule_broken_after_the_transient() -> None:
    """A dead vertical thruster tilts the vehicle within the first tenth of a second; the error
    rule alone fires at the first judged sample; before transient_s nothing is judged."""
    from sitl.campaign.sim import fly

    c = load_campaign("campaigns/quick.yaml")
    s = dataclasses.replace(run_spec(c, 0), sensors="ideal", failed_thruster=5, delay_s=0.0,
                            model_error=0.0, model_factors=(1.0,) * 22, current_speed_m_s=0.0,
                            heading_deg=math.nan, duration_s=1.0, transient_s=0.0,
                            release_error_m=100.0, max_tilt_rad=0.05, estimator="none")
    tilt = fly(s)
    assert tilt["tilt_max_rad"] > 0.05
    assert (tilt["failed"], tilt["released"], tilt["diverged"]) == (True, True, False)
    assert tilt["release_reason"] == Cause.LIMIT and 0.0 < tilt["release_t_s"] < 0.5
    error = fly(dataclasses.replace(s, max_tilt_rad=1.5, release_error_m=0.001, transient_s=0.5))
    assert (error["release_reason"], error["release_t_s"], error["failed"]) == \
        (Cause.PILOT_STICK_INPUT, 0.5, True)
    both = fly(dataclasses.replace(s, release_error_m=0.001, transient_s=0.5))
    # both rules broken at the first judged sample: the companion's own rule is named
    assert (both["release_reason"], both["release_t_s"]) == (Cause.LIMIT, 0.5)
    judged_never = fly(dataclasses.replace(s, release_error_m=0.001, transient_s=1.5))
    assert (judged_never["failed"], judged_never["release_reason"]) == (False, "")
    assert math.isnan(judged_never["release_t_s"])


@pytest.mark.integration
def test_estimator_and_rate_default_to_the_companions_and_are_in_the_digest(tmp_path: Path) -> None:
    from companion.service.settings import load_companion_config

    cfg = load_companion_config()
    want = "none" if cfg.state_filter != "kalman" else (
        "kalman" if cfg.compensate_delay else "kalman_no_lookahead")
    f = tmp_path / "t.yaml"
    f.write_text(TINY)
    c = load_campaign(f)
    assert (run_spec(c, 0).estimator, run_spec(c, 0).rate_hz) == (want, cfg.rate_hz)
    digests = {c.digest}
    for extra in ("estimator: none", "estimator: kalman", "rate_hz: 40"):
        f.write_text(TINY.replace("sensors: realistic", f"sensors: realistic\n  {extra}"))
        digests.add(load_campaign(f).digest)
        assert run_spec(load_campaign(f), 0).inputs()[extra.split(":")[0]] == \
            {"estimator: none": "none", "estimator: kalman": "kalman", "rate_hz: 40": 40.0}[extra]
    assert len(digests) == 3 + (want not in ("none", "kalman"))   # the default's file is one of them
    # a grid over the estimator: one cell per value
    f.write_text(TINY.replace("sensors: realistic", "sensors: realistic\n  estimator: {grid: [none, kalman]}"))
    g = load_campaign(f)
    assert g.runs == 8 and [run_spec(g, i).estimator for i in (0, 3, 4, 7)] == ["none", "none", "kalman", "kalman"]


def _realistic(controller: int, **kw):
    """A realistic-sensor run of quick.yaml without current, failure or model error, 6 s."""
    c = load_campaign("campaigns/quick.yaml")
    kw = {"duration_s": 6.0, "transient_s": 3.0, **kw}
    return dataclasses.replace(run_spec(c, controller), sensors="realistic", failed_thruster=0,
                               model_error=0.0, model_factors=(1.0,) * 22, current_speed_m_s=0.0,
                               heading_deg=math.nan, **kw)


@pytest.mark.integration
def test_the_kalman_path_is_flown_as_the_service_flies_it(monkeypatch) -> None:
    """estimator kalman at 20 Hz: the filter fuses samples stamped when they were measured (50 Hz
    streams), gets each tick's wrench acting command_delay(rtt) later, and the NMPC starts from
    kf.state(t + delay_estimate(rtt, period)) with the reference at the same look-ahead, rtt as
    TIMESYNC measures it; the same spec twice gives the same row."""
    import sitl.campaign.sim as sim
    from companion.estimation.kalman import command_delay, delay_estimate

    s = _realistic(1, delay_s=0.05, estimator="kalman", rate_hz=20.0, duration_s=2.0)
    calls: dict[str, list] = {"state": [], "wrench": [], "att": [], "pos": [], "step": []}

    class Spy(sim.KalmanEstimator):
        def state(self, t):
            calls["state"].append(t)
            return super().state(t)

        def on_wrench(self, t, tau, delay=0.0):
            calls["wrench"].append((t, tau is None, delay))
            return super().on_wrench(t, tau, delay)

        def on_attitude(self, t, vals):
            calls["att"].append(t)
            return super().on_attitude(t, vals)

        def on_position(self, t, vals):
            calls["pos"].append(t)
            return super().on_position(t, vals)

    real_step = sim.TrackingController.step

    def step(self, t, x, disturbance=None):
        calls["step"].append(t)
        return real_step(self, t, x, disturbance)

    monkeypatch.setattr(sim, "KalmanEstimator", Spy)
    monkeypatch.setattr(sim.TrackingController, "step", step)
    row = sim.fly(s)
    rtt = 0.03 + 0.03 + 2 * 0.05    # the link's two ways, as TIMESYNC measures them (at arrival)
    look = delay_estimate(rtt, 0.05)
    ticks = [k * 0.05 for k in range(40)]
    assert calls["step"] == pytest.approx([t + look for t in ticks])
    assert calls["state"][-40:] == pytest.approx([t + look for t in ticks])
    run = [w for w in calls["wrench"] if not w[1]]                  # the run's known wrenches
    assert [w[0] for w in run] == pytest.approx(ticks)
    assert {round(w[2], 12) for w in run} == {round(command_delay(rtt), 12)}
    assert all(w[1] for w in calls["wrench"] if w[0] < 0)           # before engage: unknown
    # stamps on the 50 Hz grid; at 20 Hz the batch keeps the latest attitude of each tick
    for t in calls["att"] + calls["pos"]:
        assert abs(t / 0.02 - round(t / 0.02)) < 1e-6
    assert 35 <= sum(t >= 0 for t in calls["att"]) <= 40
    assert _strip([row]) == _strip([sim.fly(s)])


@pytest.mark.integration
def test_the_filter_tracks_realistic_sensors_better_than_the_raw_samples() -> None:
    """The companion's controller (L1 + NMPC) on the realistic profile, 6 s. Measured: 0.17 m
    mean error after the transient with the samples as they are, 0.033 m with the filter;
    at 0.05 s extra delay each way 5.0 m (tilt release) against 0.10 m on the +-50 box; through
    the companion's allocation (K, M, N within 34, 19, 31 N m) 0.45 m max, not released."""
    from sitl.campaign.sim import fly

    raw, kf = (fly(_realistic(1, delay_s=0.0, estimator=e)) for e in ("none", "kalman"))
    assert not kf["failed"] and kf["mean_error_after_transient_m"] < 0.06
    assert kf["mean_error_after_transient_m"] < 0.4 * raw["mean_error_after_transient_m"]
    raw, kf = (fly(_realistic(1, delay_s=0.05, estimator=e)) for e in ("none", "kalman"))
    assert raw["failed"] and not kf["failed"] and kf["max_error_after_transient_m"] < 0.8
