"""Tests for piezo_hil.shaping: coefficient tables against independent formulas."""

import math

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaping import (
    SHAPERS,
    Shaper,
    discretize_shaper,
    residual_vibration,
    robustness_band,
    sensitivity,
    shaper,
    shaper_names,
    zv_family,
)

WN = 3092.0  # rad/s (paper)
ZETA = 0.029
K = math.exp(-ZETA * math.pi / math.sqrt(1 - ZETA**2))
TD = math.pi / (WN * math.sqrt(1 - ZETA**2))
EI_FAMILY = ("ei", "2hump_ei", "3hump_ei")


def _polyfit_shaper(zeta, t_rows, a_rows):
    """Evaluate a published curve-fit table (coefficients of 1, zeta, zeta^2, zeta^3)."""
    times = [np.polyval(row[::-1], zeta) for row in t_rows]
    amps = [np.polyval(row[::-1], zeta) for row in a_rows]
    return np.array(amps), np.array(times)


# Singhose's damped EI curve fits at V = 5 %, as shipped in Klipper's shaper_defs.py.
# Times in undamped periods (1/f).
_FIT_2HUMP_T = [[0.0, 0.0, 0.0, 0.0], [0.49890, 0.16270, -0.54262, 6.16180],
                [0.99748, 0.18382, -1.58270, 8.17120], [1.49920, -0.09297, -0.28338, 1.85710]]
_FIT_2HUMP_A = [[0.16054, 0.76699, 2.26560, -1.22750], [0.33911, 0.45081, -2.58080, 1.73650],
                [0.34089, -0.61533, -0.68765, 0.42261], [0.15997, -0.60246, 1.00280, -0.93145]]
_FIT_3HUMP_T = [[0.0, 0.0, 0.0, 0.0], [0.49974, 0.23834, 0.44559, 12.4720],
                [0.99849, 0.29808, -2.36460, 23.3990], [1.49870, 0.10306, -2.01390, 17.0320],
                [1.99960, -0.28231, 0.61536, 5.40450]]
_FIT_3HUMP_A = [[0.11275, 0.76632, 3.29160, -1.44380], [0.23698, 0.61164, -2.57850, 4.85220],
                [0.30008, -0.19062, -2.14560, 0.13744], [0.23775, -0.73297, 0.46885, -2.08650],
                [0.11244, -0.45439, 0.96429, -1.46060]]


def _fit_ei(zeta, v_tol=0.05):
    """Klipper's damped 3-impulse EI fit; times in undamped periods."""
    a1 = (0.24968 + 0.24961 * v_tol) + ((0.80008 + 1.23328 * v_tol)
                                        + (0.49599 + 3.17316 * v_tol) * zeta) * zeta
    a3 = (0.25149 + 0.21474 * v_tol) + ((-0.83249 + 1.41498 * v_tol)
                                        + (0.85181 - 4.90094 * v_tol) * zeta) * zeta
    t2 = 0.4999 + (((0.46159 + 8.57843 * v_tol) * v_tol)
                   + (((4.26169 - 108.644 * v_tol) * v_tol)
                      + ((1.75601 + 336.989 * v_tol) * v_tol) * zeta) * zeta) * zeta
    td = 1.0 / math.sqrt(1 - zeta**2)
    return np.array([a1, 1 - a1 - a3, a3]), np.array([0.0, t2 * td, td])


# --------------------------------------------------------------------------- registry


@pytest.mark.parametrize("name", shaper_names())
def test_registry_shaper_is_normalised_and_sorted(name):
    s = shaper(name, WN, ZETA)
    assert s.name == name
    assert len(s.amplitudes) == s.impulses
    assert SHAPERS[name].impulses in (None, s.impulses)  # None: the number is found by the design
    assert sum(s.amplitudes) == pytest.approx(1.0, abs=1e-12)
    assert s.times[0] == 0.0
    assert all(b > a for a, b in zip(s.times, s.times[1:]))
    assert all(a > 0 for a in s.amplitudes) or name == "um_zv"
    assert s.duration == s.times[-1]
    assert (s.omega_n, s.zeta) == (WN, ZETA)


@pytest.mark.parametrize("name", [n for n in shaper_names() if n not in ("none", "si", "robust")])
@pytest.mark.parametrize("zeta", [0.0, ZETA, 0.1])
def test_residual_vibration_at_design_point(name, zeta):
    s = shaper(name, WN, zeta)
    v = residual_vibration(s.amplitudes, s.times, WN, zeta)
    expected = 0.05 if name in ("ei", "3hump_ei") else 0.0
    assert v == pytest.approx(expected, abs=1e-9), f"{name}: V = {v}"


