"""Tests for piezo_hil.numerics.shaper_robust (robust, si) and the um_zv shaper of the registry.

Reference values come from independent computations: a brute-force superposition of
``scipy.signal`` step responses of ``D(s) / (tau s + 1)``, the closed residual-vibration formula
and UM-ZV's undamped closed form.
"""

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.errors import ModelError
from piezo_hil.numerics import shaper_robust as R
from piezo_hil.numerics.shaping import DesignedShaper, residual_vibration, shaper

WN, ZETA, LAG = 3092.0, 0.029, 0.395e-3


def _lsim_step(amps, times, wn, zeta, tau, t):
    """Step response of the shaped D(s)/(tau s + 1) by superposing scipy's step responses."""
    sys = signal.lti([wn * wn], np.polymul([tau, 1.0], [1.0, 2 * zeta * wn, wn * wn]))
    _, g = signal.step(sys, T=t)
    y = np.zeros_like(t)
    dt = t[1] - t[0]
    for a, ti in zip(amps, times):
        shift = ti / dt
        k = int(math.floor(shift))
        frac = shift - k
        # the impulse falls between samples: interpolate the shifted response
        gs = np.interp(t - ti, t, g, left=0.0)
        y += a * gs
        assert k >= 0 and 0 <= frac < 1
    return y


@pytest.fixture(scope="module")
def robust():
    return shaper("robust", WN, ZETA, lag_s=LAG)


def test_robust_meets_its_bounds_over_the_band_on_an_independent_simulation(robust):
    assert isinstance(robust, DesignedShaper)
    assert all(a > 0 for a in robust.amplitudes) and max(robust.amplitudes) <= R.MAX_IMPULSE + 1e-12
    assert robust.duration <= robust.settle_s + 1e-12
    t = np.arange(0.0, 0.03, 2e-6)
    quiet = robust.settle_s + 2 * math.pi / (0.9 * WN)  # a period of the slowest mode later
    over = band = residual = 0.0
    for r in (0.9, 1.0, 1.1):
        for zf in (0.5, 2.0):
            for lf in (0.9, 1.1):
                y = _lsim_step(robust.amplitudes, robust.times, WN * r, ZETA * zf, LAG * lf, t)
                over = max(over, (y - 1).max())
                band = max(band, np.abs(y[t >= robust.settle_s] - 1).max())
                residual = max(residual, over, np.abs(y[t >= quiet] - 1).max())
    # the design's bounds (overshoot 0.8 % of the 1 %, the 2 % band, 1 % a period later) with
    # the slack of its grid, and the check it reports agrees
    assert over < 0.01 * R.OVERSHOOT_MARGIN + 0.0007, over
    assert band < 0.0207, band
    assert residual < 0.0107, residual
    assert robust.residual_percent == pytest.approx(100 * residual, abs=0.05)


def test_robust_is_shorter_than_any_feasible_design_half_a_grid_step_shorter(robust):
    """Minimum time: the LP half a grid step (a check point) before the settling time cannot meet the bounds."""
    h = 2 * math.pi / R.GRID_PER_PERIOD / 2
    m = round(robust.settle_s * WN / h)
    assert m * h == pytest.approx(robust.settle_s * WN, rel=1e-9)
    r, z, t = R._plants(ZETA, LAG * WN, 0.1, (0.5, 2.0), 0.1, fine=False)
    j_quiet = int(math.ceil(2 * math.pi / 0.9 / h))
    j_tail = j_quiet + int(math.ceil((2 * math.pi / 0.9 + 4 * t.max()) / h))
    g = R._responses(r, z, t, np.arange(m + j_tail + 2) * h)
    for j, feasible in ((m, True), (m - 1, False)):
        rows, scale = R._robust_rows(g, j, j_tail, j_quiet, 0.01)
        worst, _ = R._minimax(rows, scale, R.MAX_IMPULSE, math.inf)
        assert (worst <= 1.0) == feasible, (j, worst)


def test_robust_settles_sooner_than_the_1_percent_band_design_would():
    """The 2 % band with 1 % a period later is looser than 1 % from the settling time on: shorter."""
    s = shaper("robust", WN, ZETA, lag_s=LAG)
    t = np.arange(0.0, 0.03, 2e-6)
    late = 0.0
    for r in (0.9, 1.1):
        y = _lsim_step(s.amplitudes, s.times, WN * r, ZETA * 0.5, LAG * 1.1, t)
        outside = t[np.abs(y - 1) > 0.01]
        late = max(late, outside[-1])
    assert late > s.settle_s, (late, s.settle_s)  # it is the 1 % band it is not yet in at settle_s


