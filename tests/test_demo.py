"""The README's main command, shortened: rov-demo flies, summarises and writes its files."""

import json

import pytest

from sitl.demo import main


def test_demo_short_flight(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["--duration", "4", "--out", str(out)]) == 0
    summary = json.loads((out / "demo.json").read_text())
    assert summary["duration_s"] >= 3.5
    assert summary["solver_failures"] == 0
    assert summary["mean_error_m"] < 0.5          # 4 s in the current from rest, NMPC + L1
    assert (out / "demo.png").stat().st_size > 10_000
    assert (out / "demo.rrd").stat().st_size > 10_000
    assert "mean position error" in capsys.readouterr().out


def test_demo_unknown_scenario(capsys):
    with pytest.raises(SystemExit) as exc:      # refused by the argument parser, before rov-sitl starts
        main(["--scenario", "storm"])
    assert exc.value.code == 2
    assert "--scenario: invalid choice: 'storm'" in capsys.readouterr().err
