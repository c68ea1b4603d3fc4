"""The degrade cells of ``rov-bench faults`` (issue 23, item 7): one per pattern, each with a rule.

The cells themselves fly rov-sitl in real time (minutes); these tests check only what they are
made of, without a process or a socket.
"""

import pytest

from sitl.bench.faults.link_cells import DEGRADE_CELLS, DEGRADE_RULES, degrade_delay, grid


@pytest.mark.parametrize("quick", [True, False])
def test_every_degrade_pattern_has_a_cell_in_the_grid_and_a_rule(quick):
    cells = {c.pattern: c.name for c in grid(quick) if c.kind == "degrade"}
    assert cells == DEGRADE_CELLS
    assert set(DEGRADE_RULES) == set(DEGRADE_CELLS)


def test_the_growing_delay_goes_from_50_to_300_ms_each_way_within_a_second():
    assert degrade_delay("grow", 0.0) == (pytest.approx(0.05), 0.0)
    assert degrade_delay("grow", 0.5)[0] == pytest.approx(0.175)
    assert degrade_delay("grow", 1.0)[0] == pytest.approx(0.3) == degrade_delay("grow", 5.0)[0]


def test_the_step_and_the_jitter_are_what_their_names_say():
    assert degrade_delay("step", 0.0) == degrade_delay("step", 7.0) == (pytest.approx(0.15), 0.0)
    assert degrade_delay("jitter", 2.0) == (0.0, pytest.approx(0.1))
    assert degrade_delay("bursts-0.5", 2.0) == (0.0, 0.0)     # the bursts are blackouts, not delay