def test_robust_design_is_cached_and_scales_with_omega_n():
    R._robust_normalised.cache_clear()
    a = shaper("robust", WN, ZETA, lag_s=LAG, vibration_percent=2.0)
    b = shaper("robust", WN, ZETA, lag_s=LAG, vibration_percent=2.0)
    info = R._robust_normalised.cache_info()
    assert (info.misses, info.hits) == (1, 1)
    assert a == b
    c = shaper("robust", 2 * WN, ZETA, lag_s=LAG / 2, vibration_percent=2.0)  # the same normalised design
    assert R._robust_normalised.cache_info().misses == 1
    np.testing.assert_allclose(np.array(c.times) * 2, a.times, rtol=1e-12)


def test_robust_without_lag_reduces_to_the_second_order_band():
    s = shaper("robust", WN, ZETA, zeta_band=(1.0, 1.0), vibration_percent=2.0)
    t = np.arange(0.0, 0.03, 2e-6)
    for r in (0.9, 1.0, 1.1):
        y = _lsim_step(s.amplitudes, s.times, WN * r, ZETA, 0.0, t)
        assert np.abs(y[t >= s.settle_s] - 1).max() < 0.0205
        assert (y - 1).max() < 0.0205 * R.OVERSHOOT_MARGIN


@pytest.mark.parametrize("kwargs, match", [
    ({"vibration_percent": 0.05}, r"vibration_percent = 0.05 is outside \[0.1, 20"),
    ({"omega_band_percent": 80.0}, r"omega_band_percent = 80.0 is outside \[0.0, 50"),
    ({"zeta_band": (0.0, 2.0)}, r"zeta_band = \(0.0, 2.0\) must be \[low, high\]"),
    ({"zeta_band": (2.0, 1.0)}, r"zeta_band"),
    ({"lag_s": -1e-3}, r"lag_s = -0.001 is outside \[0.0, 1"),
    ({"lag_s": 0.0, "omega_band_percent": 50.0, "vibration_percent": 0.1},
     r"no design within 4 periods keeps the overshoot under 0.8 x and the residual under vibration_percent = "
     r"0.1 % \(the longest exceeds these bounds by a factor of at least [1-9]"),
])
def test_robust_refuses_bad_options_and_infeasible_bands(kwargs, match):
    with pytest.raises(ModelError, match=match):
        shaper("robust", WN, ZETA, **{"lag_s": LAG, **kwargs})


def test_robust_refuses_a_band_reaching_critical_damping():
    with pytest.raises(ModelError, match=r"zeta_band\[1\] \* zeta = 5.0 \* 0.3 = 1.5 is above 0.95"):
        R.robust_shaper(WN, 0.3, LAG, zeta_band=(0.5, 5.0))


def test_si_keeps_v_under_the_bound_over_its_band_and_is_shorter_than_a_wider_one():
    s = shaper("si", WN, ZETA, omega_band_percent=20.0, vibration_percent=2.0)
    ratios = np.linspace(0.8, 1.2, 4001)
    v = residual_vibration(s.amplitudes, s.times, ratios * WN, ZETA)
    assert v.max() <= 0.02 * (1 + 1e-9)
    assert s.residual_percent == pytest.approx(100 * v.max(), rel=1e-3)
    wider = shaper("si", WN, ZETA, omega_band_percent=40.0, vibration_percent=2.0)
    assert wider.duration > s.duration
    # a ZVD (V <= 2 % only on about +-6 %) is shorter than no SI design with this band
    zvd = shaper("zvd", WN, ZETA)
    assert residual_vibration(zvd.amplitudes, zvd.times, 0.8 * WN, ZETA) > 0.02


def test_si_takes_no_lag_or_damping_band():
    with pytest.raises(ModelError, match="unknown option 'zeta_band'"):
        shaper("si", WN, ZETA, zeta_band=(0.5, 2.0))
    with pytest.raises(ModelError, match="unknown option 'lag_s'"):
        shaper("si", WN, ZETA, lag_s=LAG)


def test_um_zv_matches_the_undamped_closed_form_and_cancels_the_damped_mode():
    s = shaper("um_zv", WN, 0.0)
    period = 2 * math.pi / WN
    np.testing.assert_allclose(s.times, [0.0, period / 6, period / 3], rtol=1e-12)
    assert s.amplitudes == (1.0, -1.0, 1.0)
    for zeta in (0.029, 0.1, 0.3):
        d = shaper("um_zv", WN, zeta)
        assert residual_vibration(d.amplitudes, d.times, WN, zeta) < 1e-10
        assert d.duration < period / 3 * 1.2
    with pytest.raises(ModelError, match=r"zeta = 0.35 is outside \[0, 0.3\]"):
        shaper("um_zv", WN, 0.35)
