"""Allocation matrix, bounded inverse allocation, PWM and the forward map."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from companion.thrust.allocation import Allocator, BoundedLeastSquares, pwm_to_wrench
from companion.thrust.thrusters import allocation_matrix
from companion.thrust.thrusters import T200Curve, load_thrusters

# ArduSub AP_Motors6DOF.cpp, SUB_FRAME_VECTORED_6DOF (docs/ardusub.md section 1):
# motor: roll, pitch, yaw, throttle, forward, lateral
ARDUSUB_TABLE = np.array([
    [0, 0, 1, 0, -1, 1],
    [0, 0, -1, 0, -1, -1],
    [0, 0, -1, 0, 1, 1],
    [0, 0, 1, 0, 1, -1],
    [1, -1, 0, -1, 0, 0],
    [-1, -1, 0, -1, 0, 0],
    [1, 1, 0, -1, 0, 0],
    [-1, 1, 0, -1, 0, 0],
])
RNG = np.random.default_rng(4)


@pytest.fixture(scope="module")
def cfg():
    return load_thrusters()


@pytest.fixture(scope="module")
def alloc(cfg):
    return Allocator(cfg)


def cost(B, f, w):
    return float(np.sum((B @ f - w) ** 2))


def reference_lsq(a, w):
    """scipy's bounded least squares on the same problem (working thrusters only)."""
    act = np.asarray(a.cfg.active)
    res = lsq_linear(a.B[:, act], w, bounds=(a.lower[act], a.upper[act]), method="bvls", tol=1e-13)
    f = np.zeros(a.n)
    f[act] = res.x
    return f


def assert_in_bounds(a, f):
    assert np.all(np.isfinite(f))
    assert np.all(f >= a.lower) and np.all(f <= a.upper)
    assert np.all(f[~np.asarray(a.cfg.active)] == 0.0)


# -- B ----------------------------------------------------------------------------------------------
def test_sign_of_B_is_ardusub_motor_table(cfg):
    B = allocation_matrix(cfg)
    assert B.shape == (6, 8)
    # forward = X, lateral = Y, throttle = -Z, roll = K, pitch = M, yaw = N
    as_table = np.stack([B[3], B[4], B[5], -B[2], B[0], B[1]], axis=1)
    sign = np.where(np.abs(as_table) < 1e-12, 0, np.sign(as_table))
    assert np.array_equal(sign, ARDUSUB_TABLE)


def test_B_is_direction_and_moment(cfg):
    B = allocation_matrix(cfg)
    assert np.allclose(np.linalg.norm(B[:3], axis=0), 1.0)
    # motor 5 at (0.118, 0.215, -0.064) pushing +z: K = y = 0.215, M = -x = -0.118, N = 0
    assert np.allclose(B[3:, 4], [0.215, -0.118, 0.0])
    # motor 1 at (0.14, 0.092, 0) pushing (-1, 1, 0)/sqrt2: N = x dy - y dx = (0.14 + 0.092)/sqrt2
    assert B[5, 0] == pytest.approx((0.14 + 0.092) / np.sqrt(2))
    assert np.linalg.matrix_rank(B) == 6


# -- inverse allocation -----------------------------------------------------------------------------
def test_zero_wrench_gives_neutral(alloc):
    pwm, delivered = alloc.wrench_to_pwm(np.zeros(6))
    assert np.array_equal(pwm, [1500] * 8) and np.array_equal(delivered, np.zeros(6))


