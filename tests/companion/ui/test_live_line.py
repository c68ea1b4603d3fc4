"""The live line (rov-companion's status, rov-demo's) and the page say which error they show
(believed: the companion's own estimate; true: a simulator's truth), and no position in
PREFLIGHT rather than the zeros the state starts from."""

from types import SimpleNamespace

import numpy as np

from companion.safety.supervisor import Mode
from companion.service.cli import status_text
from companion.service.flight import TickReport
from companion.service.settings import load_companion_config
from companion.ui.console import position_text, shown_position
from companion.web.state import SnapshotPublisher, WebLink


def companion(mode):
    return SimpleNamespace(
        vehicle_mode=19, armed=True, gates=SimpleNamespace(has_position=True),
        supervisor=SimpleNamespace(mode=mode, reason="", refused="", release_cause=""),
        refusal=SimpleNamespace(line=""), counters=SimpleNamespace(releases={}), reference=None,
        output=None, kalman=None, health=None, cfg=load_companion_config("companion.yaml"))


def report(mode):
    x = np.r_[1.0, 2.0, 3.0, np.zeros(9)]
    return TickReport(0.0, mode, x=x, x_ref=x + np.r_[0.3, 0.4, np.zeros(10)])


def test_the_live_line_calls_the_error_believed():
    line = status_text(companion(Mode.ACTIVE), report(Mode.ACTIVE), 0)
    assert "pos [1.00 2.00 3.00]  believed error 0.500 m" in line


def test_preflight_shows_no_position_and_no_error_even_with_a_sample():
    for mode in (Mode.WAIT_LINK, Mode.PREFLIGHT):
        comp, rep = companion(mode), report(mode)
        rep.x = np.zeros(12)                      # what the state starts from
        line = status_text(comp, rep, 0)
        assert " pos -" in line and "error" not in line and "0.00" not in line
        snap = SnapshotPublisher(WebLink()).publish(comp, rep)
        assert snap.position is None and snap.error_m is None and snap.path_n == 0


def test_a_bench_that_knows_the_truth_says_both():
    assert position_text((1, 2, 3), true_error=0.25, believed_error=0.2) == \
        "pos [1.00 2.00 3.00]  true error 0.250 m  believed error 0.200 m"
    assert position_text(None, believed_error=0.2) == "pos -"
    assert shown_position(Mode.STANDBY, False, np.zeros(12)) is None
