"""`rov-bench latency` (issue 14, item 5; issue 22): a tiny run writes the JSON and the PNG, a
cell is deterministic, bad arguments are one line; the emulator's ``link_latency_s`` keyword; the
campaign's 1 m error rule; the default grid is off the 50 ms tick and flies both missions.

The bench's numbers are not judged here (it prints them); only their shape, the round trip it
measures and reproducibility.
"""

import json
import math
import re

import pytest

from companion.config import ConfigError, config_dir
from sitl.bench.cli import main
from sitl.bench.latency import (CELL_KEYS, DELAYS_MS, QUICK_DELAYS_MS, TRAJECTORIES, CellSpec,
                                cells_for, error_failures, run_cell)
from sitl.harness.clients import MavClient, running_emulator

FLIGHT_S = 1.5


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """`rov-bench latency --delays 35 --trajectories helix --flight 1.5`: two cells (with /
    without compensation)."""
    out = tmp_path_factory.mktemp("latency")
    rc = main(["latency", "--delays", "35", "--trajectories", "helix", "--flight", str(FLIGHT_S),
               "--seed", "3", "--json", str(out / "lat.json")])
    return rc, out


@pytest.mark.integration
def test_json_has_one_cell_per_delay_and_compensation_with_the_issue_keys(tiny):
    rc, out = tiny
    assert rc == 0
    report = json.loads((out / "lat.json").read_text())
    cells = report["cells"]
    assert [(c["trajectory"], c["delay_ms"], c["compensation"]) for c in cells] == \
        [("helix", 35, False), ("helix", 35, True)]
    for c in cells:
        assert list(c)[:len(CELL_KEYS)] == list(CELL_KEYS)
        assert c["loss"] == 0.1 and c["sensors"] == "realistic" and c["scenario"] == "current"
        assert isinstance(c["compensation"], bool)
        assert c["engages"] >= 1 and c["active_s"] > 1.0 and not c["notes"]
        assert isinstance(c["mean_error_m"], float) and math.isfinite(c["mean_error_m"])
        assert c["max_error_m"] >= c["mean_error_m"] >= 0.0
        assert isinstance(c["releases"], int) and c["releases"] == len(c["release_log"])
        assert sum(c["release_causes"].values()) == c["releases"]
        assert c["pwm_out_of_range"] == 0
        assert c["frames_lost"]["up"] > 0 and c["frames_lost"]["down"] > 0   # 10 % loss both ways
        # 35 ms each way and the profile's jitter (up to 10 ms each way), not the 100 ms that a
        # round trip timed at the next 50 ms tick was
        assert 70.0 <= c["rtt_ms_median"] <= 70.0 + 2 * 10.0 + 5.0
        assert c["companion"] == {"compensate_delay": c["compensation"], "trajectory": "helix",
                                  "state_filter": "kalman" if c["compensation"] else "none"}
        assert c["error_failures"] == len(c["error_log"]) == 0      # 1.5 s: all transient
        assert c["failed"] is bool(c["releases"]) and (c["failure"] is None) is not c["failed"]
    assert report["flight_s"] == FLIGHT_S and report["delays_ms"] == [35] and report["seed"] == 3
    assert report["trajectories"] == ["helix"] and report["release_error_m"] == 1.0
    assert report["transient_s"] == 5.0 and report["failed_cells"] == sum(c["failed"] for c in cells)


