"""Telemetry to 12-state with sanity checks."""

import math

import numpy as np
import pytest

from companion.state import StateEstimator


def test_body_velocity_through_rotation():
    s = StateEstimator()
    assert s.on_attitude(0.0, 100, 0.0, 0.0, math.pi / 2, 0.1, 0.2, 0.3)
    assert s.on_position(0.0, 100, 1.0, 2.0, 3.0, 0.0, 1.0, 0.0)  # moving east
    x = s.state()
    assert np.allclose(x[:3], [1, 2, 3])
    # heading east: the east velocity is pure surge
    assert np.allclose(x[6:9], [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(x[9:], [0.1, 0.2, 0.3])


@pytest.mark.parametrize("bad", [
    (math.nan, 0, 0, 0, 0, 0), (0, math.inf, 0, 0, 0, 0), (0, 0, 4.0, 0, 0, 0), (0, 0, 0, 50.0, 0, 0),
])
def test_bad_attitude_rejected(bad):
    s = StateEstimator()
    assert s.on_attitude(0.0, 100, 0.1, 0.0, 0.0, 0, 0, 0)
    assert not s.on_attitude(0.1, 200, *bad)
    assert s.att.rejected == 1
    assert s.state()[3] == pytest.approx(0.1)


def test_position_jump_and_time_backwards_rejected():
    s = StateEstimator()
    assert s.on_position(0.0, 1000, 0, 0, 0, 0, 0, 0)
    assert not s.on_position(0.1, 1100, 50.0, 0, 0, 0, 0, 0)        # 50 m in 0.1 s
    assert not s.on_position(0.2, 900, 0.01, 0, 0, 0, 0, 0)         # time went back
    assert s.on_position(0.3, 1300, 0.2, 0, 0, 0.5, 0, 0)
    assert s.pos.rejected == 2 and s.pos.accepted == 2
    assert not s.on_position(0.4, 1400, 0, 0, 0, 9.0, 0, 0)         # absurd speed
    assert s.on_position(0.5, 500, 0.0, 0, 0, 0, 0, 0) is False     # small step back
    assert s.on_position(0.5, 1500, 0.25, 0, 0, 0, 0, 0)


def test_yaw_wrap_is_not_a_jump():
    s = StateEstimator()
    assert s.on_attitude(0.0, 100, 0, 0, math.pi - 0.01, 0, 0, 0)
    assert s.on_attitude(0.1, 200, 0, 0, -math.pi + 0.01, 0, 0, 0)


def test_ages_and_reboot():
    s = StateEstimator()
    assert s.ages(5.0) == (math.inf, math.inf) and not s.has_position
    s.on_attitude(1.0, 50_000, 0, 0, 0, 0, 0, 0)
    assert s.ages(1.5)[0] == pytest.approx(0.5)
    # autopilot reboot: time_boot_ms restarts; believed after REBOOT_CONFIRM samples
    accepted = [s.on_attitude(2.0 + 0.02 * k, 100 + 20 * k, 0, 0, 0, 0, 0, 0) for k in range(5)]
    assert accepted == [False] * 4 + [True] and s.reboots == 1


def test_one_forged_reboot_frame_is_rejected_but_a_real_reboot_is_believed():
    s = StateEstimator()
    assert s.on_position(0.0, 60_000, 0.0, 0, 0, 0, 0, 0)
    # a forged frame claiming time_boot_ms = 0 and 20 m away: rejected, counted
    assert not s.on_position(0.02, 0, 20.0, 0, 0, 0, 0, 0)
    assert s.on_position(0.04, 60_040, 0.01, 0, 0, 0, 0, 0)
    assert s.reboots == 0 and s.pos.rejected == 1
    # a real reboot: samples keep coming, forward, on the new timeline
    results = [s.on_position(0.1 + 0.02 * k, 100 + 20 * k, 0.0, 0, 0, 0, 0, 0) for k in range(6)]
    assert results[:4] == [False] * 4 and results[4] and results[5]
    assert s.reboots == 1


def test_rate_meter():
    s = StateEstimator()
    for k in range(100):
        s.on_attitude(k * 0.02, 1000 + 20 * k, 0, 0, 0, 0, 0, 0)
    assert s.att.rate(99 * 0.02) == pytest.approx(50, abs=1)
    assert s.att.rate(10.0) == 0
