"""Preview for known references: the input that makes the linear chain follow a reference in time.

A sine or an uploaded trajectory is known ahead, so the reference generator can emit
``r_pre`` such that the chain's linear path ``G = S P`` maps it onto the reference itself,
not onto a delayed, attenuated copy. Here:

- ``S(z) = sum_k w_k z^-d_k``, the active shaper's taps (known exactly: the stage's delays and
  weights);
- ``P(z)`` the zero-order-hold discretisation of the amplifier's first-order lag and the
  second-order mode, ``omega_n^2 / ((tau s + 1)(s^2 + 2 zeta omega_n s + omega_n^2))``: a
  voltage held over ``[t_k, t_k+1)`` acts on the deflection sampled from ``t_k+1`` on, as on
  the rig and the simulator. The PI inverse cancels the hysteresis (static, unit gain), so
  ``P(1) = S(1) = 1``.

Preview inverts ``G`` only where that is safe (:func:`preview_band`): below half the mode's
frequency and where ``|G| >= MIN_CHAIN_GAIN``, so model error near the resonance or a
shaper's notch is never amplified more than ``1 / MIN_CHAIN_GAIN`` times. A sine is inverted
at its one frequency (:meth:`LinearChain.response`); a trajectory in the frequency domain with
a raised-cosine roll-off across the band's edge (:func:`invert_path`: zero-phase, so the
tracked path is the reference low-passed, with no delay).

Numpy and scipy only; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import fft as sfft
from scipy import signal

from piezo_hil.errors import ModelError

__all__ = [
    "LinearChain",
    "MIN_CHAIN_GAIN",
    "BAND_FRACTION_OF_MODE",
    "preview_band",
    "smoothstep",
    "invert_path",
    "path_margin_samples",
]

MIN_CHAIN_GAIN = 0.5
"""Preview inverts the chain only where ``|S P| >= 0.5``: the pre-compensation never amplifies
a frequency (and the model's error at it) more than twice."""

BAND_FRACTION_OF_MODE = 0.5
"""Preview stops at half the mode's undamped frequency, where ``|D|`` is 1.33 and a 10 % error
in ``omega_n`` changes it by 8 % (at 0.9 of the mode: by 60 %)."""


@dataclass(frozen=True, eq=False)
class LinearChain:
    """The linear path from the reference generator to the deflection: shaper, lag, mode.

    Parameters
    ----------
    omega_n_rad_s, zeta : float
        The model's mode (rad/s; damping ratio in ``[0, 1)``).
    lag_s : float
        The amplifier's first-order time constant (s); 0 for none.
    sample_rate_hz : float
        Loop rate (Hz).
    delays, weights : array_like
        The shaper's taps (integer samples, strictly increasing; weights summing to 1).

    Raises
    ------
    ModelError
        For a non-finite or out-of-range parameter, or taps that do not match.

    Examples
    --------
    >>> ch = LinearChain(3092.0, 0.029, 0.0, 20000.0, [0], [1.0])
    >>> abs(ch.response(1e-3)[0] - 1.0) < 1e-6
    True
    """

    omega_n_rad_s: float
    zeta: float
    lag_s: float
    sample_rate_hz: float
    delays: np.ndarray
    weights: np.ndarray
    _ba: tuple = field(init=False, repr=False)

    def __post_init__(self) -> None:
        wn, z, tau, fs = (float(x) for x in (self.omega_n_rad_s, self.zeta, self.lag_s, self.sample_rate_hz))
        if not (math.isfinite(wn) and wn > 0):
            raise ModelError(f"omega_n_rad_s = {self.omega_n_rad_s!r} must be finite and > 0")
        if not 0.0 <= z < 1.0:
            raise ModelError(f"zeta = {self.zeta!r} must be in [0, 1)")
        if not (math.isfinite(tau) and tau >= 0):
            raise ModelError(f"lag_s = {self.lag_s!r} s must be finite and >= 0")
        if not (math.isfinite(fs) and fs > 0):
            raise ModelError(f"sample_rate_hz = {self.sample_rate_hz!r} must be finite and > 0")
        d = np.asarray(self.delays, dtype=np.int64).ravel()
        w = np.asarray(self.weights, dtype=np.float64).ravel()
        if d.size == 0 or d.shape != w.shape or d[0] < 0 or np.any(np.diff(d) <= 0) or not np.all(np.isfinite(w)):
            raise ModelError(f"shaper taps: delays {d.tolist()[:8]} must be >= 0, strictly increasing and match "
                             f"{w.size} finite weights")
        den = np.polymul([tau, 1.0], [1.0, 2.0 * z * wn, wn * wn]) if tau > 0 else np.array([1.0, 2.0 * z * wn, wn * wn])
        b, a, _ = signal.cont2discrete(([wn * wn], den), 1.0 / fs, method="zoh")
        for name, value in (("omega_n_rad_s", wn), ("zeta", z), ("lag_s", tau), ("sample_rate_hz", fs)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "delays", d)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "_ba", (np.ravel(b), np.ravel(a)))

    def shaper_response(self, frequency_hz) -> np.ndarray:
        """``S(e^{j 2 pi f / fs})``, the shaper's taps alone (complex, 1-D like ``frequency_hz``)."""
        z1 = self._z1(frequency_hz)
        s = np.zeros(z1.shape, np.complex128)
        for d, w in zip(self.delays, self.weights):
            s += w * z1 ** int(d)
        return s

    def plant_response(self, frequency_hz) -> np.ndarray:
        """``P(e^{j 2 pi f / fs})``, the held lag and mode alone (complex, 1-D like ``frequency_hz``)."""
        z1 = self._z1(frequency_hz)
        b, a = self._ba  # descending powers of z, equal length: B(z)/A(z) = sum b_i z^-i / sum a_i z^-i
        return np.polyval(b[::-1], z1) / np.polyval(a[::-1], z1)

    def response(self, frequency_hz) -> np.ndarray:
        """``G = S P`` at each frequency (Hz): complex, 1-D like ``frequency_hz``."""
        return self.shaper_response(frequency_hz) * self.plant_response(frequency_hz)

    def _z1(self, frequency_hz) -> np.ndarray:
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=np.float64))
        return np.exp(-2j * np.pi * f / self.sample_rate_hz)

    def delay_s(self) -> float:
        """The chain's delay at low frequency (s): the shaper's mean delay, the lag, ``2 zeta / omega_n``
        and the hold's half sample, as the phase slope at a thousandth of the mode."""
        f0 = 1e-3 * self.omega_n_rad_s / (2.0 * math.pi)
        return float(-np.angle(self.response(f0)[0]) / (2.0 * math.pi * f0))

    @property
    def mode_hz(self) -> float:
        """The mode's undamped frequency (Hz)."""
        return self.omega_n_rad_s / (2.0 * math.pi)


