"""Tests for piezo_hil.dynamics: analytic responses against scipy, ZOH, identification."""

import math

import numpy as np
import pytest
import scipy.signal as sg

from piezo_hil.numerics.dynamics import DiscreteStateSpace
from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.numerics.dynamics import SecondOrderFit
from piezo_hil.numerics.dynamics import identify_second_order
from piezo_hil.errors import ModelError

WN, ZETA, FS = 3092.0, 0.029, 20_000.0
STEP_UM = 15.0
NOISE_UM = 0.010
LAG_S = 0.43e-3


def _lti(d, lag=None):
    num, den = d.transfer_function
    if lag is not None:
        den = np.polymul([lag, 1.0], den)
    return sg.lti(num, den)


@pytest.mark.parametrize("zeta", [0.0, ZETA, 0.5, 1.0, 2.5])
def test_step_and_impulse_match_scipy(zeta):
    d = SecondOrder(WN, zeta, gain=2.0)
    t = np.linspace(0, 0.02, 2001)
    _, ref = sg.step(_lti(d), T=t)
    np.testing.assert_allclose(d.step(t), ref, atol=1e-9 * 2.0)
    _, ref_h = sg.impulse(_lti(d), T=t)
    np.testing.assert_allclose(d.impulse(t), ref_h, atol=1e-9 * 2.0 * WN)
    assert d.step(-1.0) == 0.0 and d.impulse(-1e-3) == 0.0


def test_paper_model_facts():
    d = SecondOrder(WN, ZETA)
    assert d.damped_period_s == pytest.approx(2.033e-3, abs=1e-6)  # NOTES.md
    assert d.overshoot_fraction == pytest.approx(0.913, abs=5e-4)
    assert float(d.step(math.pi / d.omega_d)) == pytest.approx(1 + d.overshoot_fraction, abs=1e-12)
    assert d.sigma == pytest.approx(ZETA * WN)
    assert SecondOrder(WN, 1.5).overshoot_fraction == 0.0
    assert SecondOrder(WN, 1.5).damped_period_s == math.inf


def test_frequency_response_matches_scipy():
    d = SecondOrder(WN, ZETA, gain=0.37)
    w = np.logspace(1, 5, 300)
    _, ref = sg.freqs(*d.transfer_function, worN=w)
    np.testing.assert_allclose(d.frequency_response(w), ref, rtol=1e-12)
    assert abs(d.frequency_response(WN)) == pytest.approx(0.37 / (2 * ZETA), rel=1e-12)


@pytest.mark.parametrize("fs", [10e3, 20e3, 50e3])
def test_zoh_discretisation_is_exact_for_a_held_step(fs):
    d = SecondOrder(WN, ZETA, gain=STEP_UM / 40.0)  # um per V
    ss = d.discretize(fs)
    assert isinstance(ss, DiscreteStateSpace)
    ad, bd, c, dd = ss
    assert ad.shape == (2, 2) and bd.shape == (2,) and c.shape == (2,) and dd == 0.0
    x = np.zeros(2)
    n = int(0.05 * fs)
    y = np.empty(n)
    for k in range(n):
        y[k] = c @ x + dd * 40.0
        x = ad @ x + bd * 40.0
    t = np.arange(n) / fs
    np.testing.assert_allclose(y, 40.0 * d.step(t), atol=1e-10 * STEP_UM)
    ref = sg.cont2discrete((np.array([[0, 1], [-WN**2, -2 * ZETA * WN]]),
                            np.array([[0], [d.gain * WN**2]]), np.array([[1, 0]]), np.array([[0]])),
                           1 / fs, method="zoh")
    np.testing.assert_allclose(ad, ref[0], atol=1e-12)
    np.testing.assert_allclose(bd, ref[1][:, 0], rtol=1e-10)


def test_second_order_validation():
    with pytest.raises(ModelError, match=r"omega_n = -1.0 rad/s must be a finite value > 0"):
        SecondOrder(-1.0, ZETA)
    with pytest.raises(ModelError, match=r"zeta = -0.1 must be a finite value >= 0"):
        SecondOrder(WN, -0.1)
    with pytest.raises(ModelError, match="gain = inf must be finite"):
        SecondOrder(WN, ZETA, float("inf"))
    with pytest.raises(ModelError, match="sample_rate_hz = 0 Hz"):
        SecondOrder(WN, ZETA).discretize(0)


# ------------------------------------------------------------------ identification


def _record(lag, seed, duration=0.06, pre=0):
    t = np.arange(-pre, int(duration * FS)) / FS
    d = SecondOrder(WN, ZETA, STEP_UM)
    if lag:
        _, y = sg.step(_lti(d, LAG_S), T=t[t >= 0])
        y = np.concatenate((np.zeros(pre), y))
    else:
        y = d.step(t)
    rng = np.random.default_rng(seed)
    return t, y + rng.normal(0.0, NOISE_UM, t.size)


@pytest.mark.parametrize("lag", [False, True], ids=["pure", "amplifier_lag"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_identify_recovers_paper_parameters(lag, seed):
    t, y = _record(lag, seed)
    fit = identify_second_order(t, y)
    assert isinstance(fit, SecondOrderFit)
    assert fit.omega_n == pytest.approx(WN, rel=0.005)
    assert fit.zeta == pytest.approx(ZETA, rel=0.05)
    assert fit.gain == pytest.approx(STEP_UM, rel=0.005)
    assert fit.residual_rms == pytest.approx(NOISE_UM, rel=0.3)  # the fit reaches the noise
    assert fit.model == SecondOrder(fit.omega_n, fit.zeta, fit.gain)
    assert fit.omega_d == pytest.approx(fit.omega_n * math.sqrt(1 - fit.zeta**2))


def test_identify_with_pre_step_samples_step_size_and_downward_step():
    t, y = _record(True, 5, pre=100)
    t = t + 0.25  # the step happens at 0.25 s
    fit = identify_second_order(t, 3.0 - y, t_step=0.25, step_size=-40.0)
    assert fit.t_step == 0.25
    assert fit.initial == pytest.approx(3.0, abs=3 * NOISE_UM / 10)
    assert fit.gain == pytest.approx(STEP_UM / 40.0, rel=0.005)  # um per V
    assert fit.omega_n == pytest.approx(WN, rel=0.005)
    assert fit.zeta == pytest.approx(ZETA, rel=0.05)


def test_identify_explicit_fit_window():
    t, y = _record(False, 7)
    fit = identify_second_order(t, y, fit_start_s=0.01)
    assert fit.fit_start_s == 0.01
    assert fit.n_points == np.count_nonzero(t >= 0.01)
    assert fit.zeta == pytest.approx(ZETA, rel=0.05)


def test_identify_rejects_unusable_records():
    t = np.arange(2000) / FS
    smooth = SecondOrder(WN, 1.2, STEP_UM).step(t)  # no oscillation
    with pytest.raises(ModelError, match="zero crossings of the oscillation, need at least 5"):
        identify_second_order(t, smooth)
    with pytest.raises(ModelError, match="no step"):
        identify_second_order(t, np.zeros_like(t))
    with pytest.raises(ModelError, match="equal 1-D arrays"):
        identify_second_order(t, smooth[:-1])
    with pytest.raises(ModelError, match="strictly increasing"):
        identify_second_order(t[::-1], smooth)
    with pytest.raises(ModelError, match="step_size = 0 must be finite and nonzero"):
        identify_second_order(t, smooth, step_size=0)
