"""`rov-bench agreement` (issue 22, item 1): the campaign's fast loop and the real service in
lockstep fly the same conditions and agree; the condition -> lockstep mapping and the judging.

The CI test flies :data:`sitl.bench.agreement.QUICK` (10 s flights) both ways; the full set is
the bench's (``rov-bench agreement``), which prints the conditions that disagree.
"""

import math

import numpy as np
import pytest

from companion.service.settings import load_companion_config
from companion.thrust.thrusters import load_thrusters
from sitl.bench.agreement import (CONDITIONS, QUICK, RELEASE_ERROR_M, START_DEPTH_M, TRANSIENT_S,
                                  Condition, Verdict, agree, compare, held_battery, judge,
                                  judge_row, lockstep_setup, run_spec, start_offset)
from sitl.bench.cli import main
from sitl.emulator.core import load_sitl_config, sensor_profile
from sitl.world.battery import Battery


def test_the_full_set_covers_what_the_issue_asks():
    assert len(CONDITIONS) >= 20
    delays = {c.delay_ms for c in CONDITIONS}
    assert any(d % 25 for d in delays) and {17, 35, 62, 105, 143} <= delays
    assert {c.trajectory for c in CONDITIONS} == {"sine", "helix"}
    assert {c.sensors for c in CONDITIONS} == {"ideal", "realistic"}
    assert max(c.current_m_s for c in CONDITIONS) == pytest.approx(0.8)
    assert {c.failed_thruster for c in CONDITIONS} >= {1, 5}
    assert len(set(CONDITIONS)) == len(CONDITIONS)


def test_the_quick_set_is_ci_sized_and_still_has_a_delay_off_the_tick_and_both_missions():
    assert 4 <= len(QUICK) <= 6
    assert all(c.duration_s == 10.0 for c in QUICK)
    assert {c.trajectory for c in QUICK} == {"sine", "helix"}
    assert {c.sensors for c in QUICK} == {"ideal", "realistic"}
    assert any(c.delay_ms % 25 for c in QUICK)
    assert any(c.failed_thruster for c in QUICK) and max(c.current_m_s for c in QUICK) == 0.8


def test_the_run_spec_flies_the_companions_defaults_and_the_condition():
    cfg = load_companion_config()
    c = Condition("helix", "realistic", 62, 0.5, 90.0, 5, 12.0, seed=7)
    s = run_spec(c)
    assert (s.preset, s.controller) == (cfg.controller_preset, "l1_nmpc" if cfg.use_l1 else "nmpc")
    assert s.rate_hz == cfg.rate_hz
    assert s.estimator == ("kalman" if cfg.state_filter == "kalman" and cfg.compensate_delay
                           else s.estimator)
    assert (s.trajectory, s.sensors, s.failed_thruster, s.failure_t_s) == ("helix", "realistic", 5, 0.0)
    assert s.delay_s == pytest.approx(0.062)
    assert (s.current_speed_m_s, s.current_direction_deg) == (0.5, 90.0)
    assert s.model_error == 0.0 and set(s.model_factors) == {1.0} and math.isnan(s.heading_deg)
    assert (s.duration_s, s.transient_s, s.release_error_m) == (12.0, TRANSIENT_S, RELEASE_ERROR_M)
    assert (s.max_failed_solves, s.max_tilt_rad) == (cfg.max_failed_solves, cfg.max_tilt)
    assert s.noise_seed == 7


def test_the_lockstep_setup_adds_the_delay_to_the_profiles_latency_and_switches_the_same_current():
    c = Condition("sine", "realistic", 17, 0.8, 90.0, 1)
    setup = lockstep_setup(c)
    emu = setup.emulator
    prof = sensor_profile(load_sitl_config(), "realistic")
    assert emu["sensors"] == "realistic"
    assert emu["link_latency_s"] == pytest.approx(prof.telemetry_latency_s + 0.017)
    assert emu["fail_thruster"] == [(1, 0.0, "zero")]
    assert emu["scenario"] == "none"              # the current comes on at the mission's start
    assert setup.current.kind == "current"
    np.testing.assert_allclose(setup.current.velocity, (0.0, 0.8, 0.0), atol=1e-12)
    assert emu["x0"][2] == START_DEPTH_M["sine"]
    assert emu["seed"] == c.seed
    # the companion's filter set for the emulated thrusters, as the campaign sets it
    assert setup.overrides == {"trajectory": "sine",
                               "tuning": {"actuator_lag": prof.thruster_time_constant_s}}


