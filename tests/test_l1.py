"""L1 augmentation, eqs. (22)-(31): estimate, compensation, anti-windup."""

import numpy as np
import pytest

from companion.control import load_controller_config
from companion.l1 import L1Adaptive, L1Config
from companion.model import load_vehicle, rk4
from companion.reference import load_trajectory
from sitl.closed_loop import simulate
from sitl.disturbances import load_condition

FORCE = np.array([8.0, -6.0, 10.0, 0.0, 0.0, 0.0])  # a constant body-frame disturbance, N


@pytest.fixture(scope="module")
def hold_runs():
    """Station keeping under FORCE with the paper preset, NMPC alone and L1+NMPC (6 s each)."""
    cfg = load_controller_config(preset="paper")
    veh, tr = load_vehicle(), load_trajectory("hold")
    none = load_condition("none")
    return cfg, {l1: simulate(veh, cfg, tr, none, use_l1=l1, duration=6.0, body_wrench=FORCE)
                 for l1 in (False, True)}


def test_sigma_hat_converges_to_constant_force(hold_runs):
    cfg, runs = hold_runs
    r = runs[True]
    k = int(round(2.0 / cfg.control_dt))  # 2 s of simulated time
    for i in range(3):
        assert r.sigma_hat[k - 1, i] == pytest.approx(FORCE[i], rel=0.05)
    assert np.all(np.abs(r.sigma_hat[k - 1, 3:]) < 0.05 * np.linalg.norm(FORCE))
    # it stays there (steady estimate, not a passing value)
    assert np.allclose(r.sigma_hat[-1, :3], FORCE[:3], rtol=0.05)
    # and tau_L1 cancels it: tau_L1 -> -sigma_hat
    assert np.allclose(r.tau_l1[-1, :3], -FORCE[:3], rtol=0.05)


def test_l1_cuts_steady_error_under_constant_force(hold_runs):
    cfg, runs = hold_runs
    k = int(round(2.0 / cfg.control_dt))
    e_nmpc = runs[False].error[-k:].mean()   # last 2 s
    e_l1 = runs[True].error[-k:].mean()
    assert e_nmpc > 0.05                     # the disturbance really displaces NMPC alone
    assert e_l1 * 5 <= e_nmpc


def test_bias_of_piecewise_constant_law_is_exp_AsTs():
    """sigma_hat settles at exp(A_s Ts) sigma (module doc): the reason for the fast tick."""
    veh = load_vehicle()
    dt = 0.01
    l1 = L1Adaptive(veh, L1Config(), dt, (50.0,) * 6)
    F = rk4(veh, dt)
    x = np.zeros(12)
    d = np.array([5.0, 0, 0, 0, 0, 0.5])
    l1.reset(x)
    for _ in range(400):
        _, sig = l1.update(x)
        tau = np.zeros(6)           # open loop: no compensation applied
        l1.propagate(x, tau)
        x = np.array(F(x, tau + d, np.zeros(3))).ravel()
    # with V nearly constant (terminal velocity) the estimate is exp(A_s dt) d
    assert sig[0] == pytest.approx(np.exp(-5 * dt) * d[0], rel=0.01)
    assert sig[5] == pytest.approx(np.exp(-10 * dt) * d[5], rel=0.02)


def test_no_windup_when_saturated():
    """A disturbance beyond the actuator limit: sigma_hat still tracks it, and recovers at once."""
    veh = load_vehicle()
    dt, tmax = 0.005, np.full(6, 50.0)
    l1 = L1Adaptive(veh, L1Config(), dt, tmax)
    F = rk4(veh, dt)
    x = np.zeros(12)
    l1.reset(x)
    big = np.array([70.0, 0, 0, 0, 0, 0])
    hist = []
    for k in range(int(6.0 / dt)):
        t = k * dt
        d = big if t < 3.0 else np.zeros(6)
        tau_l1, sig = l1.update(x)
        tau = np.clip(tau_l1, -tmax, tmax)   # tau_b = 0: the L1 alone
        l1.propagate(x, tau)
        x = np.array(F(x, tau + d, np.zeros(3))).ravel()
        hist.append((t, sig[0], tau[0], tau_l1[0]))
    h = np.array(hist)
    at3 = h[h[:, 0] < 3.0][-1]
    assert at3[2] == pytest.approx(-50.0)                # saturated
    assert at3[1] == pytest.approx(70.0, rel=0.05)       # the estimate is the disturbance
    assert np.all(np.abs(h[:, 3]) <= 50.0 + 1e-9)        # filter state kept in the box
    after = h[h[:, 0] >= 4.5]
    assert np.all(np.abs(after[:, 1]) < 3.5)             # estimate back to ~0 after removal
    assert np.all(np.abs(after[:, 3]) < 5.0)             # and the compensation too
