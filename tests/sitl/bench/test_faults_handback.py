"""The handback cells of ``rov-bench faults`` (issue 23) and its ``--soak MINUTES``.

The flying cells run rov-sitl in real time (a minute or more each); here only what they are made
of, the options, and the two cells that need no vehicle (``--rerun save`` to /dev/full and to a
FIFO, issue 23.8) are run.
"""

import json
import subprocess
import time
from pathlib import Path

import pytest

from sitl.bench.cli import build_parser, main
from sitl.bench.faults.handback_cells import HANDBACK_RULES, handback_cells
from sitl.bench.faults.soak import _start_hogs


@pytest.mark.parametrize("quick", [True, False])
def test_every_item_of_issue_23_judged_at_the_vehicle_has_a_cell_with_a_one_line_rule(quick):
    cells = handback_cells(quick)
    assert {c.kind for c in cells} == set(HANDBACK_RULES)
    assert len({c.name for c in cells}) == len(cells)
    for c in cells:
        assert c.name.startswith("handback:")
        assert c.rule and "\n" not in c.rule and "{" not in c.rule, c.name


def test_the_handback_cells_and_the_soak_are_options_of_rov_bench_faults(capsys):
    p = build_parser()
    args = p.parse_args(["faults", "--quick", "--cells", "handback:guided", "handback:rerun"])
    assert args.cells == ["handback:guided", "handback:rerun"]
    args = p.parse_args(["faults", "--soak", "2", "--hogs", "0"])
    assert args.soak == 2.0 and args.hogs == 0
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["faults", "--soak", "0"])
    assert exc.value.code == 2
    assert len([ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]) == 1


def test_a_soak_hog_is_bounded_and_ends_by_itself():
    hogs = _start_hogs(1, 0.2)
    try:
        end = time.monotonic() + 10.0
        while hogs[0].poll() is None and time.monotonic() < end:
            time.sleep(0.05)     # waiting for another process to end (bounded)
        assert hogs[0].returncode == 0
    finally:
        for h in hogs:
            if h.poll() is None:
                h.kill()
            h.wait(timeout=5)


@pytest.mark.integration
@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full on this system")
def test_rerun_to_a_full_device_or_a_fifo_is_one_line_and_exit_2_before_any_link(tmp_path):
    """The cells run ``rov-companion run --rerun save`` against a listening port of their own:
    one line, status 2, and nothing ever connects (before, /dev/full ended in a traceback and a
    FIFO blocked the start)."""
    out = tmp_path / "faults.json"
    assert main(["faults", "--cells", "handback:rerun", "--json", str(out)]) == 0
    cells = json.loads(out.read_text())["handback"]
    assert [c["name"] for c in cells] == ["handback:rerun-dev-full", "handback:rerun-fifo"]
    for c in cells:
        assert c["ok"] and c["rule"]
        assert c["figures"]["exit_status"] == 2 and c["figures"]["stderr_lines"] == 1
        assert c["figures"]["connections"] == 0 and not c["figures"]["traceback"]


def test_the_hog_is_a_busy_loop_at_nice_0():
    hogs = _start_hogs(1, 5.0)
    try:
        pid = hogs[0].pid
        nice = int(subprocess.run(["ps", "-o", "ni=", "-p", str(pid)], capture_output=True,
                                  text=True).stdout.strip())
        assert nice == 0
    finally:
        for h in hogs:
            h.kill()
            h.wait(timeout=5)


@pytest.mark.integration
def test_the_reboot_cells_give_the_joystick_the_thrusters_with_and_without_the_companion(tmp_path):
    """Issue 23.6 in real time through the fault proxy, judged at the vehicle: ArduSub reboots
    while ACTIVE over a link that stays up. With the companion running (no reboot guard) it
    restores Motor1..8, stays out of the way until the pilot's next GUIDED, and flies again. With
    the companion dead first (the guard installed) the boot restores them. In both, the stick
    moves the thrusters in MANUAL with SERVO1..8 on Motor1..8 at the vehicle."""
    out = tmp_path / "faults.json"
    assert main(["faults", "--cells", "handback:reboot", "--json", str(out)]) == 0
    cells = {c["name"]: c for c in json.loads(out.read_text())["handback"]}
    assert set(cells) == {"handback:reboot", "handback:reboot-companion-down"}
    for c in cells.values():
        f = c["figures"]
        assert c["ok"], (c["name"], f, c.get("notes"))
        assert f["motor_functions_at_the_stick"] is True and f["horizontal_thrusters_moved_by_the_stick"] >= 3
        assert c["unsafe_pwm_samples"] == 0
    alive = cells["handback:reboot"]["figures"]
    assert alive["reboots_seen"] == 1 and alive["engaged_by_itself"] == 0
    assert alive["restored_after_s"] <= 10.0 and alive["engaged_again_after_s"] is not None