def feasible_wrenches(a, count):
    """Wrenches B f of random in-bounds thrusts: feasible by construction, many at the edge."""
    f = RNG.uniform(a.lower, a.upper, size=(count, a.n))
    f[: count // 3] = np.clip(1.3 * f[: count // 3], a.lower, a.upper)   # push some to the bounds
    return f @ a.B.T


def test_feasible_wrenches_are_exact(alloc):
    bounded = 0
    for w in feasible_wrenches(alloc, 400):
        f = alloc.thrusts(w)
        bounded += alloc.last_bounded
        assert_in_bounds(alloc, f)
        assert np.allclose(alloc.B @ f, w, rtol=0, atol=1e-6)
    assert bounded > 50   # the pseudo-inverse alone was not enough for many of them


def test_feasible_beyond_pseudo_inverse_uses_asymmetry(alloc):
    F, R = alloc.curve.max_forward, alloc.curve.max_reverse
    surge = np.sqrt(2) * (F + R)          # 4 horizontals at 45 deg: two forward, two reverse
    assert alloc.wrench_limits()[0] == pytest.approx(surge, rel=1e-9)
    w = np.array([0.999 * surge, 0, 0, 0, 0, 0])
    f = alloc.thrusts(w)
    assert np.allclose(alloc.B @ f, w, atol=1e-6)
    assert np.sqrt(2) * 2 * R < w[0]       # beyond what equal thrusts (min-norm) could give


def test_infeasible_wrenches_match_scipy(alloc):
    for _ in range(300):
        w = RNG.uniform(-2.0, 2.0, 6) * alloc.wrench_limits()
        f = alloc.thrusts(w)
        assert_in_bounds(alloc, f)
        ref = reference_lsq(alloc, w)
        assert np.allclose(alloc.B @ f, alloc.B @ ref, rtol=0, atol=1e-6)
        assert cost(alloc.B, f, w) <= cost(alloc.B, ref, w) + 1e-9


def test_never_nan_and_rejects_bad_input(alloc):
    f = alloc.thrusts([1e9, -1e9, 1e9, 1e9, -1e9, 1e9])
    assert_in_bounds(alloc, f)
    for bad in ([np.nan] + [0] * 5, [np.inf] + [0] * 5, [1, 2, 3]):
        with pytest.raises(ValueError):
            alloc.thrusts(bad)


def test_wrench_limits_are_achievable_and_tight(alloc):
    lo6, hi6 = alloc.wrench_bounds()
    F, R = alloc.curve.max_forward, alloc.curve.max_reverse
    assert hi6[2] == pytest.approx(4 * F) and lo6[2] == pytest.approx(-4 * R)   # heave
    assert alloc.wrench_limits()[2] == pytest.approx(4 * R)
    for j in range(6):
        for edge in (lo6[j], hi6[j]):
            w = np.zeros(6)
            w[j] = edge
            assert np.allclose(alloc.B @ alloc.thrusts(w), w, atol=1e-6)
            w[j] = 1.01 * edge
            assert not np.allclose(alloc.B @ alloc.thrusts(w), w, atol=1e-3)


@pytest.mark.parametrize("motor", range(1, 9))
def test_one_failed_thruster_still_surges_heaves_and_yaws(cfg, motor):
    a = Allocator(cfg.with_failed([motor]))
    for w in ([25, 0, 0, 0, 0, 0], [-25, 0, 0, 0, 0, 0], [0, 0, 40, 0, 0, 0], [0, 0, -40, 0, 0, 0],
              [0, 0, 0, 0, 0, 4], [0, 0, 0, 0, 0, -4]):
        f = a.thrusts(w)
        assert f[motor - 1] == 0.0
        assert_in_bounds(a, f)
        assert np.allclose(a.B @ f, w, rtol=0, atol=1e-6), (motor, w)
        assert a.pwm(f)[motor - 1] == 1500
    for w in feasible_wrenches(a, 50):   # bounds of the failed one are [0, 0]: still feasible
        assert np.allclose(a.B @ a.thrusts(w), w, atol=1e-6)
    for _ in range(50):
        w = RNG.uniform(-2, 2, 6) * a.wrench_limits()
        f = a.thrusts(w)
        assert_in_bounds(a, f)
        assert np.allclose(a.B @ f, a.B @ reference_lsq(a, w), atol=1e-6)


def test_bounded_least_squares_without_subset_table():
    A = RNG.normal(size=(6, 13))              # 13 columns: pseudo-inverses computed on demand
    lo, hi = -np.ones(13), 2 * np.ones(13)
    solver = BoundedLeastSquares(A, lo, hi)
    for _ in range(20):
        b = RNG.normal(size=6) * 20
        x = solver.solve(b)
        ref = lsq_linear(A, b, bounds=(lo, hi), method="bvls", tol=1e-13).x
        assert np.all(x >= lo) and np.all(x <= hi)
        assert np.allclose(A @ x, A @ ref, atol=1e-6)


# -- thrusts <-> PWM --------------------------------------------------------------------------------
def test_pwm_forward_map_and_neutral(cfg, alloc):
    assert np.array_equal(pwm_to_wrench([1500] * 8, cfg), np.zeros(6))
    pwm = np.array([1600, 1400, 1700, 1350, 1550, 1450, 1900, 1100])
    f = alloc.curve.thrust(pwm)
    assert np.allclose(pwm_to_wrench(pwm, cfg), alloc.B @ f)
    true_dirs = [1, 1, -1, 1, 1, 1, 1, -1]
    assert np.allclose(pwm_to_wrench(pwm, cfg, true_dirs), alloc.B @ (np.array(true_dirs) * f))
    assert np.allclose(pwm_to_wrench(pwm, cfg.with_failed([7])), alloc.B @ np.where(
        np.arange(8) == 6, 0.0, f))
    no_pulse = pwm.copy()
    no_pulse[0] = 0                       # no signal: the ESC stops
    assert np.allclose(pwm_to_wrench(no_pulse, cfg), alloc.B @ np.where(np.arange(8) == 0, 0.0, f))
    assert np.array_equal(alloc.delivered(pwm), pwm_to_wrench(pwm, cfg))


def quantisation_tolerance(a):
    """Largest wrench error from rounding every motor's pulse by half a microsecond."""
    knots_p, knots_t = a.curve.knots()
    max_slope = np.max(np.diff(knots_t) / np.diff(knots_p))      # N per us
    return np.abs(a.B) @ np.full(a.n, 0.5 * max_slope) + 1e-9


def test_delivered_wrench_is_within_pwm_quantisation(alloc):
    tol = quantisation_tolerance(alloc)
    for w in feasible_wrenches(alloc, 200):
        pwm, delivered = alloc.wrench_to_pwm(w)
        assert pwm.dtype.kind == "i" and np.all((pwm >= 1100) & (pwm <= 1900))
        assert np.all(np.abs(delivered - w) <= tol)
        assert np.array_equal(delivered, pwm_to_wrench(pwm, alloc.cfg))


def moderate_wrenches(a, count):
    return RNG.uniform(-0.25, 0.25, size=(count, 6)) * a.wrench_limits()


@pytest.mark.parametrize("motor", range(1, 9))
def test_mot_direction_flips_that_pwm_about_1500_and_nothing_else(cfg, alloc, motor):
    dirs = [1] * 8
    dirs[motor - 1] = -1
    flipped = Allocator(cfg.with_directions(dirs))
    k = motor - 1
    for w in moderate_wrenches(alloc, 40):
        f = alloc.thrusts(w)
        assert np.array_equal(flipped.thrusts(w), f)       # same thrusts asked of the motors
        p, q = alloc.pwm(f), flipped.pwm(f)
        others = np.arange(8) != k
        assert np.array_equal(p[others], q[others])
        assert q[k] == np.rint(alloc.curve.pwm(-f[k]))
        if p[k] != 1500:
            assert np.sign(q[k] - 1500) == -np.sign(p[k] - 1500)
        # the vehicle whose motor really is reversed gets the wrench asked for (to PWM rounding)
        assert np.all(np.abs(pwm_to_wrench(q, cfg, dirs) - w) <= quantisation_tolerance(alloc))


def test_mot_direction_is_an_exact_mirror_on_a_symmetric_curve(cfg):
    pwm = np.arange(1100, 1901)
    sym = T200Curve(pwm, np.sign(pwm - 1500) * np.maximum(np.abs(pwm - 1500) - 20, 0) * 0.1)
    base = Allocator(cfg, curve=sym)
    for motor in range(1, 9):
        dirs = [1] * 8
        dirs[motor - 1] = -1
        flipped = Allocator(cfg.with_directions(dirs), curve=sym)
        for w in moderate_wrenches(base, 10):
            p, q = base.pwm(base.thrusts(w)), flipped.pwm(flipped.thrusts(w))
            expect = p.copy()
            expect[motor - 1] = 3000 - p[motor - 1]
            assert np.array_equal(q, expect)


# -- properties -------------------------------------------------------------------------------------
finite = st.floats(-400, 400, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(w=st.lists(finite, min_size=6, max_size=6))
def test_property_never_worse_than_clipping(alloc, w):
    w = np.array(w)
    f = alloc.thrusts(w)
    assert_in_bounds(alloc, f)
    clipped = np.clip(np.linalg.pinv(alloc.B) @ w, alloc.lower, alloc.upper)
    assert cost(alloc.B, f, w) <= cost(alloc.B, clipped, w) + 1e-9
    assert cost(alloc.B, f, w) <= cost(alloc.B, np.zeros(8), w) + 1e-9


@pytest.mark.integration
@settings(max_examples=150, deadline=None)
@given(u=st.lists(st.floats(0.0, 1.0), min_size=8, max_size=8),
       failed=st.sampled_from([(), (1,), (4,), (6,), (2, 7)]))
def test_property_feasible_is_exact(cfg, u, failed):
    a = Allocator(cfg.with_failed(failed))
    f0 = a.lower + np.array(u) * (a.upper - a.lower)
    w = a.B @ f0
    f = a.thrusts(w)
    assert_in_bounds(a, f)
    assert np.allclose(a.B @ f, w, rtol=0, atol=1e-6)


def test_warm_start_does_not_change_results(cfg):
    warm, cold, walk = Allocator(cfg), Allocator(cfg, warm_start=False), []
    w = np.zeros(6)
    limits = warm.wrench_limits()
    for _ in range(300):                       # a slowly varying, mostly saturated command
        w = np.clip(w + RNG.normal(0, 0.05, 6) * limits, -1.5 * limits, 1.5 * limits)
        walk.append(w.copy())
    for w in walk:
        f_warm = warm.thrusts(w)
        f_cold = cold.thrusts(w)
        assert np.allclose(f_warm, f_cold, rtol=0, atol=1e-6)


def test_scale_within_is_the_largest_step_that_stays_inside_the_bounds():
    """scale_within (what the engage check's probe and the L1's share on top of the plan both
    use): the whole step when it fits, else the step that brings the binding thruster to its
    bound, 0 for a thruster already at one, and entries near zero never bind."""
    from companion.thrust.allocation import scale_within

    lo, hi = np.full(3, -10.0), np.full(3, 20.0)
    f = np.array([0.0, 15.0, -8.0])
    assert scale_within(f, np.array([1.0, 1.0, -1.0]), lo, hi) == 1.0
    assert scale_within(f, np.array([0.0, 10.0, 0.0]), lo, hi) == 0.5       # 15 + 5 = 20
    assert scale_within(f, np.array([0.0, 0.0, -4.0]), lo, hi) == 0.5       # -8 - 2 = -10
    assert scale_within(np.array([0.0, 20.0, 0.0]), np.array([1.0, 1.0, 1.0]), lo, hi) == 0.0
    assert scale_within(f, np.array([1e-13, 0.0, 0.0]), lo, np.array([0.0, 20.0, 20.0])) == 1.0
