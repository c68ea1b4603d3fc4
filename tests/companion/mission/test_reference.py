"""Reference trajectories (eqs. 33-34) and disturbances (eqs. 39-41)."""

import numpy as np
import pytest

from companion.mission.reference import load_trajectory
from sitl.world.disturbances import Disturbance, load_condition


def test_sine_matches_eq33():
    tr = load_trajectory("sine")
    t = np.linspace(0, 100, 1001)
    p, v, a = tr.sample(t)
    assert np.allclose(p[:, 0], 0.5 * t) and np.allclose(p[:, 1], 0.5 * t)
    assert np.allclose(p[:, 2], 10 * np.sin(0.1 * t))
    assert np.allclose(tr.eta0, [1, 1, 1, 0, 0, 0])


def test_helix_matches_eq34():
    tr = load_trajectory("helix")
    t = np.linspace(0, 100, 1001)
    p = tr.position(t)
    assert np.allclose(p[:, 0], t)
    assert np.allclose(p[:, 1], 10 * np.sin(0.1 * t))
    assert np.allclose(p[:, 2], 10 * np.cos(0.1 * t))
    assert np.allclose(tr.eta0, [1, 1, 9, 0, 0, 0])


@pytest.mark.parametrize("name", ["sine", "helix"])
def test_analytic_derivatives(name):
    tr = load_trajectory(name)
    t = np.linspace(0, 60, 301)
    h = 1e-5
    p, v, a = tr.sample(t)
    assert np.allclose((tr.position(t + h) - tr.position(t - h)) / (2 * h), v, atol=1e-6)
    v2 = tr.sample(t + h)[1]
    v1 = tr.sample(t - h)[1]
    assert np.allclose((v2 - v1) / (2 * h), a, atol=1e-6)
    x, nu_dot = tr.state(t)
    assert x.shape == (301, 12) and np.allclose(x[:, 6:9], v) and np.allclose(nu_dot[:, :3], a)


def test_placed_starts_at_origin():
    tr = load_trajectory("helix").placed(np.array([3.0, -2.0, 5.0]))
    assert np.allclose(tr.position(0.0), [3, -2, 5])
    assert np.allclose(tr.position(10.0) - tr.position(0.0),
                       load_trajectory("helix").position(10.0) - load_trajectory("helix").position(0.0))


def test_disturbances():
    cur = Disturbance(load_condition("current"))
    assert np.allclose(cur(12.3), [0.3, 0.1, 0.1])
    rnd1 = Disturbance(load_condition("random"), seed=7)
    rnd2 = Disturbance(load_condition("random"), seed=7)
    draws = np.array([rnd1(0.0) for _ in range(2000)])
    assert np.allclose(draws[:5], [rnd2(0.0) for _ in range(5)])
    assert np.all(draws >= 0) and np.all(draws <= [0.1, 0.3, 0.4])
    assert np.allclose(draws.mean(axis=0), [0.05, 0.15, 0.2], atol=0.01)
    waves = Disturbance(load_condition("waves"))
    t = 0.37
    assert np.allclose(waves(t), [0.2 * np.sin(5 * t) + 0.1 * np.sin(10 * t),
                                  0.2 * np.sin(5 * t), 0.1 * np.sin(5 * t)])
    assert load_condition("model").controller_model_scale == 0.8
    assert np.allclose(Disturbance(load_condition("model"))(1.0), 0)


def test_waypoints_and_hold_after():
    from companion.config import Section
    from companion.mission.reference import HoldAfter, parse_waypoints

    sec = Section({"waypoints": [{"p": [0, 0, 0]}, {"p": [3, 4, 0], "speed": 0.5},
                                 {"p": [3, 4, 2], "speed": 1.0}]}, "mission.yaml", "mission")
    wp = parse_waypoints(sec)
    assert wp.duration == pytest.approx(10 + 2)
    p, v, _ = wp.sample(np.array([0.0, 5.0, 11.0, 20.0]))
    assert np.allclose(p[1], [1.5, 2.0, 0]) and np.allclose(v[1], [0.3, 0.4, 0])
    assert np.allclose(p[2], [3, 4, 1]) and np.allclose(v[2], [0, 0, 1])
    assert np.allclose(p[3], [3, 4, 2]) and np.allclose(v[3], 0)
    held = HoldAfter(load_trajectory("sine"), 10.0)
    p, v, a = held.sample(np.array([5.0, 15.0]))
    assert np.allclose(p[1], load_trajectory("sine").position(10.0)) and np.allclose(v[1], 0)
    bad = Section({"waypoints": [{"p": [0, 0, 0]}, {"p": [1, 0, 0], "speed": 9}]}, "m.yaml", "mission")
    from companion.config import ConfigError

    with pytest.raises(ConfigError, match=r"m.yaml: mission.waypoints\[1\].speed"):
        parse_waypoints(bad)


@pytest.mark.parametrize("name", ["sine", "helix", "hold"])
def test_one_vector_call_gives_the_scalar_calls_states(name):
    """The service asks for the reference at the look-ahead and now in one call (flight.step)."""
    ref = load_trajectory(name).placed(np.array([1.0, -2.0, 12.0]), 0.7)
    for t in (0.0, 3.3, 17.2, 99.0):
        X = ref.state(np.array([t + 0.15, t]))[0]
        assert np.allclose(X[0], ref.state(t + 0.15)[0]) and np.allclose(X[1], ref.state(t)[0])
