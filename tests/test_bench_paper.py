"""A shortened `rov-bench paper` writes well-formed JSON and the figures (issue 3)."""

import json
import math

from sitl.bench.cli import main
from sitl.bench.paper import CELL_KEYS


def test_short_paper_run_writes_json_and_figures(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["paper", "--duration", "0.6", "--trajectory", "sine", "--condition", "none",
               "random", "--preset", "paper", "--seed", "3", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "[ 4/4]" in text and "reduction" in text and "23.4%" in text
    report = json.loads((out / "paper.json").read_text())
    assert set(report) == {"cells", "paper_reduction_pct", "config"}
    cells = report["cells"]
    assert len(cells) == 4
    assert {(c["condition"], c["controller"]) for c in cells} == {
        ("none", "nmpc"), ("none", "l1_nmpc"), ("random", "nmpc"), ("random", "l1_nmpc")}
    for c in cells:
        assert list(c) == CELL_KEYS
        assert c["trajectory"] == "sine"
        for k in CELL_KEYS[3:]:
            assert isinstance(c[k], (int, float)) and math.isfinite(c[k])
        assert c["tau_abs_max"] <= 50.0
        assert c["solver_failures"] == 0
    assert report["paper_reduction_pct"]["helix"]["random"] == 27.3
    assert report["config"]["preset"] == "paper" and report["config"]["seed"] == 3
    for name in ("paths3d", "axes", "error", "bars", "wrench"):
        assert (out / f"sine_{name}.png").stat().st_size > 1000


def test_bad_condition_is_one_line_error(tmp_path, capsys):
    rc = main(["paper", "--duration", "0.1", "--condition", "storm", "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "unknown condition 'storm'" in err and "\n" not in err


def test_runs_are_deterministic_for_a_seed():
    from sitl.bench.paper import _run_cell
    job = (0, "paper", "sine", "random", "l1_nmpc", 0.6, 7)
    a, b = _run_cell(job)[1], _run_cell(job)[1]
    for k in ("mean_error_m", "rms_error_m", "max_error_m", "final_error_m", "tau_abs_max"):
        assert a[k] == b[k]
    c = _run_cell((0, "paper", "sine", "random", "l1_nmpc", 0.6, 8))[1]
    assert c["final_error_m"] != a["final_error_m"]
