"""Tests of piezo_hil.hysteresis: PI model, analytic inverse, identification, metric."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.errors import ModelError
from piezo_hil.numerics.pi_identify import pi_thresholds
from piezo_hil.numerics.hysteresis import (
    PIModel,
    fit_pi,
    hysteresis_percent,
    identify_pi,
    play_operators,
)

FS_HZ = 5_000.0  # sweep sample rate of these tests
A_V = 40.0  # the paper's identification amplitude


def sine_sweep(periods: float = 2.0, amplitude: float = A_V, offset: float = 0.0, f_hz: float = 1.0):
    t = np.arange(0.0, periods / f_hz, 1.0 / FS_HZ)
    return t, offset + amplitude * np.sin(2 * np.pi * f_hz * t)


def paper_like_model(n: int = 15, seed: int = 3) -> PIModel:
    """15 operators on the identification grid, one negative weight, ~16 % hysteresis."""
    rng = np.random.default_rng(seed)
    h = np.concatenate(([0.25], rng.uniform(0.0, 0.04, n - 1)))
    h[5] = -0.01
    return PIModel(pi_thresholds(A_V, n), h)


def reachable_state(model: PIModel, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    history = rng.uniform(-A_V, A_V, 30)
    return model.final_state(history)


def bouc_wen(u: np.ndarray, d=0.4, alpha=0.35, beta=0.02, gamma=0.005) -> np.ndarray:
    """Rate-independent Bouc-Wen loop (um), integrated on the drive increments, from rest."""
    w = 0.0
    prev = 0.0
    y = np.empty(u.shape[0])
    for k, uk in enumerate(u):
        du = uk - prev
        w += alpha * d * du - beta * abs(du) * w - gamma * du * abs(w)
        prev = uk
        y[k] = d * uk - w
    return y


# -- model -------------------------------------------------------------------------------


def test_single_play_operator_by_hand():
    # r = 1: z follows u only once u leaves the band [z - 1, z + 1]
    u = [0.0, 2.0, 1.5, 0.5, -1.0, 3.0]
    z = play_operators(u, [1.0])[:, 0]
    assert z.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0, 2.0]


def test_linear_part_and_output():
    m = PIModel([0.0, 10.0], [0.3, 0.1])
    y = m.run([20.0, 0.0, -20.0])
    # z_1: 10, 10, -10 ; y = 0.3 u + 0.1 z_1
    np.testing.assert_allclose(y, [0.3 * 20 + 1.0, 0.0 + 1.0, -6.0 - 1.0], rtol=1e-15)
    z = m.final_state([20.0, 0.0])
    np.testing.assert_array_equal(z, [0.0, 10.0])
    assert m.output(z) == pytest.approx(1.0)


def test_run_continues_from_state():
    m = paper_like_model()
    _, u = sine_sweep(1.3)
    k = 2_345
    z_mid = m.final_state(u[:k])
    keep = z_mid.copy()
    np.testing.assert_allclose(
        np.concatenate((m.run(u[:k]), m.run(u[k:], z_mid))), m.run(u), rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(m.final_state(u[k:], z_mid), m.final_state(u))
    np.testing.assert_array_equal(z_mid, keep)  # the caller's state is not modified


def test_arrays_are_readonly_copies():
    r = np.array([0.0, 1.0, 2.0])
    h = np.array([1.0, 0.5, 0.2])
    m = PIModel(r, h)
    r[1] = 5.0
    assert m.thresholds[1] == 1.0
    assert m.thresholds.dtype == np.float64
    with pytest.raises(ValueError):
        m.weights[0] = 3.0
    assert m == PIModel([0, 1, 2], [1, 0.5, 0.2])
    assert hash(m) == hash(PIModel([0, 1, 2], [1, 0.5, 0.2]))
    assert m.n_operators == 3
    np.testing.assert_allclose(m.partial_sums, [1.0, 1.5, 1.7])
    assert m.slope == pytest.approx(1.7)


@pytest.mark.parametrize(
    ("r", "h", "match"),
    [
        ([], [], r"thresholds: need at least 1"),
        ([0.0, 1.0], [1.0], r"weights: expected length 2, got length 1"),
        ([0.5, 1.0], [1.0, 1.0], r"thresholds\[0\]: must be 0.*got 0.5"),
        ([0.0, 2.0, 2.0], [1.0, 1.0, 1.0], r"thresholds\[2\]: must be strictly increasing, got 2.0"),
        ([0.0, 2.0, 1.0], [1.0, 1.0, 1.0], r"thresholds\[2\]: .*1.0 <= thresholds\[1\] = 2.0"),
        ([0.0, np.nan], [1.0, 1.0], r"thresholds\[1\]: must be finite, got nan"),
        ([0.0, 1.0], [1.0, np.inf], r"weights\[1\]: must be finite, got inf"),
        ([[0.0, 1.0]], [[1.0, 1.0]], r"thresholds: expected a 1-D array, got shape \(1, 2\)"),
    ],
)
def test_model_validation(r, h, match):
    with pytest.raises(ModelError, match=match):
        PIModel(r, h)


def test_state_validation():
    m = PIModel([0.0, 1.0], [1.0, 1.0])
    with pytest.raises(ModelError, match=r"state: expected length 2, got length 3"):
        m.run([1.0], state=[0.0, 0.0, 0.0])
    with pytest.raises(ModelError, match=r"u\[1\]: must be finite"):
        m.run([1.0, np.nan])


# -- inverse -----------------------------------------------------------------------------


def test_inverse_matches_paper_formulas():
    m = paper_like_model()
    r, h = m.thresholds, m.weights
    inv = m.inverse()
    n = m.n_operators
    r_ref = [sum(h[j] * (r[i] - r[j]) for j in range(i + 1)) for i in range(n)]  # eq. 3
    h_ref = [1.0 / h[0]] + [  # eq. 4 with the corrected sign of h'_0
        -h[i] / (sum(h[: i + 1]) * sum(h[:i])) for i in range(1, n)
    ]
    np.testing.assert_allclose(inv.thresholds, r_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(inv.weights, h_ref, rtol=1e-13)
    np.testing.assert_allclose(inv.partial_sums, 1.0 / m.partial_sums, rtol=1e-13)


def test_composition_fixed_model_from_rest():
    m = paper_like_model()
    _, u = sine_sweep(2.0)
    y = m.run(u)
    inv = m.inverse()
    np.testing.assert_allclose(inv.run(y), u, rtol=0, atol=1e-9 * np.ptp(u))
    # compensator in front of the plant: the plant output is the reference
    y_ref = 0.9 * (np.ptp(y) / 2) * np.sin(np.linspace(0, 6 * np.pi, 3000))
    np.testing.assert_allclose(m.run(inv.run(y_ref)), y_ref, rtol=0, atol=1e-9 * np.ptp(y_ref))


def test_composition_fixed_model_from_matched_state():
    m = paper_like_model()
    z = reachable_state(m, seed=7)
    inv = m.inverse()
    zi = m.inverse_state(z)
    assert zi[0] == pytest.approx(m.output(z))  # z'_0 is the current output
    _, u = sine_sweep(1.5, amplitude=30.0, offset=5.0)
    y = m.run(u, z)
    np.testing.assert_allclose(inv.run(y, zi), u, rtol=0, atol=1e-9 * np.ptp(u))
    # from the zero inverse state instead, the cascade is not exact: the state matters
    assert np.max(np.abs(inv.run(y) - u)) > 1e-3 * np.ptp(u)


def test_inverse_of_inverse_is_original():
    m = paper_like_model()
    back = m.inverse().inverse()
    np.testing.assert_allclose(back.thresholds, m.thresholds, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(back.weights, m.weights, rtol=1e-12, atol=1e-15)
    z = reachable_state(m, seed=1)
    np.testing.assert_allclose(
        m.inverse().inverse_state(m.inverse_state(z)), z, rtol=0, atol=1e-12 * A_V
    )


def test_inverse_refused_for_nonpositive_h0():
    for h0 in (0.0, -0.2):
        m = PIModel([0.0, 1.0], [h0, 1.0])
        assert not m.invertible
        with pytest.raises(ModelError, match=rf"weights\[0\]: h_0 = {h0} must be > 0"):
            m.inverse()
        with pytest.raises(ModelError, match=r"h_0 .* must be > 0"):
            m.inverse_state([0.0, 0.0])


def test_inverse_refused_for_nonpositive_partial_sum():
    m = PIModel([0.0, 1.0, 2.0, 3.0], [0.5, 0.2, -0.9, 0.4])  # S = 0.5, 0.7, -0.2, 0.2
    assert not m.invertible
    with pytest.raises(ModelError, match=r"partial sum S_2 = h_0\+...\+h_2 = -0.2.* must be > 0"):
        m.inverse()
    zero = PIModel([0.0, 1.0], [0.5, -0.5])  # S_1 == 0: the inverse slope would be infinite
    with pytest.raises(ModelError, match=r"partial sum S_1 .* = 0.0 must be > 0"):
        zero.inverse()


def test_inverse_state_refuses_unreachable_state():
    m = PIModel([0.0, 1.0, 3.0], [1.0, 0.5, 0.5])
    with pytest.raises(ModelError, match=r"state\[2\]: \|z_2 - z_1\| = 5.0 exceeds r_2 - r_1 = 2.0"):
        m.inverse_state([0.0, 1.0, 6.0])


# property-based composition ----------------------------------------------------------------


@st.composite
def models_and_states(draw):
    n = draw(st.integers(1, 8))
    steps = draw(st.lists(st.floats(0.05, 8.0), min_size=n - 1, max_size=n - 1))
    r = np.concatenate(([0.0], np.cumsum(steps)))
    # partial sums positive; a drop from S_{i-1} to S_i is a negative h_i
    s = np.array(draw(st.lists(st.floats(0.05, 3.0), min_size=n, max_size=n)))
    model = PIModel(r, np.diff(s, prepend=0.0))
    # a reachable state: |z_i - z_{i-1}| <= r_i - r_{i-1}
    z0 = draw(st.floats(-40.0, 40.0))
    frac = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=n - 1, max_size=n - 1)))
    z = z0 + np.concatenate(([0.0], np.cumsum(frac * np.diff(r))))
    u = np.array(draw(st.lists(st.floats(-60.0, 60.0), min_size=1, max_size=60)))
    return model, z, u


@settings(max_examples=300, deadline=None)
@given(models_and_states())
def test_composition_random(case):
    m, z, u = case
    inv = m.inverse()
    zi = m.inverse_state(z)
    scale = max(float(np.ptp(u)), float(np.max(np.abs(u))), 1.0)
    y = m.run(u, z)
    np.testing.assert_allclose(inv.run(y, zi), u, rtol=0, atol=1e-9 * scale)
    # and compensator first: the plant reproduces a desired output
    y_scale = max(float(np.ptp(y)), float(np.max(np.abs(y))), 1.0)
    np.testing.assert_allclose(m.run(inv.run(y, zi), z), y, rtol=0, atol=1e-9 * y_scale)
    # the states stay matched after the block
    np.testing.assert_allclose(
        inv.final_state(y, zi), m.inverse_state(m.final_state(u, z)), rtol=0, atol=1e-9 * y_scale
    )


@settings(max_examples=200, deadline=None)
@given(models_and_states())
def test_inverse_of_inverse_random(case):
    m, z, _ = case
    back = m.inverse().inverse()
    np.testing.assert_allclose(back.thresholds, m.thresholds, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(back.weights, m.weights, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(m.inverse().inverse_state(m.inverse_state(z)), z, rtol=0, atol=1e-10 * 50)


# -- identification ----------------------------------------------------------------------


def test_identify_recovers_known_model_from_its_sweep():
    m = paper_like_model()
    _, u = sine_sweep(2.0)
    fit = fit_pi(u, m.run(u), 15)
    np.testing.assert_allclose(fit.model.thresholds, m.thresholds, rtol=1e-15)
    np.testing.assert_allclose(fit.model.weights, m.weights, rtol=0, atol=1e-9 * np.max(m.weights))
    assert fit.residual_max < 1e-9 * np.ptp(m.run(u))
    assert fit.offset == 0.0


def test_identify_unipolar_drive_and_offset():
    # thresholds on the half-range (40 V) of a 0..80 V drive from rest: every operator moves
    m = paper_like_model()
    t, _ = sine_sweep(2.0)
    u = A_V * (1.0 - np.cos(2 * np.pi * t))
    y = m.run(u) + 2.5  # the sensor's zero is not the rest deflection
    fit = fit_pi(u, y, 15, fit_offset=True)
    assert fit.offset == pytest.approx(2.5, abs=1e-9)
    np.testing.assert_allclose(fit.model.weights, m.weights, rtol=0, atol=1e-9)
    assert identify_pi(u, y, 15, fit_offset=True) == fit.model


def test_identify_bouc_wen_loop():
    _, u = sine_sweep(2.0)
    y = bouc_wen(u)
    fit = fit_pi(u, y)
    span = np.ptp(y)
    assert fit.model.n_operators == 15
    assert fit.residual_rms < 0.02 * span, f"rms residual {fit.residual_rms / span:.2%} of p-p"
    last = slice(u.shape[0] // 2, None)  # the steady loop, past the initial loading curve
    assert np.max(np.abs(y - fit.model.run(u))[last]) < 0.03 * span
    inv = fit.model.inverse()  # exists by construction
    # as a compensator it removes most of the Bouc-Wen hysteresis
    t, _ = sine_sweep(2.0)
    y_ref = 0.45 * span * np.sin(2 * np.pi * t)
    before = hysteresis_percent(u, y)
    after = hysteresis_percent(y_ref, bouc_wen(inv.run(y_ref)))
    assert before > 10.0
    assert after < 0.2 * before, f"hysteresis {before:.2f} % -> {after:.2f} %"


def test_identify_keeps_inverse_for_non_invertible_truth():
    truth = PIModel(np.arange(6) * A_V / 6, [0.3, 0.1, -0.5, 0.05, 0.02, 0.01])  # S_2 < 0
    _, u = sine_sweep(2.0)
    fit = fit_pi(u, truth.run(u), 6, min_partial_sum=0.01)
    assert np.all(fit.model.partial_sums >= 0.01 * (1 - 1e-12))
    fit.model.inverse()  # does not raise


def test_identify_explicit_thresholds():
    m = PIModel([0.0, 7.0, 19.0], [0.3, 0.1, 0.05])
    _, u = sine_sweep(2.0)
    got = identify_pi(u, m.run(u), 3, thresholds=[0.0, 7.0, 19.0])
    np.testing.assert_allclose(got.weights, m.weights, rtol=0, atol=1e-10)


_SWEEP_U = sine_sweep(2.0)[1]
_SWEEP_Y = PIModel([0.0, 10.0], [0.3, 0.1]).run(_SWEEP_U)


@pytest.mark.parametrize(
    ("u", "y", "kwargs", "match"),
    [
        (np.zeros(500), np.zeros(500), {}, r"u: drive range max - min = 0.0 must be > 0"),
        (np.arange(20.0), np.arange(20.0), {}, r"u: 20 samples are too few to fit 15 parameters \(need >= 150\)"),
        (_SWEEP_U, np.zeros(3), {}, r"y: length 3 must equal the length of u"),
        (_SWEEP_U, np.full(_SWEEP_U.shape, np.nan), {}, r"y\[0\]: must be finite"),
        (_SWEEP_U, -_SWEEP_Y, {}, r"y: the deflection must increase with the drive"),
        (_SWEEP_U, _SWEEP_Y, dict(n_operators=0), r"n_operators: must be an integer >= 1, got 0"),
        (_SWEEP_U, _SWEEP_Y, dict(n_operators=2.5), r"n_operators: must be an integer >= 1, got 2.5"),
        (_SWEEP_U, _SWEEP_Y, dict(n_operators=3, thresholds=[0.0, 1.0]), r"thresholds: length 2 must equal n_operators = 3"),
        (_SWEEP_U, _SWEEP_Y, dict(n_operators=2, thresholds=[1.0, 2.0]), r"thresholds\[0\]: must be 0"),
        (_SWEEP_U, _SWEEP_Y, dict(n_operators=2, thresholds=[0.0, 45.0]), r"thresholds\[1\]: operator with r = 45.0 never moves"),
        (_SWEEP_U, _SWEEP_Y, dict(min_partial_sum=-1.0), r"min_partial_sum: must be finite and > 0, got -1.0"),
    ],
)
def test_identify_validation(u, y, kwargs, match):
    with pytest.raises(ModelError, match=match):
        fit_pi(u, y, **kwargs)


# -- hysteresis metric -------------------------------------------------------------------


def single_operator_percent(h0, h1, r, a):
    """Closed form for y = h0 u + h1 play_r(u) on a +-a sine: max gap 2 h1 min(r, a - r)."""
    return 100.0 * 2 * h1 * min(r, a - r) / (2 * h0 * a + 2 * h1 * (a - r))


@pytest.mark.parametrize("r", [10.0, 30.0])  # plateau of the gap (a > 2r) and a tent (a < 2r)
def test_hysteresis_percent_single_operator(r):
    m = PIModel([0.0, r], [0.3, 0.1])
    _, u = sine_sweep(2.0)
    got = hysteresis_percent(u, m.run(u))
    want = single_operator_percent(0.3, 0.1, r, A_V)
    tol = 1e-9 if r < A_V / 2 else 0.02 * want  # a kink at the tent's top is cut by one bin
    assert got == pytest.approx(want, abs=tol)


def test_hysteresis_percent_one_period_from_rest():
    # no complete ascending run: all ascending samples (initial curve included) form the branch
    m = PIModel([0.0, 10.0], [0.3, 0.1])
    _, u = sine_sweep(1.0)
    assert hysteresis_percent(u, m.run(u)) == pytest.approx(single_operator_percent(0.3, 0.1, 10.0, A_V), abs=1e-9)


def test_hysteresis_percent_fifteen_operators_closed_form():
    # on the uniform grid the gap's kinks fall on the metric's bin centres: exact to 1e-6
    m = PIModel(np.arange(15) * A_V / 15, paper_like_model().weights)
    r, h = m.thresholds, m.weights
    # steady +-A loop: descending z_i = min(A - r_i, u + r_i), ascending z_i = max(r_i - A, u - r_i)
    grid = np.linspace(-A_V, A_V, 400_001)[:, None]
    gap = (np.minimum(A_V - r, grid + r) - np.maximum(r - A_V, grid - r)) @ h
    want = 100.0 * gap.max() / (2 * h @ (A_V - r))
    _, u = sine_sweep(3.0)
    assert hysteresis_percent(u, m.run(u)) == pytest.approx(want, rel=1e-6)


def test_hysteresis_percent_noisy():
    m = PIModel([0.0, 10.0], [0.3, 0.1])
    _, u = sine_sweep(3.0)
    y = m.run(u)
    rng = np.random.default_rng(11)
    sigma = 0.01 * np.ptp(y)  # 1 % of p-p sensor noise (about 0.3 um)
    noisy_y = y + rng.normal(0.0, sigma, y.shape)
    noisy_u = u + rng.normal(0.0, 1e-3 * A_V, u.shape)  # measured drive, turning points jitter
    want = single_operator_percent(0.3, 0.1, 10.0, A_V)
    got = hysteresis_percent(noisy_u, noisy_y)
    # 3 periods at 5 kHz: 2500 samples a branch, 25 bins of 100; the maximum of the binned
    # gap is biased up by about 2 sigma sqrt(2/100) = 0.28 points, its spread about 0.1
    assert got == pytest.approx(want, abs=0.6), f"{got:.3f} % vs {want:.3f} %"
    assert got > want  # the known direction of the noise bias
    # the raw p-p would include the noise peaks (+-3 sigma = 6 % of p-p); the metric does not
    assert abs(hysteresis_percent(u, noisy_y) - want) < 0.6


def test_hysteresis_percent_of_linear_loop_is_zero():
    _, u = sine_sweep(2.0)
    assert hysteresis_percent(u, 0.4 * u + 1.0) == pytest.approx(0.0, abs=1e-10)


def test_hysteresis_percent_validation():
    u = np.linspace(0.0, 1.0, 100)
    with pytest.raises(ModelError, match=r"no descending run"):
        hysteresis_percent(u, u)
    with pytest.raises(ModelError, match=r"y: length 3 must equal"):
        hysteresis_percent(u, u[:3])
    with pytest.raises(ModelError, match=r"u: drive range max - min = 0.0"):
        hysteresis_percent(np.zeros(10), np.zeros(10))
    with pytest.raises(ModelError, match=r"n_bins: must be an integer >= 1, got 0"):
        _, s = sine_sweep(2.0)
        hysteresis_percent(s, s, n_bins=0)


def test_pi_thresholds_grid():
    np.testing.assert_allclose(pi_thresholds(40.0, 15, 1.0), np.arange(15) * 40.0 / 15, rtol=1e-15)
    r = pi_thresholds(40.0, 15)  # the default, p = 1.25: dense at 0, spreading towards A
    assert r[0] == 0.0 and r[1] == pytest.approx(40.0 / 15**1.25) and np.all(np.diff(np.diff(r)) > 0)
    for bad in ((0.0, 15, 1.25), (40.0, 15, 0.5), (40.0, 15, float("nan"))):
        with pytest.raises(ModelError):
            pi_thresholds(*bad)