@pytest.mark.parametrize("name", EI_FAMILY)
@pytest.mark.parametrize("tol", [0.02, 0.05, 0.1])
def test_ei_family_humps_equal_tolerance(name, tol):
    s = shaper(name, WN, ZETA, vibration_tolerance=tol)
    r = np.linspace(0.3, 1.7, 14001)
    v = sensitivity(s, WN, ZETA, r)
    humps = [v[i] for i in range(1, r.size - 1) if v[i] >= v[i - 1] and v[i] >= v[i + 1]]
    n_humps = {"ei": 1, "2hump_ei": 2, "3hump_ei": 3}[name]
    big = [h for h in humps if h > tol / 2]
    assert len(big) == n_humps, humps
    assert np.allclose(big, tol, rtol=2e-3), big
    assert residual_vibration(s.amplitudes, s.times, WN, ZETA) == pytest.approx(
        0.0 if name == "2hump_ei" else tol, abs=1e-9
    )


def test_none_is_one_unit_impulse():
    s = shaper("none", WN, ZETA)
    assert s.amplitudes == (1.0,) and s.times == (0.0,)
    assert residual_vibration(s.amplitudes, s.times, WN, ZETA) == pytest.approx(1.0)


# ------------------------------------------------------------ coefficient tables


def test_zv_matches_paper_eq5():
    s = zv_family(WN, ZETA, 2)
    assert s.name == "zv"
    assert s.amplitudes == pytest.approx((1 / (1 + K), K / (1 + K)), abs=1e-15)
    assert s.times == pytest.approx((0.0, TD), abs=1e-15)
    assert TD == pytest.approx(1.0165e-3, abs=1e-7)  # NOTES.md
    assert K == pytest.approx(0.9129, abs=1e-4)


@pytest.mark.parametrize(
    "m, name, table",
    [
        (1, "none", [1.0]),
        (3, "zvd", [1, 2 * K, K**2]),
        (4, "zvdd", [1, 3 * K, 3 * K**2, K**3]),
        (5, "zvddd", [1, 4 * K, 6 * K**2, 4 * K**3, K**4]),
    ],
)
def test_zv_family_against_explicit_tables(m, name, table):
    s = zv_family(WN, ZETA, m)
    assert s.name == name
    expected = np.array(table, dtype=float) / sum(table)
    np.testing.assert_allclose(s.amplitudes, expected, rtol=1e-14)
    np.testing.assert_allclose(s.times, np.arange(m) * TD, rtol=1e-14)


@pytest.mark.parametrize("m", [2, 3, 4, 6])
def test_zv_family_is_repeated_zv_convolution(m):
    zv = np.array(zv_family(WN, ZETA, 2).amplitudes)
    taps = np.array([1.0])
    for _ in range(m - 1):
        taps = np.convolve(taps, zv)
    np.testing.assert_allclose(zv_family(WN, ZETA, m).amplitudes, taps, rtol=1e-13)


def test_registry_zv_entries_equal_zv_family():
    for name, m in (("zv", 2), ("zvd", 3), ("zvdd", 4)):
        assert shaper(name, WN, ZETA) == zv_family(WN, ZETA, m)


def test_mzv_undamped_vector_diagram():
    # Three vectors at 0, 135 and 270 degrees closing a triangle.
    s = shaper("mzv", WN, 0.0)
    a1 = 1 - 1 / math.sqrt(2)
    np.testing.assert_allclose(s.amplitudes, [a1, math.sqrt(2) - 1, a1], rtol=1e-14)
    period = 2 * math.pi / WN
    np.testing.assert_allclose(s.times, [0, 0.375 * period, 0.75 * period], rtol=1e-14)