def test_the_lockstep_setup_of_an_ideal_still_condition_has_no_delay_no_current_and_no_dead_motor():
    setup = lockstep_setup(Condition("helix", "ideal", 0, 0.0))
    assert setup.emulator["link_latency_s"] == 0.0
    assert setup.overrides["tuning"] == {"actuator_lag": 0.0}   # instant thrusters
    assert "fail_thruster" not in setup.emulator
    assert setup.current.kind == "none"
    assert setup.emulator["x0"][2] == START_DEPTH_M["helix"]


def test_the_emulators_pack_is_held_at_the_runs_battery_voltage():
    cfg = held_battery(load_sitl_config(), 16.0)
    bat = Battery(cfg.battery, load_thrusters(cfg.vehicle).curve_path)
    for _ in range(100):
        bat.step(1.0, np.full(8, 1900.0))        # full thrust for 100 s: no sag, no drain
    assert bat.voltage == pytest.approx(16.0)
    assert bat.thrust_voltage() == pytest.approx(16.0)


def test_the_start_offset_is_the_campaigns_eta0_less_the_trajectorys_start():
    np.testing.assert_allclose(start_offset("sine"), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(start_offset("helix"), [1.0, 1.0, -1.0])


def test_judge_passes_a_flight_under_the_limit_and_averages_after_the_transient_only():
    t = np.arange(0, 10.01, 0.05)
    err = np.where(t < 5.0, 3.0, 0.2)            # a large start transient is not judged
    v = judge(t, err)
    assert v.passed and v.why == ""
    assert v.error_m == pytest.approx(0.2)


def test_judge_fails_an_error_above_one_metre_after_the_transient_and_says_when():
    t = np.arange(0, 10.01, 0.05)
    err = np.where(t >= 7.0, 1.2, 0.3)
    v = judge(t, err)
    assert not v.passed and "error 1.20 m > 1 m at 7.00 s" in v.why


def test_judge_fails_a_release_even_with_a_small_error_and_a_non_finite_error():
    t = np.arange(0, 10.01, 0.05)
    assert not judge(t, np.full(t.size, 0.1), [(6.0, "stale telemetry")]).passed
    err = np.full(t.size, 0.1)
    err[-1] = math.nan
    v = judge(t, err)
    assert not v.passed and v.error_m == math.inf


def test_judge_row_reads_a_campaign_rows_release_and_error_rule_the_same_way():
    base = {"released": False, "release_reason": "", "release_t_s": math.nan, "diverged": False,
            "mean_error_after_transient_m": 0.3, "max_error_after_transient_m": 0.6}
    assert judge_row(base) == Verdict(True, 0.3, "")
    err = dict(base, released=True, release_reason="pilot stick input", release_t_s=8.0,
               max_error_after_transient_m=1.3)
    assert not judge_row(err).passed and "8.00 s" in judge_row(err).why
    stale = dict(base, released=True, release_reason="stale telemetry", release_t_s=6.0)
    assert not judge_row(stale).passed and "stale telemetry" in judge_row(stale).why


def test_agree_needs_the_same_verdict_and_an_error_within_ten_percent_or_five_centimetres():
    assert agree(Verdict(True, 0.10), Verdict(True, 0.14))[0]           # 4 cm < 5 cm
    assert not agree(Verdict(True, 0.10), Verdict(True, 0.16))[0]       # 6 cm > max(1.6, 5) cm
    assert agree(Verdict(False, 1.05), Verdict(False, 0.96))[0]         # 9 cm < 9.6 cm
    assert not agree(Verdict(False, 1.10), Verdict(False, 0.96))[0]     # 14 cm > 9.6 cm
    ok, why = agree(Verdict(True, 0.2), Verdict(False, 0.2))
    assert not ok and "sim passed, lockstep failed" in why


def test_bad_arguments_are_one_line_and_exit_2(capsys):
    assert main(["agreement", "--quick", "--only", "1"]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:
        main(["agreement", "--only", str(len(CONDITIONS))])
    assert exc.value.code == 2


@pytest.mark.integration
@pytest.mark.parametrize("cond", QUICK, ids=[c.name for c in QUICK])
def test_the_quick_set_agrees(cond):
    r = compare(cond)
    assert r["agree"], f"{cond.name}: {r['disagreement']} (sim {r['sim']}, lockstep {r['lockstep']})"
