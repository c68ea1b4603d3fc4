"""Thrust bounds and PWM at the battery's voltage (T200 data, config/thrusters)."""

import dataclasses

import numpy as np
import pytest

from companion.thrust.allocation import Allocator, pwm_to_wrench
from companion.thrust.thrusters import KGF, T200Curve, load_thrusters


@pytest.fixture(scope="module")
def thr():
    return load_thrusters()


def at(thr, volts):
    return Allocator(dataclasses.replace(thr, voltage=volts), compiled=False)


def test_a_drained_pack_bounds_the_allocator_below_a_full_one(thr):
    a13, a16 = at(thr, 13.0), at(thr, 16.0)
    assert np.all(a13.upper[a13.upper > 0] < a16.upper[a16.upper > 0])
    assert np.all(a13.lower[a13.lower < 0] > a16.lower[a16.lower < 0])
    # per the data: 13 V is half way between the published 12 V and 14 V at 1900 us
    assert a13.curve.max_forward == pytest.approx(0.5 * (T200Curve.load(12.0).max_forward
                                                         + T200Curve.load(14.0).max_forward))
    assert a16.curve.max_forward == pytest.approx(5.245 * KGF)
    assert np.all(a13.wrench_limits() < a16.wrench_limits())


def test_the_same_thrust_needs_a_longer_pulse_on_a_drained_pack(thr):
    f = np.full(thr.n, 10.0)
    p13, p16 = at(thr, 13.0).pwm(f), at(thr, 16.0).pwm(f)
    fwd = np.asarray(thr.motor_directions) > 0
    assert np.all(np.abs(p13 - 1500) > np.abs(p16 - 1500))
    assert np.all(p13[fwd] > p16[fwd])
    # and each allocator's PWM delivers its wrench at its own voltage
    a13 = at(thr, 13.0)
    tau = np.array([20.0, 0, 10.0, 0, 0, 1.0])
    pwm, delivered = a13.wrench_to_pwm(tau)
    assert np.allclose(delivered, a13.delivered(pwm))
    assert np.allclose(delivered, pwm_to_wrench(pwm, a13.cfg))
    assert not np.allclose(delivered, pwm_to_wrench(pwm, thr), atol=0.5)


def test_the_t200_current_is_the_published_one_and_zero_at_neutral():
    c16 = T200Curve.load(16.0)
    assert c16.has_current
    assert c16.current(1900) == pytest.approx(23.83) and c16.current(1100) == pytest.approx(24.3)
    assert c16.current(1500) == 0.0
    assert T200Curve.load(13.0).current(1900) < c16.current(1900)
    bare = T200Curve([1100, 1500, 1900], [-1.0, 0.0, 1.0])
    assert not bare.has_current
    with pytest.raises(ValueError, match="no current data"):
        bare.current(1700)