@pytest.mark.parametrize("tol", [0.01, 0.05, 0.1])
def test_ei_family_undamped_closed_forms(tol):
    """Singhose's exact undamped EI, 2-hump and 3-hump amplitudes, half-period spacing."""
    half = math.pi / WN
    ei = shaper("ei", WN, 0.0, vibration_tolerance=tol)
    np.testing.assert_allclose(ei.amplitudes, [(1 + tol) / 4, (1 - tol) / 2, (1 + tol) / 4], atol=1e-10)
    np.testing.assert_allclose(ei.times, np.arange(3) * half, atol=1e-12 * half)

    v2 = tol * tol
    x = (v2 * (math.sqrt(1 - v2) + 1)) ** (1 / 3)
    a1 = (3 * x * x + 2 * x + 3 * v2) / (16 * x)
    two = shaper("2hump_ei", WN, 0.0, vibration_tolerance=tol)
    np.testing.assert_allclose(two.amplitudes, [a1, 0.5 - a1, 0.5 - a1, a1], atol=1e-10)
    np.testing.assert_allclose(two.times, np.arange(4) * half, atol=1e-10 * half)

    b1 = 0.0625 * (1 + 3 * tol + 2 * math.sqrt(2 * (tol + 1) * tol))
    b2 = 0.25 * (1 - tol)
    three = shaper("3hump_ei", WN, 0.0, vibration_tolerance=tol)
    np.testing.assert_allclose(
        three.amplitudes, [b1, b2, 0.5 * (1 + tol) - 2 * b1, b2, b1], atol=1e-10
    )
    np.testing.assert_allclose(three.times, np.arange(5) * half, atol=1e-10 * half)


@pytest.mark.parametrize("zeta, t_tol", [(0.0, 3e-3), (ZETA, 3e-3), (0.1, 1.5e-2)])
def test_ei_family_matches_published_damped_fits(zeta, t_tol):
    period = 2 * math.pi / WN
    for name, (amps, times) in {
        "ei": _fit_ei(zeta),
        "2hump_ei": _polyfit_shaper(zeta, _FIT_2HUMP_T, _FIT_2HUMP_A),
        "3hump_ei": _polyfit_shaper(zeta, _FIT_3HUMP_T, _FIT_3HUMP_A),
    }.items():
        s = shaper(name, WN, zeta)
        np.testing.assert_allclose(s.amplitudes, amps / amps.sum(), atol=2e-3, err_msg=name)
        np.testing.assert_allclose(np.array(s.times) / period, times, atol=t_tol, err_msg=name)


# ------------------------------------------------------------ residual vibration


def test_residual_vibration_matches_simulated_impulse_response():
    """V is the ratio of vibration amplitudes after the last impulse (direct simulation)."""
    s = shaper("zv", 1.07 * WN, ZETA)  # 7 % frequency error leaves a visible residual
    sigma, wd = ZETA * WN, WN * math.sqrt(1 - ZETA**2)
    t = s.duration + np.linspace(0, 2 * math.pi / wd, 4001)

    def h(tt):
        return np.where(tt >= 0, np.exp(-sigma * tt) * np.sin(wd * tt), 0.0)

    y = sum(a * h(t - ti) for a, ti in zip(s.amplitudes, s.times))
    ref = h(t - s.duration)  # single unit impulse at t_N
    ratio = np.max(np.abs(y * np.exp(sigma * (t - s.duration)))) / np.max(
        np.abs(ref * np.exp(sigma * (t - s.duration)))
    )
    v = residual_vibration(s.amplitudes, s.times, WN, ZETA)
    assert v == pytest.approx(ratio, rel=1e-5)
    assert 0.05 < v < 0.2


def test_residual_vibration_vectorised_and_sensitivity():
    s = shaper("zvd", WN, ZETA)
    r = np.array([0.5, 0.9, 1.0, 1.1, 2.0])
    curve = sensitivity(s, WN, ZETA, r)
    assert curve.shape == r.shape
    for ri, vi in zip(r, curve):
        assert vi == pytest.approx(residual_vibration(s.amplitudes, s.times, ri * WN, ZETA), abs=1e-15)
    # Absolute frequencies through omega_n = 1.
    np.testing.assert_allclose(sensitivity(s, 1.0, ZETA, r * WN), curve, atol=1e-15)
    # Undamped ZVD: V = cos^2(pi r / 2).
    s0 = shaper("zvd", WN, 0.0)
    np.testing.assert_allclose(sensitivity(s0, WN, 0.0, r), np.cos(np.pi * r / 2) ** 2, atol=1e-12)


# ------------------------------------------------------------ robustness


@pytest.mark.parametrize("name, power", [("zv", 1), ("zvd", 2), ("zvdd", 3)])
def test_undamped_zv_family_band_closed_form(name, power):
    # Undamped: V = |cos(pi r / 2)|^power, band edge where that equals 5 %.
    half = 1 - 2 * math.acos(0.05 ** (1 / power)) / math.pi
    band = robustness_band(shaper(name, WN, 0.0), tolerance=0.05, rtol=1e-9)
    assert band.low == pytest.approx(1 - half, abs=2e-4)
    assert band.high == pytest.approx(1 + half, abs=2e-4)