def preview_band(chain: LinearChain, points: int = 2000) -> tuple[float, float]:
    """The band where preview inverts the chain: ``(pass_hz, stop_hz)``.

    ``stop_hz`` is the lower of :data:`BAND_FRACTION_OF_MODE` times the mode's frequency and
    the first frequency where ``|G|`` falls below :data:`MIN_CHAIN_GAIN` (scanned on ``points``
    frequencies); ``pass_hz = 0.75 stop_hz``. A sine may be previewed up to ``stop_hz``; a path's
    content is inverted fully up to ``pass_hz`` and rolled off to nothing at ``stop_hz``.
    """
    top = min(BAND_FRACTION_OF_MODE * chain.mode_hz, 0.45 * chain.sample_rate_hz)
    f = np.linspace(0.0, top, int(points) + 1)
    low = np.flatnonzero(np.abs(chain.response(f)) < MIN_CHAIN_GAIN)
    stop = float(f[low[0] - 1]) if low.size else top
    if not stop > 0:
        raise ModelError(f"the chain's gain is below {MIN_CHAIN_GAIN} at {f[1]:.4g} Hz already: no band to preview")
    return 0.75 * stop, stop


def smoothstep(x):
    """Quintic smoothstep ``x^3 (10 - 15 x + 6 x^2)`` of ``x`` clipped to ``[0, 1]``: 0 to 1 with
    zero first and second derivatives at both ends (a C2 ramp that does not kick a mode lasting
    a few of its periods)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def path_margin_samples(chain: LinearChain, band: tuple[float, float]) -> int:
    """Samples of hold before and after a path that its inversion needs: the chain's delay plus
    four times the roll-off's time scale ``1 / (stop - pass)`` (the zero-phase filter's spread)."""
    pass_hz, stop_hz = band
    spread = 4.0 / max(stop_hz - pass_hz, 1e-9)
    return int(math.ceil((max(chain.delay_s(), 0.0) + spread) * chain.sample_rate_hz))


def invert_path(path, chain: LinearChain, band: tuple[float, float], margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Non-causal inversion of a path sampled at the loop rate, within the band.

    The path is held ``margin`` samples before its start and after its end, extended evenly
    (so it is periodic without a jump), and divided by ``G`` in the frequency domain, times a
    roll-off that is 1 up to ``pass_hz`` and falls as a raised cosine to 0 at ``stop_hz``.
    A slow smoothstep correction then puts the ends exactly on the holds.

    Parameters
    ----------
    path : array_like, shape (m,)
        The reference at the loop rate (um).
    chain : LinearChain
    band : (float, float)
        ``(pass_hz, stop_hz)``, from :func:`preview_band`.
    margin : int
        Hold samples on each side (:func:`path_margin_samples`).

    Returns
    -------
    r_pre : ndarray, shape (margin + m + margin,)
        The pre-compensated reference: ``r_pre[0] == path[0]``, ``r_pre[-1] == path[-1]``; the
        chain maps it onto the path (low-passed) at samples ``margin .. margin + m``.
    shaped : ndarray, same shape
        ``S r_pre``: what the compensator receives (for the caller's bound checks).
    """
    p = np.asarray(path, dtype=np.float64).ravel()
    margin = int(margin)
    if p.size < 1 or margin < 0:
        raise ModelError(f"invert_path: need a non-empty path and margin >= 0, got {p.size} samples, margin {margin}")
    x = np.concatenate([np.full(margin, p[0]), p, np.full(margin, p[-1])])
    n = x.size
    big = sfft.next_fast_len(2 * n, real=True)
    ext = np.concatenate([x, x[::-1], np.full(big - 2 * n, x[0])])
    spec = sfft.rfft(ext)
    f = sfft.rfftfreq(big, 1.0 / chain.sample_rate_hz)
    pass_hz, stop_hz = band
    roll = np.where(f <= pass_hz, 1.0, 0.5 * (1.0 + np.cos(np.pi * np.clip((f - pass_hz) / (stop_hz - pass_hz), 0, 1))))
    inside = roll > 0
    p = chain.plant_response(f[inside])
    h = np.zeros(f.shape, np.complex128)
    h[inside] = roll[inside] / p  # what leaves the shaper: S r_pre = (roll / P) path
    shaped = sfft.irfft(spec * h, big)[:n]
    h[inside] /= chain.shaper_response(f[inside])
    r = sfft.irfft(spec * h, big)[:n]
    ramp = smoothstep(np.arange(n) / max(n - 1, 1))
    for arr in (r, shaped):
        arr += (x[0] - arr[0]) * (1.0 - ramp) + (x[-1] - arr[-1]) * ramp
    return r, shaped