@pytest.mark.integration
def test_png_is_written_next_to_the_json(tiny):
    _, out = tiny
    assert (out / "lat.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.integration
def test_a_cell_is_deterministic(tmp_path):
    """The same spec flown twice gives the same numbers (only the wall time differs).

    The realtime preset's cold-start solve has a wall-clock budget (20 ms) that a loaded machine
    can cut, the one input lockstep does not fix (the bench counts it in
    ``solves_cut_by_time_budget``); here every budget is out of reach, in a copy of the file."""
    text, n = re.subn(r"max_cpu_time: [0-9.e+-]+", "max_cpu_time: 60.0",
                      (config_dir() / "controller.yaml").read_text())
    assert n >= 1
    ctl = tmp_path / "controller.yaml"
    ctl.write_text(text)
    spec = CellSpec(105, True, flight_s=1.0, seed=5, overrides=(("controller_file", str(ctl)),),
                    trajectory="helix")
    first, again = run_cell(spec), run_cell(spec)
    for c in (first, again):
        c.pop("wall_s")
    assert first["active_s"] > 0.5 and first["solves_cut_by_time_budget"] == 0
    assert again == first


def test_the_default_grid_is_off_the_tick_and_flies_both_missions_both_ways():
    assert DELAYS_MS == (0, 35, 70, 105, 143) and set(QUICK_DELAYS_MS) <= set(DELAYS_MS)
    assert all(d % 50 for d in DELAYS_MS if d)                 # none a whole 50 ms tick
    cells = cells_for(QUICK_DELAYS_MS)
    assert TRAJECTORIES == ("sine", "helix")
    assert {(c.trajectory, c.delay_ms, c.compensation) for c in cells} == \
        {(t, d, comp) for t in TRAJECTORIES for d in QUICK_DELAYS_MS for comp in (False, True)}
    assert len(cells) == 2 * 2 * len(QUICK_DELAYS_MS)


def test_an_error_above_1_m_after_the_transient_fails_each_engagement_once():
    """sitl/campaign/spec.py's rule: after 5 s of its mission an error above 1 m is a failure."""
    first, second = 10.0, 30.0                 # two engagements' mission starts
    samples = [(first + 1.0, first, 3.0),      # in the transient: not judged
               (first + 5.0, first, 1.0),      # at the limit: not above it
               (first + 6.0, first, 1.2),      # the failure
               (first + 7.0, first, 2.0),      # the same engagement again: counted once
               (second + 4.9, second, 5.0),    # the second engagement's transient
               (second + 5.5, second, 0.3),
               (second + 8.0, second, math.nan)]   # not finite: above
    got = error_failures(samples)
    assert got[0] == (first + 6.0, 1.2)
    assert got[1][0] == second + 8.0 and math.isnan(got[1][1]) and len(got) == 2
    assert error_failures(samples, limit=10.0) == [(second + 8.0, got[1][1])]
    assert error_failures(samples, transient=0.0)[0] == (first + 1.0, 3.0)


@pytest.mark.parametrize("argv,words", [
    (["--delays", "-5"], ["--delays", "-5", "[0, 2000]"]),
    (["--delays", "x"], ["--delays", "'x'"]),
    (["--loss", "2"], ["--loss", "[0, 0.5]"]),
    (["--flight", "0"], ["--flight", "> 0"]),
    (["--seed", "-1"], ["--seed"]),
    (["--max-rtt", "0"], ["--max-rtt", "[0.01, 5]"]),
    (["--json", "/proc/nope/l.json"], ["--json", "/proc/nope"]),
    (["--png", "/tmp"], ["--png", "is a folder"]),
    (["--trajectories", "circle"], ["--trajectories", "'circle'"]),
])
def test_bad_arguments_are_one_line_and_exit_2(argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["latency", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("rov-bench latency: error:")
    for w in words:
        assert w in err


# -- the emulator keyword ---------------------------------------------------------------------
@pytest.mark.integration
def test_link_latency_replaces_the_profile_latency_and_keeps_its_jitter():
    with running_emulator(lockstep=True, sensors="realistic", link_latency_s=0.2) as emu, \
            MavClient(emu.ports[0], source_system=250) as gcs:
        assert emu.sensors.telemetry_latency_s == emu.sensors.command_latency_s == 0.2
        assert emu.sensors.jitter_s == 0.01 and emu.sensors.position_rate_hz == 5.0
        gcs.set_message_interval(30, 50.0)                          # ATTITUDE
        gcs.drain()
        emu.advance(1.0)
        ages = []
        while (m := gcs.conn.recv_match(type="ATTITUDE", blocking=False)) is not None:
            ages.append(emu.time - m.time_boot_ms / 1000.0)
        # none arrives sooner than 0.2 s (the profile's own 0.03 s is replaced); the newest is at
        # most a 50 Hz interval, the jitter, a physics step and the ms rounding older
        assert ages and 0.2 - 1e-9 <= min(ages) <= 0.2 + 0.02 + 0.01 + 0.0025 + 0.001


@pytest.mark.integration
@pytest.mark.parametrize("bad", [-0.1, 5.5, math.nan, math.inf])
def test_link_latency_out_of_range_is_one_config_error(bad):
    from sitl.emulator.core import Emulator

    with pytest.raises(ConfigError, match=r"link_latency_s = .*: must be a number in \[0, 5\] s"):
        Emulator(sensors="realistic", link_latency_s=bad, listen=["tcp:127.0.0.1:0"])
