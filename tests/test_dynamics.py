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
    with pytest.raises(ModelError, match="zeta reached its bound 0.99: the response is over- or critically damped"):
        identify_second_order(t, smooth)
    with pytest.raises(ModelError, match="no step"):
        identify_second_order(t, np.zeros_like(t))
    with pytest.raises(ModelError, match="equal 1-D arrays"):
        identify_second_order(t, smooth[:-1])
    with pytest.raises(ModelError, match="strictly increasing"):
        identify_second_order(t[::-1], smooth)
    with pytest.raises(ModelError, match="step_size = 0 must be finite and nonzero"):
        identify_second_order(t, smooth, step_size=0)


# ------------------------------------------------------------------ identification for any rig (issue 11)

GRID_TAU_S = 0.4e-3
GRID_NOISE = 0.002  # of the step
# where 0.2 % noise hides the resonance behind the 0.4 ms lag (2.5e3 rad/s): refused, never wrong
MAY_REFUSE = {(0.4, 20000.0), (0.6, 20000.0), (0.8, 20000.0), (0.8, 3000.0)}


def _lagged_record(omega_n, zeta, tau, seed, length_factor=1.5, fs=FS, noise=GRID_NOISE):
    """An independent simulation: scipy's lsim of the continuous lagged D(s), plus Gaussian noise."""
    settle = max(math.log(50) / (zeta * omega_n), math.log(50) * tau)
    n = int(max(0.1, length_factor * settle) * fs)
    t = np.arange(n) / fs
    den = np.polymul([tau, 1.0], [1.0, 2 * zeta * omega_n, omega_n**2])
    _, y, _ = sg.lsim(sg.lti([STEP_UM * omega_n**2], den), np.ones(n), t)
    return t, y + np.random.default_rng(seed).normal(0.0, noise * STEP_UM, n)


@pytest.mark.parametrize("omega_n", [500.0, 3000.0, 20000.0])
@pytest.mark.parametrize("zeta", [0.005, 0.02, 0.1, 0.4, 0.6, 0.8])
def test_identification_is_accurate_or_refused_over_the_rig_grid(zeta, omega_n):
    """Issue 11 item 4: on main, zeta 0.4-0.8 came back -17 % to -98 % wrong without an error."""
    t, y = _lagged_record(omega_n, zeta, GRID_TAU_S, seed=int(zeta * 1000 + omega_n))
    try:
        fit = identify_second_order(t, y, step_size=40.0)
    except ModelError as err:
        assert (zeta, omega_n) in MAY_REFUSE, str(err)
        assert "not identifiable from this record" in str(err) and "bound" in str(err)
        return
    assert fit.method == "whole response"
    assert fit.omega_n == pytest.approx(omega_n, rel=0.01)
    assert fit.zeta == pytest.approx(zeta, rel=0.05)
    assert fit.tau_s == pytest.approx(GRID_TAU_S, rel=0.05)
    assert fit.gain == pytest.approx(STEP_UM / 40.0, rel=0.005)
    assert fit.residual_rms == pytest.approx(GRID_NOISE * STEP_UM, rel=0.1)
    # the reported uncertainties are what the errors are (a few standard uncertainties at most)
    assert abs(fit.omega_n - omega_n) < 4 * fit.omega_n_std + 1e-9 * omega_n
    assert abs(fit.zeta - zeta) < 4 * fit.zeta_std
    assert 0 < fit.omega_n_std < 0.01 / 3 * omega_n and 0 < fit.zeta_std < 0.05 / 3 * zeta


def test_a_record_shorter_than_the_settling_time_is_refused():
    t, y = _lagged_record(3000.0, 0.02, GRID_TAU_S, seed=3, length_factor=1.5)
    short = t < 0.04  # 2 % settling: ln 50 / (0.02 * 3000) = 65 ms
    with pytest.raises(ModelError, match=r"record after the step is 39.95 ms, shorter than the fitted 2 % settling "
                                         r"time 65.\d+ ms .*record the step longer"):
        identify_second_order(t[short], y[short])


def test_an_under_sampled_resonance_is_refused():
    t, y = _lagged_record(30000.0, 0.02, GRID_TAU_S / 10, seed=4)  # 4.2 samples per period at 20 kHz
    with pytest.raises(ModelError, match=r"omega_n = 3\d{4}(\.\d+)? rad/s has 4.\d+ samples per period at 20000 Hz; "
                                         r"need at least 5 \(omega_n <= 25132.7 rad/s\): sample faster"):
        identify_second_order(t, y)


def test_a_response_that_is_not_a_lagged_second_order_is_refused():
    t, y = _lagged_record(3000.0, 0.6, GRID_TAU_S, seed=5, noise=0.0)
    distorted = STEP_UM * (y / STEP_UM) ** 2 + np.random.default_rng(5).normal(0.0, GRID_NOISE * STEP_UM, t.size)
    with pytest.raises(ModelError, match=r"not a lagged second order: the residual rms .* x the noise .*bound 1.3 x"):
        identify_second_order(t, distorted)


def test_hysteresis_in_the_rise_falls_back_to_the_free_oscillation():
    """A static nonlinearity before the lag (hysteresis) bends the rise; the free oscillation stays exact."""
    t = np.arange(int(0.12 * FS)) / FS
    v = 1.0 - np.exp(-t / LAG_S)  # the amplifier's output, then a convex static curve, then D(s)
    q = 0.6 * v + 0.4 * v**2
    d = sg.lti(*SecondOrder(WN, ZETA, STEP_UM).transfer_function)
    _, y, _ = sg.lsim(d, q, t)
    y = y + np.random.default_rng(6).normal(0.0, NOISE_UM, t.size)
    fit = identify_second_order(t, y)
    assert fit.method == "free oscillation" and fit.fit_start_s == pytest.approx(5 * fit.tau_s, rel=0.05)
    assert fit.omega_n == pytest.approx(WN, rel=0.002)
    assert fit.zeta == pytest.approx(ZETA, rel=0.02)
    assert fit.gain == pytest.approx(STEP_UM, rel=0.002)
    assert LAG_S < fit.tau_s < 2 * LAG_S  # the lag that fits the bent rise best
