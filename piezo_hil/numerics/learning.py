"""Iterative learning control for repeated motion, in the frequency domain.

A trial plays a known input ``u`` (the shaper's input, um, at the loop rate) and measures the
error ``e = target - deflection`` over the whole trial. Since the trial is known from start to
end, the next input may use its future: the update is non-causal and zero-phase,

    u_next = u + gain * IFFT( Q(f) E(f) / G(f) ),

with ``G = S P`` the chain's nominal linear response (shaper taps, amplifier lag and mode:
:meth:`~piezo_hil.numerics.preview.LinearChain.response`) and ``Q`` a real roll-off,
:func:`learning_filter`: 1 up to the preview band's pass edge, a raised cosine down to 0 at its
stop edge (:func:`~piezo_hil.numerics.preview.preview_band`), 0 beyond. Nothing near the mode or
a shaper's notch is learned, where ``1 / G`` would amplify the model's error and the noise.

Convergence: on a linear plant ``G_true``, the in-band error of the next trial is
``(1 - gain Q G_true / G) E``; it shrinks at every frequency where ``|1 - gain Q G_true / G| < 1``,
which the band guarantees for model errors far beyond a calibration's (below half the mode's
frequency a 10 % error in ``omega_n`` changes ``|G|`` by 8 %). Frequencies outside the band
are left as they are: never amplified.

The error is extended evenly (the trial, then the trial reversed) and padded with its first
value before the FFT, so the periodic extension has no jump and the correction of the trial's
end does not wrap onto its start. The trial should begin and end with a hold (the lead-in and
settling of :func:`~piezo_hil.numerics.preview.path_margin_samples`) so the non-causal
correction has room before the motion.

Numpy and scipy only; no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import fft as sfft

from piezo_hil.errors import ModelError
from piezo_hil.numerics.preview import LinearChain

__all__ = ["learning_filter", "ilc_update", "error_percent"]


def learning_filter(frequency_hz, band: tuple[float, float]) -> np.ndarray:
    """The learning's zero-phase roll-off ``Q(f)``: 1 up to ``pass_hz``, a raised cosine to 0 at ``stop_hz``.

    Parameters
    ----------
    frequency_hz : array_like
        Frequencies (Hz, >= 0).
    band : (float, float)
        ``(pass_hz, stop_hz)``, ``0 < pass_hz < stop_hz`` (:func:`~piezo_hil.numerics.preview.preview_band`).

    Returns
    -------
    ndarray
        Real, in [0, 1], C1 in ``f``.

    Examples
    --------
    >>> learning_filter([0.0, 150.0, 200.0, 250.0], (100.0, 200.0)).round(3).tolist()
    [1.0, 0.5, 0.0, 0.0]
    """
    pass_hz, stop_hz = (float(b) for b in band)
    if not (math.isfinite(pass_hz) and math.isfinite(stop_hz) and 0.0 < pass_hz < stop_hz):
        raise ModelError(f"band = {list(band)!r} Hz must be finite (pass, stop) with 0 < pass < stop")
    f = np.asarray(frequency_hz, dtype=np.float64)
    x = np.clip((f - pass_hz) / (stop_hz - pass_hz), 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * x))


def ilc_update(u, e, chain: LinearChain, band: tuple[float, float], gain: float) -> np.ndarray:
    """The next trial's input: ``u + gain * IFFT(Q E / G)`` over the whole trial.

    Parameters
    ----------
    u : array_like, shape (n,)
        The input the trial played (um, at the chain's sample rate).
    e : array_like, shape (n,)
        Its error, ``target - deflection`` (um), sample for sample with ``u``.
    chain : LinearChain
        The nominal linear path from ``u`` to the deflection (shaper, lag, mode).
    band : (float, float)
        ``(pass_hz, stop_hz)`` of :func:`learning_filter`; ``stop_hz`` at most the Nyquist frequency.
    gain : float
        Learning gain in ``(0, 1]`` (1: the whole in-band error, as the model predicts it, in one trial).

    Returns
    -------
    ndarray, shape (n,)
        The next input (um).

    Raises
    ------
    ModelError
        For arrays of different shapes, empty or not 1-D, a value that is not finite (naming the
        array, the index and the value), a gain outside ``(0, 1]``, or a band beyond Nyquist.
    """
    u = np.asarray(u, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    if u.ndim != 1 or u.shape != e.shape or u.size < 2:
        raise ModelError(f"ilc_update: u and e must be 1-D of equal length >= 2, got shapes {u.shape} and {e.shape}")
    for name, x in (("u", u), ("e", e)):
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise ModelError(f"ilc_update: {name}[{int(bad[0])}] = {x[bad[0]]!r} must be finite "
                             f"({bad.size} non-finite values)")
    g = float(gain)
    if not (math.isfinite(g) and 0.0 < g <= 1.0):
        raise ModelError(f"ilc_update: gain = {gain!r} is outside (0, 1]")
    fs = chain.sample_rate_hz
    if not float(band[1]) <= fs / 2.0:
        raise ModelError(f"ilc_update: band's stop edge {band[1]!r} Hz is above the Nyquist frequency {fs / 2.0:g} Hz")
    n = u.size
    big = sfft.next_fast_len(2 * n, real=True)
    ext = np.concatenate([e, e[::-1], np.full(big - 2 * n, e[0])])
    f = sfft.rfftfreq(big, 1.0 / fs)
    q = learning_filter(f, band)
    inside = q > 0.0
    h = np.zeros(f.shape, np.complex128)
    h[inside] = q[inside] / chain.response(f[inside])
    du = sfft.irfft(sfft.rfft(ext) * h, big)[:n]
    return u + g * du


def error_percent(e, span_um: float) -> tuple[float, float]:
    """``(rms, max |e|)`` of an error in % of ``span_um`` (a path's range).

    Raises
    ------
    ModelError
        For an empty or non-finite error or a span that is not finite and > 0.
    """
    e = np.asarray(e, dtype=np.float64)
    s = float(span_um)
    if e.size == 0 or not np.all(np.isfinite(e)):
        raise ModelError(f"error_percent: the error must be non-empty and finite ({e.size} samples)")
    if not (math.isfinite(s) and s > 0.0):
        raise ModelError(f"error_percent: span_um = {span_um!r} must be finite and > 0")
    return 100.0 * float(np.sqrt(np.mean(e * e))) / s, 100.0 * float(np.max(np.abs(e))) / s
