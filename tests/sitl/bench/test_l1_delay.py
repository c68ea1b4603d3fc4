"""`rov-bench l1-delay` (issue 22, item 3): the linear L1 + NMPC loop through the link delay.

The one-tick matrix is checked against a step-by-step simulation of the same loop written here
with explicit buffers (a round trip of its bookkeeping), and without a controller against the
plant's and the filter's own poles; then what the sweep finds is asserted as it is, including
where the loop is NOT stable (docs/l1-delay.md).
"""

import json
import math

import numpy as np
import pytest
from scipy.linalg import expm

from sitl.bench.cli import main
from sitl.bench.l1_delay import (AXES, CASES, H, PERIOD, SWEPT, TELEMETRY_MS, VARIANTS, WORKING_MS,
                                 Case, axes_from_vehicle, bandwidth, build_loop, kalman_gain,
                                 lqr_gain, spectral_radius)

LAG = 0.1
DELAYS = list(range(0, 255, 5))


@pytest.fixture(scope="module")
def axes():
    return axes_from_vehicle()[0]


def radius(axis, variant, delay_ms, case=Case(), **kw):
    return spectral_radius(build_loop(axis, variant, delay_ms, case=case, **kw))[0]


def first_unstable(axis, variant, case, delays=DELAYS, **kw):
    return next((d for d in delays if radius(axis, variant, d, case, **kw) >= 1.0), None)


def _disc(A, B, h):
    n = A.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n] = A, B
    e = expm(big * h)
    return e[:n, :n], e[:n, n]


