"""Tests for piezo_hil.analysis.metrics against analytic second-order responses."""

import math

import numpy as np
import pytest
import scipy.signal as sg

from piezo_hil.analysis import StepMetrics, step_metrics
from piezo_hil.errors import ModelError

WN, ZETA, FS = 3092.0, 0.029, 20_000.0


def _analytic(t, zeta, wn=WN):
    s, wd = zeta * wn, wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-s * t) * (np.cos(wd * t) + s / wd * np.sin(wd * t))


def _brute_force(zeta, band, duration):
    """Settling and rise times of the analytic response on a 0.1 us grid."""
    tf = np.arange(0.0, duration, 1e-7)
    u = _analytic(tf, zeta)
    settle = tf[np.nonzero(np.abs(u - 1) > band)[0][-1]]
    rise = tf[np.argmax(u >= 0.9)] - tf[np.argmax(u >= 0.1)]
    return settle, rise


@pytest.mark.parametrize("zeta", [ZETA, 0.1, 0.3, 0.6])
def test_overshoot_matches_formula(zeta):
    t = np.arange(0.0, 0.15, 1 / FS)
    m = step_metrics(t, 15.0 * _analytic(t, zeta), final=15.0)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    # A sampled peak is at most half a sample from the true one: error <= |u''| (dt/2)^2 / 2.
    bound = 100 * 0.5 * WN**2 * (1 + expected / 100) * (0.5 / FS) ** 2
    assert m.overshoot_percent == pytest.approx(expected, abs=bound)
    assert m.overshoot_percent <= expected + 1e-9
    wd = WN * math.sqrt(1 - zeta**2)
    assert m.peak_time_s == pytest.approx(math.pi / wd, abs=0.5 / FS)
    assert m.peak == pytest.approx(15.0 * (1 + m.overshoot_percent / 100), rel=1e-12)


def test_paper_uncompensated_overshoot():
    t = np.arange(0.0, 0.1, 1 / FS)
    m = step_metrics(t, _analytic(t, ZETA), final=1.0)
    bound = 100 * 0.5 * WN**2 * 1.913 * (0.5 / FS) ** 2  # sampled peak, see above
    assert m.overshoot_percent == pytest.approx(91.3, abs=0.05 + bound)  # NOTES.md
    assert m.settling_time_s == pytest.approx(0.043, abs=0.001)


@pytest.mark.parametrize("zeta, band", [(ZETA, 0.02), (ZETA, 0.05), (0.1, 0.02), (0.3, 0.02), (0.7, 0.02)])
def test_settling_and_rise_against_brute_force(zeta, band):
    duration = 0.12
    settle_ref, rise_ref = _brute_force(zeta, band, duration)
    t = np.arange(0.0, duration, 1 / FS)
    m = step_metrics(t, 15.0 * _analytic(t, zeta), final=15.0, band=band)
    assert m.settling_time_s == pytest.approx(settle_ref, abs=1 / FS)
    assert m.rise_time_s == pytest.approx(rise_ref, abs=0.25 / FS)
    assert m.band == band


def test_step_down_gives_same_metrics():
    t = np.arange(0.0, 0.1, 1 / FS)
    up = step_metrics(t, 2.0 + 15.0 * _analytic(t, ZETA), final=17.0, initial=2.0)
    down = step_metrics(t, 17.0 - 15.0 * _analytic(t, ZETA), final=2.0, initial=17.0)
    for name in ("overshoot_percent", "settling_time_s", "rise_time_s", "peak_time_s", "residual_vibration"):
        assert getattr(down, name) == pytest.approx(getattr(up, name), rel=1e-9, abs=1e-12), name
    assert down.peak == pytest.approx(17.0 - (up.peak - 2.0), rel=1e-12)


def test_times_are_measured_from_first_sample():
    t = np.arange(0.0, 0.1, 1 / FS)
    a = step_metrics(t, _analytic(t, 0.2), final=1.0)
    b = step_metrics(t + 12.5, _analytic(t, 0.2), final=1.0)
    assert b.settling_time_s == pytest.approx(a.settling_time_s, abs=1e-9)
    assert b.peak_time_s == pytest.approx(a.peak_time_s, abs=1e-9)


def test_amplifier_lag_matches_notes():
    # NOTES.md: a 0.43 ms first-order lag before D(s) gives ~50.8 % overshoot, ~38 ms settling.
    t = np.arange(0.0, 0.1, 1 / FS)
    sys = sg.lti([WN**2], np.polymul([0.43e-3, 1.0], [1.0, 2 * ZETA * WN, WN**2]))
    _, y = sg.step(sys, T=t)
    m = step_metrics(t, y, final=1.0)
    assert m.overshoot_percent == pytest.approx(50.8, abs=0.6)
    assert m.settling_time_s == pytest.approx(0.038, abs=0.001)


def test_never_settled_is_inf_and_never_reaching_90_percent_is_nan():
    t = np.arange(0.0, 0.01, 1 / FS)  # 10 ms: still ringing
    m = step_metrics(t, _analytic(t, ZETA), final=1.0)
    assert m.settling_time_s == math.inf
    slow = step_metrics(t, 1 - np.exp(-20 * t), final=1.0)
    assert math.isnan(slow.rise_time_s)
    assert slow.overshoot_percent == 0.0


def test_already_settled_is_zero():
    t = np.arange(0.0, 0.01, 1 / FS)
    m = step_metrics(t, np.full_like(t, 1.0), final=1.0, initial=0.0)
    assert m.settling_time_s == 0.0
    assert m.overshoot_percent == 0.0


def test_default_final_tail_error_and_residual_vibration():
    t = np.arange(0.0, 0.2, 1 / FS)
    y = 15.0 * _analytic(t, ZETA)
    m = step_metrics(t, y)
    tail = y[-int(round(0.1 * t.size)):]
    assert isinstance(m, StepMetrics)
    assert m.final == pytest.approx(np.mean(tail))
    assert m.steady_state_error == 0.0
    assert m.initial == 0.0
    # Residual vibration: peak-to-peak of the tail (from 0.18 s), between twice the
    # envelope A exp(-sigma t) at the tail start and one damped period later.
    env = lambda tt: 15.0 * math.exp(-ZETA * WN * tt) / math.sqrt(1 - ZETA**2)  # noqa: E731
    period = 2 * math.pi / (WN * math.sqrt(1 - ZETA**2))
    assert 2 * env(0.18 + period) <= m.residual_vibration <= 2 * env(0.18)
    offset = step_metrics(t, y - 0.3, final=15.0)
    assert offset.steady_state_error == pytest.approx(-0.3, abs=0.01)


def test_errors():
    t = np.arange(10.0)
    with pytest.raises(ModelError, match="must be equal 1-D arrays"):
        step_metrics(t, t[:-1])
    with pytest.raises(ModelError, match="no step to measure"):
        step_metrics(t, np.ones(10))
    with pytest.raises(ModelError, match=r"band = 1.5 is outside \(0, 1\)"):
        step_metrics(t, t, band=1.5)
    with pytest.raises(ModelError, match="strictly increasing"):
        step_metrics(t[::-1], t)
    with pytest.raises(ModelError, match=r"tail = 0 is outside"):
        step_metrics(t, t, tail=0)
    with pytest.raises(ModelError, match="must be finite"):
        step_metrics(t, np.full(10, np.nan))
