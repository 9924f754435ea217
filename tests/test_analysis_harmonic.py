"""Tests of piezo_hil.analysis.harmonic: sine fit, gain/phase, Welch H1, resonance peak."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.analysis.harmonic import (
    CrossSpectrum,
    GainPhase,
    SineFit,
    fit_sine,
    gain_phase,
    harmonic_response,
    resonance_peak,
    transfer_estimate,
)
from piezo_hil.errors import ModelError

FS = 20_000.0
WN, ZETA = 3092.0, 0.029  # the paper's identified mode


def second_order(f_hz):
    """H(j w) = wn^2 / (wn^2 - w^2 + 2 j zeta wn w), eq. 1."""
    w = 2 * np.pi * np.asarray(f_hz, dtype=float)
    return WN**2 / (WN**2 - w**2 + 2j * ZETA * WN * w)


def test_fit_sine_is_exact_on_a_fractional_number_of_cycles():
    j = np.arange(3333)  # 3333 samples of a 7.3 Hz sine at 20 kHz: 1.2 cycles
    phi = 2 * np.pi * 7.3 * j / FS
    x = 1.5 + 2.0 * np.cos(phi) - 0.7 * np.sin(phi)
    offset, amp = fit_sine(phi, x)
    assert offset[0] == pytest.approx(1.5, abs=1e-12)
    assert amp[0] == pytest.approx(2.0 + 0.7j, abs=1e-12)  # A = a - i b, x = off + Re(A e^{i phi})
    assert np.allclose(offset[0] + np.real(amp[0] * np.exp(1j * phi)), x, atol=1e-12)


def test_streaming_fit_equals_the_one_shot_fit():
    rng = np.random.default_rng(0)
    phi = 2 * np.pi * 3.0 * np.arange(10_000) / FS
    a = 0.2 + np.sin(phi + 0.4) + 0.01 * rng.standard_normal(phi.size)
    b = -1.0 + 3.0 * np.cos(phi) + 0.01 * rng.standard_normal(phi.size)
    one = fit_sine(phi, a, b)
    fit = SineFit(2)
    for lo in range(0, phi.size, 997):
        fit.update(phi[lo : lo + 997], a[lo : lo + 997], b[lo : lo + 997])
    assert fit.count == phi.size
    stream = fit.result()
    assert np.allclose(stream[0], one[0], atol=1e-10) and np.allclose(stream[1], one[1], atol=1e-10)


def test_fit_refuses_too_few_samples_and_a_constant_phase():
    with pytest.raises(ModelError, match="need at least 3"):
        fit_sine([0.0, 1.0], [1.0, 2.0])
    with pytest.raises(ModelError, match="does not span enough"):
        fit_sine(np.zeros(100), np.ones(100))
    with pytest.raises(ModelError, match="expected 1 arrays, got 2"):
        SineFit(1).update(np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ModelError, match="n_signals"):
        SineFit(0)


@pytest.mark.parametrize("f_hz", [1.0, 50.0, 480.0, 1200.0])
def test_gain_phase_of_a_steady_state_second_order_response(f_hz):
    h = second_order(f_hz)
    n = int(round(4 * FS / f_hz))  # four whole cycles
    j = np.arange(n)
    phi = 2 * np.pi * f_hz * j / FS
    ref = 5.0 + 2.0 * np.sin(phi)
    y = 5.0 + 2.0 * abs(h) * np.sin(phi + np.angle(h))
    gp = gain_phase(ref, y, f_hz, FS)
    assert gp.gain == pytest.approx(abs(h), rel=1e-9)
    assert gp.gain_db == pytest.approx(20 * np.log10(abs(h)), abs=1e-8)
    assert gp.phase_deg == pytest.approx(np.degrees(np.angle(h)), abs=1e-7)


def test_gain_phase_validates_its_inputs():
    with pytest.raises(ModelError, match="must equal the reference's shape"):
        gain_phase(np.zeros(10), np.zeros(11), 1.0, FS)
    with pytest.raises(ModelError, match="frequency_hz = 10000.0 Hz must be in"):
        gain_phase(np.zeros(10), np.zeros(10), 10_000.0, FS)
    with pytest.raises(ModelError, match="no component"):
        gain_phase(np.zeros(100), np.ones(100), 100.0, FS)


def test_gain_phase_from_complex_handles_zero():
    assert GainPhase.from_complex(1.0, 0j).gain_db == -math.inf
    assert GainPhase.from_complex(1.0, -1j).phase_deg == pytest.approx(-90.0)


def test_welch_estimate_recovers_a_discrete_second_order_filter():
    b, a = signal.cont2discrete(([WN**2], [1, 2 * ZETA * WN, WN**2]), 1 / FS, method="zoh")[:2]
    b = np.ravel(b)
    rng = np.random.default_rng(1)
    r = rng.standard_normal(200_000)
    y = signal.lfilter(b, a, r)
    cs = CrossSpectrum(4096, FS)
    for lo in range(0, r.size, 1000):  # streaming, in message-sized pieces
        cs.update(r[lo : lo + 1000], y[lo : lo + 1000])
    freq, h, coh, power = cs.result()
    _, h_true = signal.freqz(b, a, worN=freq, fs=FS)
    band = (freq > 20) & (freq < 2000) & (np.abs(freq - 492) > 40)  # leakage is largest at the sharp peak
    assert cs.frames == (r.size - 4096) // 2048 + 1
    assert np.all(coh[band] > 0.95)
    err_db = np.abs(20 * np.log10(np.abs(h[band]) / np.abs(h_true[band])))
    assert err_db.max() < 0.5, f"H1 magnitude error up to {err_db.max():.3f} dB"
    near = (freq > 470) & (freq < 515)
    f_peak = freq[near][np.argmax(np.abs(h[near]))]
    assert abs(f_peak - WN * math.sqrt(1 - 2 * ZETA**2) / (2 * math.pi)) <= FS / 4096, "peak within one bin"


def test_a_record_shorter_than_one_frame_is_one_zero_padded_frame():
    r = np.sin(2 * np.pi * 100.0 * np.arange(1000) / FS)
    freq, h, coh, power = transfer_estimate(r, 0.5 * r, FS, nfft=4096)
    k = int(np.argmax(power))
    assert freq.shape == (2049,) and abs(freq[k] - 100.0) < FS / 4096
    assert abs(h[k]) == pytest.approx(0.5, rel=1e-9)
    with pytest.raises(ModelError, match="need at least 16"):
        CrossSpectrum(64, FS).result()
    with pytest.raises(ModelError, match="nfft"):
        CrossSpectrum(8, FS)


def test_resonance_peak_of_a_sampled_second_order_curve():
    f = np.arange(400.0, 600.0, 4.0)
    mag = 20 * np.log10(np.abs(second_order(f)))
    peak = resonance_peak(f, mag)
    f_r = WN * math.sqrt(1 - 2 * ZETA**2) / (2 * math.pi)
    m_r = 20 * math.log10(1 / (2 * ZETA * math.sqrt(1 - ZETA**2)))
    assert not peak.at_edge
    assert abs(peak.frequency_hz - f_r) < 0.25 * 4.0, "refined within a quarter of the grid step"
    assert peak.magnitude_db == pytest.approx(m_r, abs=0.3)
    assert peak.magnitude_db >= mag.max() - 1e-12  # the vertex is at least the best sample


def test_resonance_peak_at_an_edge_is_flagged_and_not_refined():
    p = resonance_peak([10.0, 20.0, 30.0], [3.0, 2.0, 1.0])
    assert (p.frequency_hz, p.magnitude_db, p.at_edge) == (10.0, 3.0, True)
    m = resonance_peak([10.0, 20.0, 30.0], [3.0, 2.0, 2.5], minimum=True)
    assert not m.at_edge and 10.0 < m.frequency_hz < 30.0 and m.magnitude_db <= 2.0


def test_resonance_peak_validates_its_inputs():
    with pytest.raises(ModelError, match="strictly increasing"):
        resonance_peak([10.0, 5.0], [1.0, 2.0])
    with pytest.raises(ModelError, match="must be finite"):
        resonance_peak([10.0, 20.0], [1.0, np.nan])
    with pytest.raises(ModelError, match="must equal frequency_hz's shape"):
        resonance_peak([10.0, 20.0], [1.0])


def test_harmonic_response_sorts_averages_and_finds_peak_and_dip():
    f = np.array([600.0, 100.0, 490.0, 300.0, 490.0, 800.0, 450.0, 530.0])
    g = second_order(f)
    g[f == 800.0] *= 1e-3  # an antiresonance (what a shaper makes of the peak, Fig. 12)
    hr = harmonic_response(f, g)
    assert hr.frequency_hz.tolist() == [100.0, 300.0, 450.0, 490.0, 530.0, 600.0, 800.0]
    assert np.allclose(hr.magnitude_db, 20 * np.log10(np.abs(g[[1, 3, 6, 2, 7, 0, 5]])))
    assert 450.0 < hr.peak.frequency_hz < 530.0
    assert hr.dip is not None and hr.dip.frequency_hz == 800.0 and hr.dip.at_edge
    assert np.all(np.diff(hr.phase_deg) <= 0) and hr.phase_deg[-1] < -90  # unwrapped, lagging
    d = hr.to_dict()
    assert set(d) == {"source", "frequency_hz", "magnitude_db", "phase_deg", "peak", "dip"}
    assert d["peak"]["frequency_hz"] == hr.peak.frequency_hz


def test_harmonic_response_validates_its_inputs():
    with pytest.raises(ModelError, match="finite and non-zero"):
        harmonic_response([1.0, 2.0], [1.0, 0.0])
    with pytest.raises(ModelError, match="must be > 0"):
        harmonic_response([0.0, 2.0], [1.0, 1.0])
