"""rov-bench pi: the Pi 4 tick from a calibrated ratio (issue 26, item 4)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sitl.bench import cli
from sitl.bench.pi_budget import (ENERGY_1000, estimate, fitting_rate, load_pi4, nbody_c,
                                  nbody_python)


def test_the_python_and_c_n_body_give_the_benchmarks_published_energies(tmp_path):
    """The calibration must run the benchmark's arithmetic (the published Pi 4 times are for
    it): both forms give its energies before and after 1000 steps to 1e-9, and each other's
    to 1e-12 after 20000 (energy is conserved to ~1e-5 only: a wrong force would drift)."""
    for e0, e1, _ in (nbody_python(1000), nbody_c(1000, tmp_path)):
        assert abs(e0 - ENERGY_1000[0]) < 1e-9 and abs(e1 - ENERGY_1000[1]) < 1e-9
    py, c = nbody_python(20000), nbody_c(20000, tmp_path)
    assert abs(py[1] - c[1]) < 1e-12 and py[1] != py[0]


def test_the_pi_tick_scales_the_interpreted_and_compiled_parts_by_their_own_ratios():
    loop = {"tick_call_ms": {"median": 4.0, "p99": 10.0}, "tick_ms": {"median": 3.0, "p99": 9.0},
            "solve_ms": {"median": 1.0, "p99": 2.0}}
    est = estimate(loop, r_py=6.0, r_c=5.0)
    assert est["tick_key"] == "tick_call_ms"       # the whole call that holds the loop's thread
    assert est["median_ms"] == pytest.approx(3.0 * 6.0 + 1.0 * 5.0)
    assert est["p99_ms"] == pytest.approx(8.0 * 6.0 + 2.0 * 5.0)
    assert est["p99_bound_ms"] == pytest.approx(10.0 * 6.0)
    # the frames handled just before the tick hold the loop's thread too: interpreted time
    est = estimate({**loop, "between_ms": {"median": 0.5, "p99": 1.5}}, r_py=6.0, r_c=5.0)
    assert est["median_ms"] == pytest.approx(3.5 * 6.0 + 1.0 * 5.0)
    assert est["p99_ms"] == pytest.approx(9.5 * 6.0 + 2.0 * 5.0)
    assert est["median_between_ms"] == 0.5 and est["p99_bound_ms"] == pytest.approx(11.5 * 6.0)
    # a solve longer than the tick (separate percentiles) is capped at the tick
    est = estimate({"tick_ms": {"median": 1.0, "p99": 1.0}, "solve_ms": {"median": 2.0, "p99": 2.0}}, 6.0, 5.0)
    assert est["median_ms"] == pytest.approx(5.0)


def test_the_rate_that_fits_is_the_highest_whole_multiple_within_the_margin():
    # nmpc.dt 0.05 s: 20, 40, 60 ... Hz; 30 % of the period: 15, 7.5, 5, 3.75 ms
    assert fitting_rate(4.0, 0.3, 0.05) == pytest.approx(60.0)
    assert fitting_rate(15.0, 0.3, 0.05) == pytest.approx(20.0)
    assert fitting_rate(15.1, 0.3, 0.05) is None
    assert fitting_rate(15.1, 0.3, 0.2) == pytest.approx(15.0)


def test_the_published_pi_4_figures_are_data():
    pi = load_pi4()
    assert pi.steps == 5_000_000 and pi.python_s > 50 * pi.c_s and 0 < pi.margin < 1


def test_rov_bench_pi_without_a_loop_result_is_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["pi", "--loop-json", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rov-bench loop" in err[0]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert cli.main(["pi", "--loop-json", str(bad)]) == 2
    assert "not a rov-bench loop result" in capsys.readouterr().err
    bad.write_text('{"preset": "thrusters", "tick_ms": 5}')     # a number where stats belong
    assert cli.main(["pi", "--loop-json", str(bad), "--python-steps", "1000", "--c-steps", "1000",
                     "--repeats", "1", "--json", str(tmp_path / "pi.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tick_ms.median" in err[0]


def test_rov_bench_pi_writes_the_ratios_and_the_estimate(tmp_path, capsys):
    loop = tmp_path / "loop.json"
    loop.write_text(json.dumps({"preset": "thrusters", "rate_hz": 20.0, "sensors": "realistic",
                                "tick_call_ms": {"median": 3.0, "p99": 6.0},
                                "solve_ms": {"median": 0.4, "p99": 1.5}}))
    out = tmp_path / "pi.json"
    assert cli.main(["pi", "--loop-json", str(loop), "--python-steps", "20000", "--c-steps", "200000",
                     "--repeats", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    r_py, r_c = res["ratio_python"], res["ratio_c"]
    assert math.isfinite(r_py) and math.isfinite(r_c) and r_py > 0 and r_c > 0
    assert res["pi_tick_ms"]["median_ms"] == pytest.approx(2.6 * r_py + 0.4 * r_c)
    assert res["nmpc_dt"] == pytest.approx(0.05)
    assert res["rate_hz"] == fitting_rate(res["pi_tick_ms"]["p99_ms"], res["margin"], 0.05)
    assert "on a Pi 4: tick median" in capsys.readouterr().out
