"""numerics/preview.py: the chain's linear path, its band and the path inversion, against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.errors import ModelError
from piezo_hil.numerics.preview import (
    BAND_FRACTION_OF_MODE,
    MIN_CHAIN_GAIN,
    LinearChain,
    invert_path,
    path_margin_samples,
    preview_band,
    smoothstep,
)
from piezo_hil.numerics.shaping import discretize_shaper, shaper

FS = 20_000.0
WN, ZETA, TAU = 3092.0, 0.029, 3.955e-4


def chain_for(name: str = "zvd", wn: float = WN, zeta: float = ZETA, tau: float = TAU) -> LinearChain:
    d, w = discretize_shaper(shaper(name, WN, ZETA), FS) if name != "none" else ([0], [1.0])
    return LinearChain(wn, zeta, tau, FS, d, w)


def shape(x: np.ndarray, ch: LinearChain) -> np.ndarray:
    """The shaper's taps over ``x``, its history ``x[0]`` (the value held before)."""
    h = int(ch.delays[-1])
    padded = np.concatenate([np.full(h, x[0]), x])
    return sum(w * padded[h - d:padded.size - d] for d, w in zip(ch.delays, ch.weights))


def run_chain(x: np.ndarray, ch: LinearChain) -> np.ndarray:
    """Shaper taps, then the continuous lag + mode under a zero-order hold (scipy's lsim, not
    cont2discrete), from rest at ``x[0]``: sample k is taken before input k acts, as on the rig."""
    s = shape(x, ch) - x[0]
    den = np.polymul([ch.lag_s, 1.0], [1.0, 2 * ch.zeta * ch.omega_n_rad_s, ch.omega_n_rad_s ** 2])
    _, y, _ = signal.lsim(([ch.omega_n_rad_s ** 2], den), s, np.arange(x.size) / FS, interp=False)
    return y + x[0]


def test_the_plant_response_is_the_held_continuous_system_sampled():
    ch = chain_for("none")
    for f in (5.0, 50.0, 150.0, 400.0):
        n = int(round(40 * FS / f))
        j = np.arange(n)
        x = np.sin(2 * np.pi * f * j / FS)
        y = run_chain(x, ch)
        tail = slice(n // 2, n)  # the mode's transient (11 ms) has died out
        basis = np.exp(-2j * np.pi * f * j[tail] / FS)
        measured = np.sum(y[tail] * basis) / np.sum(x[tail] * basis)
        g = ch.plant_response(f)[0]
        assert abs(measured - g) < 2e-3 * abs(g), (f, measured, g)


def test_unit_gain_at_dc_and_the_delay_is_shaper_lag_mode_and_half_a_sample():
    ch = chain_for("zvd")
    assert abs(ch.response(0.0)[0] - 1.0) < 1e-9
    expect = float(np.dot(ch.delays, ch.weights)) / FS + TAU + 2 * ZETA / WN + 0.5 / FS
    assert ch.delay_s() == pytest.approx(expect, rel=2e-3)


def test_the_band_stops_at_half_the_mode_or_where_the_gain_falls_below_half():
    stop_none = preview_band(chain_for("none"))[1]
    assert stop_none == pytest.approx(BAND_FRACTION_OF_MODE * WN / (2 * np.pi), rel=1e-3)
    ch = chain_for("zvdd")  # three ZV factors: |S| = 0.35 at half the mode
    pass_hz, stop = preview_band(ch)
    assert stop < stop_none and pass_hz == pytest.approx(0.75 * stop)
    assert abs(ch.response(stop)[0]) >= MIN_CHAIN_GAIN > abs(ch.response(stop * 1.01)[0])


def test_a_smooth_path_inverted_is_followed_in_time_by_the_chain():
    ch = chain_for("zvd")
    band = preview_band(ch)
    margin = path_margin_samples(ch, band)
    m = int(0.2 * FS)
    j = np.arange(m)
    envelope = smoothstep((j - 1500) / 400) * smoothstep((m - 400 - j) / 400)  # in and out smoothly
    path = 3.0 * smoothstep((j - 400) / 600.0) + 1.5 * np.sin(2 * np.pi * 40.0 * j / FS) * envelope
    r_pre, shaped = invert_path(path, ch, band, margin)
    assert r_pre.shape == shaped.shape == (m + 2 * margin,)
    assert r_pre[0] == path[0] and r_pre[-1] == pytest.approx(path[-1], abs=1e-12)
    y = run_chain(r_pre, ch)
    err = y[margin:margin + m] - path
    assert np.max(np.abs(err)) < 2e-3 * np.ptp(path), np.max(np.abs(err))
    delayed = run_chain(np.concatenate([np.full(margin, path[0]), path, np.full(margin, path[-1])]), ch)
    assert np.max(np.abs(delayed[margin:margin + m] - path)) > 0.1 * np.ptp(path)  # without preview: far behind
    assert np.max(np.abs(shape(r_pre, ch) - shaped)) < 1e-3 * np.ptp(path)  # what the shaper makes of r_pre


def test_smoothstep_is_c2_from_0_to_1():
    x = np.array([-1.0, 0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(smoothstep(x), [0.0, 0.0, 0.5, 1.0, 1.0])
    h = 1e-4
    for x0 in (0.0, 1.0):
        d1 = (smoothstep(x0 + h) - smoothstep(x0 - h)) / (2 * h)
        d2 = (smoothstep(x0 + h) - 2 * smoothstep(x0) + smoothstep(x0 - h)) / h ** 2
        assert abs(d1) < 1e-6 and abs(d2) < 1e-2


@pytest.mark.parametrize("kwargs, match", [
    ({"omega_n_rad_s": 0.0}, "omega_n_rad_s"),
    ({"zeta": 1.0}, "zeta"),
    ({"lag_s": -1e-3}, "lag_s"),
    ({"delays": [0, 0], "weights": [0.5, 0.5]}, "strictly increasing"),
])
def test_bad_parameters_are_refused_naming_them(kwargs, match):
    args = {"omega_n_rad_s": WN, "zeta": ZETA, "lag_s": TAU, "sample_rate_hz": FS, "delays": [0], "weights": [1.0]}
    with pytest.raises(ModelError, match=match):
        LinearChain(**{**args, **kwargs})