def simulate(axis, variant, delay_ms, case, ticks, x0, omega_co=2.0, delay_phase=0.5):
    """The loop of the module doc, fine step by fine step, with explicit buffers: the plant's
    history per fine step, the commands per tick; the plant's state at each tick."""
    n = round(PERIOD / H)
    Lc = round(delay_ms / 5)
    Lm = Lc + round(TELEMETRY_MS / 5)
    Lb = max(Lc + round(case.timing_error_ms / 5), 0)
    La = Lb + n // 2
    e = case.model_error
    Mt, Dt, M, D, k = axis.M * (1 + e), axis.D * (1 + e), axis.M, axis.D, axis.k
    Adt, Bdt = _disc(np.array([[0, 1, 0], [-k / Mt, -Dt / Mt, 1 / Mt], [0, 0, -1 / LAG]]),
                     np.array([0, 0, 1 / LAG]), H)
    Adn, Bdn = _disc(np.array([[0, 1, 0, 0], [-k / M, -D / M, 1 / M, 1 / M], [0, 0, -1 / LAG, 0],
                               [0, 0, 0, 0]]), np.array([0, 0, 1 / LAG, 0]), H)
    Kkf = kalman_gain(axis, PERIOD)
    Klqr = lqr_gain(axis, PERIOD, 20.0, 20.0 / 50 ** 2) if variant != "open" else np.zeros(2)
    if variant == "l1_bounded":     # min(omega_co, delay_phase / (rtt + period)), rtt = 2 T_b
        omega = min(omega_co, delay_phase / (2 * Lb * H + PERIOD))
    else:
        omega = omega_co if variant.startswith("l1_") else 0.0
    a = math.exp(-omega * PERIOD)
    sent: dict[int, float] = {}
    hist = {0: np.asarray(x0, dtype=float)}
    x = hist[0].copy()
    post, tl, xp_prev = np.zeros(4), 0.0, np.zeros(2)
    out = [x.copy()]
    for step in range(ticks * n):
        if step % n == 0:
            kk = step // n
            y = hist.get(step - Lm, np.zeros(3))[:2]
            prior = post.copy()
            for s in range(step - n - Lm, step - Lm):
                prior = Adn @ prior + Bdn * sent.get((s - Lb) // n, 0.0)
            post = prior + Kkf @ (y - prior[:2])
            pred = post.copy()
            for s in range(step - Lm, step + La):
                pred = Adn @ pred + Bdn * sent.get(min((s - Lb) // n, kk - 1), 0.0)
            if variant == "l1_onesample":
                sigma = M * (pred[1] - xp_prev[1]) / PERIOD - (sent.get(kk - 1, 0.0) - D * xp_prev[1]
                                                               - k * xp_prev[0])
            else:
                sigma = post[3]
            tl = a * tl - (1 - a) * sigma if omega else 0.0
            sent[kk] = float(-Klqr @ pred[:2] + tl)
            xp_prev = pred[:2].copy()
        x = Adt @ x + Bdt * sent.get((step - Lc) // n, 0.0)
        hist[step + 1] = x.copy()
        if (step + 1) % n == 0:
            out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("axis_name,delay_ms,case", [
    ("surge", 0, Case()), ("surge", 35, Case(0.4, 0)), ("surge", 120, Case(-0.4, 0)),
    ("yaw", 60, Case(0.0, -25)), ("roll", 15, Case(0.0, 25)), ("heave", 250, Case(-0.4, 0)),
])
def test_the_tick_matrix_reproduces_a_step_by_step_simulation_of_the_loop(axes, variant, axis_name,
                                                                          delay_ms, case):
    axis = axes[axis_name]
    loop = build_loop(axis, variant, delay_ms, case=case, lag=LAG)
    x0 = np.array([1.0, -0.3, 2.0])
    z = np.zeros(loop.A.shape[0])
    z[loop.slices["x"]] = x0
    ticks = 60
    want = simulate(axis, variant, delay_ms, case, ticks, x0)
    got = [z[loop.slices["x"]].copy()]
    for _ in range(ticks):
        z = loop.A @ z
        got.append(z[loop.slices["x"]].copy())
    scale = max(1.0, float(np.max(np.abs(want))))
    np.testing.assert_allclose(np.array(got), want, rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("axis_name,delay_ms,case", [
    ("surge", 0, Case()), ("surge", 100, Case(0.4, 0)), ("roll", 150, Case(-0.4, 0)),
    ("yaw", 200, Case(0.0, 25)),
])
def test_without_a_controller_the_loop_has_the_plants_own_poles_and_the_filters(axes, axis_name,
                                                                               delay_ms, case):
    """Open loop the tick matrix is block triangular: plant (truth, with its model error) and
    filter (nominal model, Kalman gain), the delay lines add only zeros."""
    axis = axes[axis_name]
    e = case.model_error
    Mt, Dt, M, D, k = axis.M * (1 + e), axis.D * (1 + e), axis.M, axis.D, axis.k
    At = np.array([[0, 1, 0], [-k / Mt, -Dt / Mt, 1 / Mt], [0, 0, -1 / LAG]])
    An = np.array([[0, 1, 0, 0], [-k / M, -D / M, 1 / M, 1 / M], [0, 0, -1 / LAG, 0], [0, 0, 0, 0]])
    Hm = np.zeros((2, 4))
    Hm[0, 0] = Hm[1, 1] = 1.0
    observer = (np.eye(4) - kalman_gain(axis, PERIOD) @ Hm) @ expm(An * PERIOD)
    want = np.concatenate([np.exp(np.linalg.eigvals(At) * PERIOD), np.linalg.eigvals(observer)])
    A = build_loop(axis, "open", delay_ms, case=case, lag=LAG).A
    nz = A.shape[0]
    # det(z I - A) = z^(nz - 7) prod(z - w): the characteristic polynomial at points off the
    # spectrum (the delay lines' zero eigenvalues are Jordan blocks, too ill-conditioned to
    # compare one by one)
    for z in 1.3 * np.exp(1j * np.linspace(0.1, 3.0, 5)):
        ratio = np.linalg.det(z * np.eye(nz) - A) / (z ** (nz - len(want)) * np.prod(z - want))
        assert abs(ratio - 1.0) < 1e-8, (z, ratio)


@pytest.mark.parametrize("axis_name", AXES)
def test_at_zero_delay_and_no_model_error_every_variant_is_stable(axes, axis_name):
    for variant in SWEPT:
        assert radius(axes[axis_name], variant, 0) < 1.0, variant


@pytest.mark.parametrize("axis_name", ["surge", "heave", "yaw"])
def test_with_the_right_model_and_timing_the_delay_does_not_move_the_nmpc_loops_poles(axes, axis_name):
    """The filter's prediction is then exact: the delay is compensated whole (separation)."""
    r = [radius(axes[axis_name], "nmpc", d) for d in DELAYS]
    assert max(r) - min(r) < 1e-9 and max(r) < 1.0


@pytest.mark.parametrize("e", [-0.4, 0.4])
def test_with_a_model_error_the_nmpc_alone_grows_less_stable_with_the_delay(axes, e):
    r = [radius(axes["surge"], "nmpc", d, Case(e, 0)) for d in DELAYS]
    assert all(b >= a - 1e-5 for a, b in zip(r, r[1:]))    # a slow real pole drifts by 1e-6
    assert r[-1] > r[0] + 0.015


def test_the_delay_bound_is_the_companions_min_of_omega_co_and_delay_phase_over_the_delay():
    assert bandwidth(2.0, 0.0, 0.05, 0.5) == 2.0                       # 0.5 / 0.05 > 2
    assert bandwidth(2.0, 0.1, 0.05, 0.5) == pytest.approx(0.5 / 0.25)
    assert bandwidth(2.0, 0.2, 0.05, 0.5) == pytest.approx(0.5 / 0.45)


@pytest.mark.parametrize("axis_name", ["surge", "sway", "heave"])
@pytest.mark.parametrize("case", [Case(), Case(0.4, 0), Case(-0.35, 0), Case(0.0, -25), Case(0.0, 25)])
def test_the_delay_bounded_l1_is_stable_over_the_working_range_on_the_linear_axes(axes, axis_name, case):
    """0-200 ms each way (link.max_rtt 0.4 s) for a truth up to 35 % lighter or 40 % heavier than
    the model, or the commands' timing 25 ms off."""
    assert first_unstable(axes[axis_name], "l1_bounded", case, range(0, WORKING_MS + 1, 5)) is None


@pytest.mark.parametrize("axis_name", ["surge", "sway", "heave"])
def test_a_truth_40_percent_lighter_orders_the_laws_by_their_delay_margin(axes, axis_name):
    """e = -0.4 (the model's mass 67 % too high: past the small-gain bound of 50 %): the
    one-sample law on the look-ahead state loses stability first, the fixed bandwidth next, the
    delay-bounded L1 later and the NMPC alone last or never within the sweep (None: stable to
    250 ms, counted as beyond it)."""
    case = Case(-0.4, 0)
    f = {v: first_unstable(axes[axis_name], v, case) for v in SWEPT}
    late = {v: math.inf if ms is None else ms for v, ms in f.items()}
    assert f["l1_onesample"] is not None and f["l1_fixed"] is not None, f
    assert late["l1_onesample"] < late["l1_fixed"] < late["l1_bounded"] <= late["nmpc"], f


def test_surge_at_a_truth_40_percent_lighter_is_where_the_bound_costs_margin(axes):
    """Not hidden: in surge with a truth 40 % lighter the delay-bounded L1 loses stability
    inside the working range (0-200 ms each way), while the NMPC alone holds a little past it;
    a smaller delay_phase gives the NMPC's margin back (at the cost of a slower L1)."""
    case = Case(-0.4, 0)
    n = first_unstable(axes["surge"], "nmpc", case)
    b = first_unstable(axes["surge"], "l1_bounded", case)
    small = first_unstable(axes["surge"], "l1_bounded", case, delay_phase=0.05)
    assert b is not None and n is not None and b <= WORKING_MS < n, (b, n)
    assert b < small == n


@pytest.mark.parametrize("axis_name", ["yaw", "roll"])
def test_the_angular_axes_limit_is_the_nmpcs_and_not_the_l1s(axes, axis_name):
    """On the light axes (0.28 kg m^2) the LQR of the NMPC's weights is fast enough for the
    unmodelled 0.1 s thruster lag to matter: a 40 % lighter truth is unstable at zero delay and
    a 25 ms timing error within 30 ms, with or without the L1 (within one 5 ms step)."""
    axis = axes[axis_name]
    assert radius(axis, "nmpc", 0, Case(-0.4, 0)) >= 1.0
    for case in (Case(0.0, -25), Case(0.0, 25), Case(0.4, 0)):
        n = first_unstable(axis, "nmpc", case)
        b = first_unstable(axis, "l1_bounded", case)
        assert n is not None and b is not None and abs(n - b) <= 5, (case, n, b)
        if case.timing_error_ms:
            assert n <= 30


def test_the_bench_writes_its_json_and_prints_where_each_loop_loses_stability(tmp_path, capsys):
    out = tmp_path / "l1.json"
    assert main(["l1-delay", "--max-delay", "20", "--step", "10", "--axes", "surge", "yaw",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "first one-way delay" in text and f"wrote {out}" in text
    report = json.loads(out.read_text())
    rows = report["rows"]
    assert len(rows) == 2 * len(SWEPT) * len(CASES) * 3
    assert {r["delay_ms"] for r in rows} == {0, 10, 20}
    assert all(r["spectral_radius"] > 0 for r in rows)
    assert {(s["axis"], s["variant"], s["case"]) for s in report["first_unstable"]} == {
        (a, v, c.label) for a in ("surge", "yaw") for v in SWEPT for c in CASES}
    assert report["delay_phase"] == 0.5 and report["h_s"] == H


@pytest.mark.parametrize("argv,words", [
    (["--step", "7"], "multiple of 5"),
    (["--step", "0"], "--step"),
    (["--max-delay", "-5"], "--max-delay"),
    (["--axes", "swirl"], "--axes"),
    (["--delay-phase", "3"], "--delay-phase"),
    (["--preset", "nope"], "--preset"),
])
def test_bad_arguments_give_one_line_and_exit_status_2(argv, words, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["l1-delay", *argv, "--json", str(tmp_path / "x.json")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err
    assert not (tmp_path / "x.json").exists()
