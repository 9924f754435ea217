"""Tests of piezo_hil.numerics.gpi: the asymmetric PI model, its exact inverse, its identification."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.gpi import AsymmetricPIModel, identify_asymmetric_pi, poly_inverse
from piezo_hil.numerics.hysteresis import PIModel, identify_pi

STAIRCASE_UM = (5.0, 10.0, 15.0, 5.0, -15.0)


def pi_15() -> PIModel:
    rng = np.random.default_rng(5)
    s = np.cumsum(np.concatenate(([0.25], rng.uniform(-0.01, 0.04, 14))))
    return PIModel(np.arange(15) * 40.0 / 15, np.diff(s, prepend=0.0))


def truth_pi() -> PIModel:
    """A hysteresis law outside the identified class: 200 operators, exponential density, to 45 V."""
    r = np.linspace(0.0, 45.0, 200)
    h = np.exp(-r / 12.0)
    h *= 0.55 / h.sum()
    h[0] += 0.2
    return PIModel(r, h)


def truth(u) -> np.ndarray:
    q = truth_pi().run(u)
    return q + 0.0015 * q**2  # the simulated cantilever's output asymmetry


def sweep() -> np.ndarray:
    t = np.arange(0.0, 3.0, 1 / 2000.0)
    return 40.0 * np.sin(2 * np.pi * t)


@pytest.mark.parametrize("poly", [(), (0.0015,), (0.0015, 2e-4), (-0.002, 3e-4, 1e-6)])
def test_inverse_output_is_exact(poly):
    m = AsymmetricPIModel(pi_15(), poly, (-30.0, 30.0))
    y = np.random.default_rng(1).uniform(-60.0, 60.0, 5000)  # in and beyond the range
    q = m.inverse_output(y)
    residual = np.abs(m.output_poly(q) - y)
    assert residual.max() <= 1e-12 * max(1.0, np.abs(y).max())


def test_newton_agrees_with_the_analytic_quadratic_root():
    c = np.array([0.0, 1.0, 0.0015])
    y = np.linspace(-20.0, 25.0, 1001)
    analytic = poly_inverse(y, c, (-30.0, 30.0))
    newton = poly_inverse(y, np.append(c, 0.0), (-30.0, 30.0))  # degree 3 with a_3 = 0: Newton
    np.testing.assert_allclose(newton, analytic, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_direct_after_inverse_returns_the_input(seed):
    rng = np.random.default_rng(seed)
    m = AsymmetricPIModel(pi_15(), (0.0015, 1e-4), (-25.0, 25.0))
    z0 = m.final_state(rng.uniform(-40.0, 40.0, 50))  # a random reachable state
    y = np.cumsum(rng.normal(0.0, 1.0, 3000))
    y = 20.0 * y / np.abs(y).max()
    u = m.inverse_run(y, z0)
    np.testing.assert_allclose(m.run(u, z0), y, rtol=0, atol=1e-9)


def test_refuses_a_non_monotone_polynomial_naming_coefficient_and_bound():
    with pytest.raises(ModelError, match=r"poly\[0\]: a_2 = 0.05 .* at q = -20 .* a_2 must be < 0.025"):
        AsymmetricPIModel(pi_15(), (0.05,), (-20.0, 20.0))
    with pytest.raises(ModelError, match=r"poly\[1\]: a_3 = -0.01 .* a_3 must be >"):
        AsymmetricPIModel(pi_15(), (0.0, -0.01), (-20.0, 20.0))


def test_refuses_a_non_invertible_pi_and_an_empty_range():
    with pytest.raises(ModelError, match="h_0"):
        AsymmetricPIModel(PIModel([0.0, 1.0], [-0.1, 0.5]), (0.001,), (-1.0, 1.0))
    with pytest.raises(ModelError, match="q_range"):
        AsymmetricPIModel(pi_15(), (0.001,), (1.0, 1.0))


def staircase_errors(compensate) -> list[float]:
    hold = 400
    y_ref = np.repeat(STAIRCASE_UM, hold)
    y = truth(compensate(y_ref))
    return [100.0 * (e - t) / abs(t) for e, t in zip(y[hold - 1 :: hold], STAIRCASE_UM)]


def test_identified_asymmetric_model_beats_the_classical_pi_at_the_end_of_holds():
    u = sweep()
    y = truth(u)
    classical = identify_pi(u, y)
    asym = identify_asymmetric_pi(u, y)
    err_pi = staircase_errors(classical.inverse().run)
    err_gpi = staircase_errors(asym.inverse_run)
    print("\ntarget um   classical PI %   asymmetric PI %")
    for t, a, b in zip(STAIRCASE_UM, err_pi, err_gpi):
        print(f"{t:9.1f}   {a:14.3f}   {b:15.3f}")
    assert max(map(abs, err_gpi)) < 0.3
    assert max(map(abs, err_gpi)) < 0.2 * max(map(abs, err_pi))
    assert asym.poly[0] == pytest.approx(0.0015, rel=0.05)
    lo, hi = asym.q_range
    assert lo < asym.pi.run(u).min() and hi > asym.pi.run(u).max()


def test_degree_1_is_the_classical_fit_and_bad_arguments_raise():
    u = sweep()
    y = truth(u)
    m = identify_asymmetric_pi(u, y, degree=1)
    assert m.poly == () and m.pi == identify_pi(u, y)
    with pytest.raises(ModelError, match="degree"):
        identify_asymmetric_pi(u, y, degree=0)
    with pytest.raises(ModelError, match="min_slope"):
        identify_asymmetric_pi(u, y, min_slope=0.0)
