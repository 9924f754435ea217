"""Tests for piezo_hil.analysis.sensitivity: the curves of si and um_zv against the closed
residual-vibration formula (written out here) and against simulated linear responses."""

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.analysis.sensitivity import residual_from_response, sensitivity_curves
from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaping import shaper

WN, ZETA = 3092.0, 0.029


def _formula(amps, times, omega, zeta):
    """V = exp(-zeta w t_N) |sum A_i exp(zeta w t_i) exp(j w_d t_i)| (NOTES.md), term by term."""
    wd = omega * math.sqrt(1 - zeta * zeta)
    c = sum(a * math.exp(zeta * omega * t) * math.cos(wd * t) for a, t in zip(amps, times))
    s = sum(a * math.exp(zeta * omega * t) * math.sin(wd * t) for a, t in zip(amps, times))
    return math.exp(-zeta * omega * times[-1]) * math.hypot(c, s)


def _simulate(sh, omega, zeta, lag, fs=200_000.0, length_s=0.02):
    """The shaped unit step through D(s) / (lag s + 1), simulated by scipy (ZOH, fine steps)."""
    n = int(length_s * fs)
    t = np.arange(n) / fs
    u = np.zeros(n)
    for a, ti in zip(sh.amplitudes, sh.times):
        u[t >= ti - 1e-12] += a  # times on the grid below (the designs' times at 200 kHz)
    den = np.polymul([lag, 1.0], [1.0, 2 * zeta * omega, omega * omega]) if lag > 0 else [1.0, 2 * zeta * omega, omega * omega]
    _, y, _ = signal.lsim(signal.lti([omega * omega], den), u, t, interp=False)  # ZOH: each step at its sample
    return t, y


def _on_grid(sh, fs=200_000.0):
    """The shaper with its times rounded to the simulation grid (so the input is exact)."""
    from piezo_hil.numerics.shaping import Shaper

    return Shaper(sh.name, sh.amplitudes, tuple(round(t * fs) / fs for t in sh.times), sh.omega_n, sh.zeta)


@pytest.mark.parametrize("name, options", [("si", {"omega_band_percent": 20.0, "vibration_percent": 2.0}),
                                           ("um_zv", {}), ("zvd", {})])
def test_curves_match_the_written_out_formula(name, options):
    sh = shaper(name, WN, ZETA, **options)
    c = sensitivity_curves(sh, ratios=np.linspace(0.6, 1.4, 41), factors=[0.25, 0.5, 1.0, 2.0, 4.0])
    for r, v in zip(c.ratios, c.vs_omega):
        assert v == pytest.approx(_formula(sh.amplitudes, sh.times, r * WN, ZETA), abs=1e-12)
    for f, v in zip(c.factors, c.vs_zeta):
        assert v == pytest.approx(_formula(sh.amplitudes, sh.times, WN, ZETA * f), abs=1e-12)


def test_si_band_is_the_specified_one_and_wider_than_zvd_at_the_same_tolerance():
    si = sensitivity_curves(shaper("si", WN, ZETA, omega_band_percent=20.0, vibration_percent=2.0),
                            ratios=np.linspace(0.5, 1.5, 2001))
    lo, hi = si.band(0.02)
    assert lo <= 0.8 and hi >= 1.2
    zvd_lo, zvd_hi = sensitivity_curves(shaper("zvd", WN, ZETA), ratios=np.linspace(0.5, 1.5, 2001)).band(0.02)
    assert hi - lo > zvd_hi - zvd_lo


@pytest.mark.parametrize("name, options", [("si", {"omega_band_percent": 20.0, "vibration_percent": 2.0}),
                                           ("um_zv", {})])
@pytest.mark.parametrize("ratio, zeta_factor, lag", [(1.0, 1.0, 0.0), (0.85, 1.0, 0.0), (1.15, 2.0, 0.0),
                                                      (0.9, 0.5, 0.395e-3)])
def test_curves_agree_with_a_simulated_linear_response(name, options, ratio, zeta_factor, lag):
    sh = _on_grid(shaper(name, WN, ZETA, **options))
    omega, zeta = WN * ratio, ZETA * zeta_factor
    t, y = _simulate(sh, omega, zeta, lag)
    measured = residual_from_response(t, y, sh.duration, omega, zeta, lag)
    c = sensitivity_curves(sh, ratios=[ratio], factors=[zeta_factor])
    expected = _formula(sh.amplitudes, sh.times, omega, zeta)
    assert measured == pytest.approx(expected, abs=2e-4 + 2e-3 * expected)
    if zeta_factor == 1.0:
        assert c.vs_omega[0] == pytest.approx(expected, abs=1e-12)
    if ratio == 1.0:
        assert c.vs_zeta[0] == pytest.approx(expected, abs=1e-12)


def test_an_unshaped_step_measures_one():
    sh = shaper("none", WN, ZETA)
    t, y = _simulate(sh, WN, ZETA, 0.395e-3)
    assert residual_from_response(t, y, 0.0, WN, ZETA, 0.395e-3) == pytest.approx(1.0, abs=1e-3)


def test_refusals_name_the_value():
    with pytest.raises(ModelError, match="after_s = 1.0 s leaves 0 samples"):
        residual_from_response(np.arange(100) / 1e4, np.ones(100), 1.0, WN, ZETA)
    from piezo_hil.numerics.shaping import Shaper

    with pytest.raises(ModelError, match="has no design mode"):
        sensitivity_curves(Shaper("x", (1.0,), (0.0,)))