def test_undamped_ei_band_closed_form():
    # Undamped EI: V = |f|, f = 0.475 + 0.525 cos(pi r); f = -0.05 at r = 1, crosses zero,
    # and the band ends where f = +0.05.
    r_lo = math.acos((0.05 - 0.475) / 0.525) / math.pi
    band = robustness_band(shaper("ei", WN, 0.0), tolerance=0.05, rtol=1e-9)
    assert band.low == pytest.approx(r_lo, abs=2e-4)
    assert band.high == pytest.approx(2 - r_lo, abs=2e-4)


@pytest.mark.parametrize(
    "name, plus_minus, tol_pp",
    [("zv", 3.3, 0.2), ("zvd", 15.0, 0.5), ("zvdd", 24.0, 2.0), ("ei", 21.0, 0.5)],
)
def test_robustness_bands_match_notes(name, plus_minus, tol_pp):
    band = robustness_band(shaper(name, WN, ZETA), tolerance=0.05)
    assert band.minus_percent == pytest.approx(plus_minus, abs=tol_pp)
    assert band.plus_percent == pytest.approx(plus_minus, abs=tol_pp)
    assert band.width == pytest.approx(band.high - band.low)


def test_robustness_band_ordering_and_errors():
    widths = [robustness_band(shaper(n, WN, ZETA)).width for n in ("zv", "zvd", "zvdd")]
    assert widths[0] < widths[1] < widths[2]
    with pytest.raises(ModelError, match="exceeds tolerance"):
        robustness_band(shaper("none", WN, ZETA))
    with pytest.raises(ModelError, match="no design mode"):
        robustness_band(Shaper("custom", (0.5, 0.5), (0.0, 1e-3)))
    with pytest.raises(ModelError, match=r"tolerance = 1.5 is outside \(0, 1\)"):
        robustness_band(shaper("zv", WN, ZETA), tolerance=1.5)


# ------------------------------------------------------------ discretisation


def _vector(delays_or_times, weights, fs=None):
    s = complex(ZETA * WN, WN * math.sqrt(1 - ZETA**2))
    t = np.asarray(delays_or_times, dtype=float) / (fs or 1.0)
    return complex(np.sum(np.asarray(weights) * np.exp(s * t)))


@pytest.mark.parametrize(
    "name, fs, rounded", [("zv", 10e3, 0.024), ("zvd", 20e3, 0.035), ("zvdd", 50e3, None)]
)
def test_discretised_shaper_cancels_design_mode(name, fs, rounded):
    s = shaper(name, WN, ZETA)
    delays, weights = discretize_shaper(s, fs)
    assert delays.dtype == np.int64 and weights.dtype == np.float64
    assert delays[0] == 0 and np.all(np.diff(delays) > 0)
    assert weights.sum() == pytest.approx(1.0, abs=1e-14)
    v = residual_vibration(weights, delays / fs, WN, ZETA)
    assert v < 1e-3, f"{name} at {fs} Hz: V = {v}"
    d_near, w_near = discretize_shaper(s, fs, "nearest")
    v_near = residual_vibration(w_near, d_near / fs, WN, ZETA)
    if rounded is not None:
        assert v_near == pytest.approx(rounded, abs=0.001), "NOTES.md rounding numbers"
    d_lin, w_lin = discretize_shaper(s, fs, "linear")
    assert residual_vibration(w_lin, d_lin / fs, WN, ZETA) < 0.2 * max(v_near, 0.006)


@pytest.mark.parametrize("name", shaper_names())
@pytest.mark.parametrize("fs", [10e3, 20e3])
def test_vector_method_keeps_vector_and_gain(name, fs):
    s = shaper(name, WN, ZETA)
    delays, weights = discretize_shaper(s, fs, "vector")
    assert weights.sum() == pytest.approx(1.0, abs=1e-14)
    target = _vector(s.times, s.amplitudes)
    assert abs(_vector(delays, weights, fs) - target) < 1e-12 * max(1.0, abs(target))
    assert np.all(np.diff(delays) > 0)
    assert delays[-1] <= math.ceil(s.duration * fs)


def test_linear_split_weights_and_on_sample_impulses():
    s = Shaper("custom", (0.25, 0.5, 0.25), (0.0, 2.5e-4, 5e-4))  # 2.5 and 5 samples at 10 kHz
    delays, weights = discretize_shaper(s, 10e3, "linear")
    np.testing.assert_array_equal(delays, [0, 2, 3, 5])
    np.testing.assert_allclose(weights, [0.25, 0.25, 0.25, 0.25], atol=1e-15)
    delays, weights = discretize_shaper(s, 2e3, "linear")  # 0, 0.5, 1 sample: merged
    np.testing.assert_array_equal(delays, [0, 1])
    np.testing.assert_allclose(weights, [0.5, 0.5], atol=1e-15)


