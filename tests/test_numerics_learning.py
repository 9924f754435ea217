"""Tests of piezo_hil.numerics.learning: the frequency-domain learning update.

The plant is simulated here with scipy.signal (``lsim`` of the continuous lag and mode, zero-order
hold, after the shaper's taps applied by slicing), not with the model's own discretisation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.errors import ModelError
from piezo_hil.numerics.learning import error_percent, ilc_update, learning_filter
from piezo_hil.numerics.preview import LinearChain, path_margin_samples, preview_band, smoothstep
from piezo_hil.numerics.shaping import discretize_shaper, shaper

FS = 20_000.0
WN, ZETA, TAU = 3092.0, 0.029, 3.95e-4  # the shipped model's mode and lag
DELAYS, WEIGHTS = discretize_shaper(shaper("zvd", WN, ZETA), FS)
CHAIN = LinearChain(WN, ZETA, TAU, FS, DELAYS, WEIGHTS)
BAND = preview_band(CHAIN)
MARGIN = path_margin_samples(CHAIN, BAND)


def burst(frequency_hz: float, amplitude_um: float, cycles: int = 5, fade_s: float = 0.02) -> np.ndarray:
    """A sine faded in and out (smoothstep over ``fade_s``), held at 0 over the margins."""
    n = int(round(cycles * FS / frequency_hz))
    j = np.arange(n)
    r = fade_s * FS
    p = amplitude_um * smoothstep(j / r) * smoothstep((n - 1 - j) / r) * np.sin(2 * np.pi * frequency_hz * j / FS)
    return np.concatenate([np.zeros(MARGIN), p, np.zeros(MARGIN)])


def plant(u: np.ndarray, omega_n: float = WN, zeta: float = ZETA, tau: float = TAU) -> np.ndarray:
    """The deflection for input ``u``: ZVD taps, then the lag and the mode held over each sample (scipy)."""
    n = u.size
    shaped = np.zeros(n)
    for d, w in zip(DELAYS, WEIGHTS):
        shaped[d:] += w * u[:n - d]
        shaped[:d] += w * u[0]  # at rest at u[0] before the trial
    sys = signal.lti([omega_n ** 2], np.polymul([tau, 1.0], [1.0, 2.0 * zeta * omega_n, omega_n ** 2]))
    _, y, _ = signal.lsim(sys, shaped - u[0], np.arange(n) / FS, interp=False)  # interp=False: zero-order hold
    return y + u[0]


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def amplitude_at(x: np.ndarray, frequency_hz: float) -> float:
    """|DFT| of ``x`` at one frequency (a projection on the sine and cosine), um."""
    t = np.arange(x.size) / FS
    return float(abs(np.dot(x, np.exp(-2j * np.pi * frequency_hz * t)))) * 2.0 / x.size


def test_the_band_learns_nothing_near_the_mode():
    assert BAND[1] <= 0.5 * WN / (2 * math.pi) and learning_filter(0.0, BAND) == 1.0
    assert learning_filter(BAND[0], BAND) == 1.0 and learning_filter(BAND[1], BAND) == 0.0
    f = np.linspace(0, FS / 2, 4001)
    q = learning_filter(f, BAND)
    assert np.all(np.diff(q) <= 1e-15) and np.all((q >= 0) & (q <= 1))


def test_one_update_with_gain_1_removes_the_in_band_error_of_the_model_itself():
    target = burst(50.0, 7.5)
    u0 = target.copy()  # no preview: the chain delays and attenuates the sine
    e0 = target - plant(u0)
    u1 = ilc_update(u0, e0, CHAIN, BAND, 1.0)
    e1 = target - plant(u1)
    assert rms(e0) > 0.5, rms(e0)  # about 1.3 um: mostly the 1.4 ms delay at 50 Hz
    assert rms(e1) < 1e-3 * rms(e0), (rms(e0), rms(e1))


def test_on_a_plant_off_the_model_the_error_falls_monotonically_below_a_tenth_in_6_iterations():
    target = burst(50.0, 7.5)
    u = target.copy()
    errors = []
    for _ in range(7):  # trial 0, then 6 updates
        e = target - plant(u, WN * 1.05, ZETA * 1.5, TAU * 1.1)
        errors.append(rms(e))
        u = ilc_update(u, e, CHAIN, BAND, 0.7)
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.1 * errors[0], errors


def test_out_of_band_error_is_left_untouched():
    f_out = 350.0  # above the band's stop edge (about 246 Hz), below the mode (492 Hz)
    assert f_out > BAND[1]
    e_out = burst(f_out, 0.3, cycles=70, fade_s=0.05)  # slow fades: nothing of it in the band
    u = np.zeros_like(e_out)
    du = ilc_update(u, e_out, CHAIN, BAND, 1.0) - u
    assert np.max(np.abs(du)) < 1e-4 * np.max(np.abs(e_out)), np.max(np.abs(du))  # the fades' own in-band tail
    # on the plant: the in-band error goes, the out-of-band one stays as it was (not amplified)
    inband = burst(50.0, 7.5)
    target = np.pad(inband, (0, e_out.size - inband.size)) + e_out
    e0 = target - plant(target)
    e1 = target - plant(ilc_update(target, e0, CHAIN, BAND, 1.0))
    a0, a1 = amplitude_at(e0, f_out), amplitude_at(e1, f_out)
    assert a0 > 0.01 and abs(a1 / a0 - 1.0) < 0.02, (a0, a1)
    assert amplitude_at(e1, 50.0) < 1e-3 * amplitude_at(e0, 50.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_error_is_refused_naming_it(bad):
    e = np.zeros(100)
    e[5] = bad
    with pytest.raises(ModelError, match=r"e\[5\] = .* must be finite"):
        ilc_update(np.zeros(100), e, CHAIN, BAND, 0.7)


def test_bad_arguments_are_refused():
    with pytest.raises(ModelError, match="equal length"):
        ilc_update(np.zeros(10), np.zeros(11), CHAIN, BAND, 0.7)
    for g in (0.0, 1.5, math.nan):
        with pytest.raises(ModelError, match="gain"):
            ilc_update(np.zeros(10), np.zeros(10), CHAIN, BAND, g)
    with pytest.raises(ModelError, match="band"):
        learning_filter([1.0], (200.0, 100.0))
    with pytest.raises(ModelError, match="span_um"):
        error_percent([0.1], 0.0)
    assert error_percent([3.0, -4.0], 10.0) == pytest.approx((100 * math.sqrt(12.5) / 10, 40.0))