def test_impulse_exactly_on_sample_is_not_split():
    s = shaper("zv", WN, ZETA)
    fs = 1.0 / s.times[1] * 12  # T_d is exactly 12 samples
    for method in ("vector", "linear", "nearest"):
        delays, weights = discretize_shaper(s, fs, method)
        np.testing.assert_array_equal(delays, [0, 12])
        np.testing.assert_allclose(weights, s.amplitudes, atol=1e-12)


def test_discretize_errors():
    s = shaper("zv", WN, ZETA)
    with pytest.raises(ModelError, match="method = 'cubic'; valid methods: vector, linear, nearest"):
        discretize_shaper(s, 10e3, "cubic")
    with pytest.raises(ModelError, match=r"sample_rate_hz = -1.0 Hz must be a finite value > 0"):
        discretize_shaper(s, -1.0)
    with pytest.raises(ModelError, match="below the minimum"):
        discretize_shaper(s, 1500.0)
    custom = Shaper("custom", (0.5, 0.5), (0.0, 1.05e-3))
    with pytest.raises(ModelError, match="needs the design mode"):
        discretize_shaper(custom, 10e3)
    delays, weights = discretize_shaper(custom, 10e3, omega_n=WN, zeta=0.0)
    assert weights.sum() == pytest.approx(1.0)


# ------------------------------------------------------------ validation


def test_shaper_errors_name_value_and_bound():
    valid = "none, zv, zvd, zvdd, mzv, ei, 2hump_ei, 3hump_ei"
    with pytest.raises(ModelError, match=f"unknown shaper name 'zz'; valid names: {valid}"):
        shaper("zz", WN, ZETA)
    with pytest.raises(ModelError, match=r"omega_n = -5.0 rad/s must be a finite value > 0"):
        shaper("zv", -5.0, ZETA)
    with pytest.raises(ModelError, match=r"omega_n = nan"):
        shaper("zv", float("nan"), ZETA)
    with pytest.raises(ModelError, match=r"zeta = 1.0 is outside \[0, 1.0\)"):
        shaper("zvd", WN, 1.0)
    with pytest.raises(ModelError, match=r"zeta = -0.1 is outside"):
        shaper("zv", WN, -0.1)
    with pytest.raises(ModelError, match=r"zeta = 0.3 is outside \[0, 0.15\]"):
        shaper("ei", WN, 0.3)
    with pytest.raises(ModelError, match="unknown option 'vibration_tolerance'; valid options: \\(none\\)"):
        shaper("zv", WN, ZETA, vibration_tolerance=0.05)
    with pytest.raises(ModelError, match="unknown option 'tol'; valid options: vibration_tolerance"):
        shaper("ei", WN, ZETA, tol=0.05)
    with pytest.raises(ModelError, match=r"vibration_tolerance = 0.5 is outside \[0.01, 0.1\]"):
        shaper("2hump_ei", WN, ZETA, vibration_tolerance=0.5)
    with pytest.raises(ModelError, match="impulses = 0 must be an integer >= 1"):
        zv_family(WN, ZETA, 0)
    with pytest.raises(ModelError, match=r"zv_family: zeta = 1.5"):
        zv_family(WN, 1.5, 2)


def test_shaper_record_validation():
    with pytest.raises(ModelError, match="must sum to 1"):
        Shaper("x", (0.5, 0.6), (0.0, 1.0))
    with pytest.raises(ModelError, match=r"times\[0\] = 0.1 s, must be 0"):
        Shaper("x", (0.5, 0.5), (0.1, 1.0))
    with pytest.raises(ModelError, match="strictly increasing"):
        Shaper("x", (0.5, 0.5), (0.0, 0.0))
    with pytest.raises(ModelError, match="equal length"):
        Shaper("x", (1.0,), (0.0, 1.0))
    with pytest.raises(ModelError, match=r"zeta = 1.0 is outside \[0, 1\)"):
        residual_vibration([1.0], [0.0], WN, 1.0)


def test_ei_extreme_damping_still_converges():
    s = shaper("3hump_ei", WN, 0.15, vibration_tolerance=0.1)
    assert residual_vibration(s.amplitudes, s.times, WN, 0.15) == pytest.approx(0.1, abs=1e-9)
