"""Turning an impulse sequence into integer sample delays and weights for the per-sample kernel.

The kernel is :mod:`piezo_hil.stages.shaper`; the sequences come from
:mod:`piezo_hil.numerics.shaping`.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaper_base import Shaper
from piezo_hil.numerics.shaper_base import check_mode as _check_mode

__all__ = ["discretize_shaper", "DISCRETIZE_METHODS", "MAX_DELAY_SAMPLES"]

DISCRETIZE_METHODS = ("vector", "linear", "nearest")

MAX_DELAY_SAMPLES = 1 << 24
"""Largest tap delay :func:`discretize_shaper` produces (samples; 14 min at 20 kHz): far below
the range where float64 sample positions stop being exact integers and int64 casts overflow."""


def discretize_shaper(
    shaper: Shaper,
    sample_rate_hz: float,
    method: str = "vector",
    *,
    omega_n: float | None = None,
    zeta: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Integer sample delays and weights realising ``shaper`` at a sample rate.

    An impulse at ``p = t * fs`` samples with ``k <= p < k+1`` is split between samples ``k``
    and ``k+1`` (an impulse within 1e-9 of a sample is not split):

    - ``"linear"``: weights ``A (1 - tau)`` and ``A tau``, ``tau = p - k``. Keeps the sum
      exactly; leaves a residual of order ``(omega_d / fs)^2`` (0.3 % for ZV at 10 kHz).
    - ``"vector"`` (default, exact): Murphy-Watanabe split. With
      ``z = exp((zeta omega_n + j omega_d) / fs)`` the two weights solve
      ``a + b z = A z^tau``, so each impulse keeps its vibration vector on the design mode;
      that alone raises the sum by ``O((omega_d/fs)^2)``, so a minimum-norm correction on
      all taps then restores ``sum = 1`` while keeping the total vector
      ``sum_k w_k z^(d_k)`` equal to the continuous shaper's. The residual vibration of
      the result at the design mode is that of the continuous shaper (zero for ZV/ZVD/...).
    - ``"nearest"``: rounds each time to the nearest sample (for comparison only: leaves
      2.4 % with ZV at 10 kHz, 3.5 % with ZVD at 20 kHz).

    Equal delays are merged; weights sum to 1.

    Parameters
    ----------
    shaper : Shaper
    sample_rate_hz : float
        Sample rate in Hz; ``"vector"`` needs at least 4 samples per damped period.
    method : {"vector", "linear", "nearest"}
    omega_n, zeta : float, optional
        Design mode for ``"vector"`` (rad/s, damping ratio); default the shaper's.

    Returns
    -------
    delays : ndarray of int64, shape (m,)
        Strictly increasing sample delays, ``delays[0] == 0``, at most :data:`MAX_DELAY_SAMPLES` + 1.
    weights : ndarray of float64, shape (m,)
        Tap weights, summing to 1.

    Raises
    ------
    ModelError
        For an unknown method, a bad sample rate, a shaper lasting more than
        :data:`MAX_DELAY_SAMPLES` samples, or (``"vector"``) an unknown or unsampled design mode.
    """
    if method not in DISCRETIZE_METHODS:
        raise ModelError(f"method = {method!r}; valid methods: {', '.join(DISCRETIZE_METHODS)}")
    fs = sample_rate_hz
    if not isinstance(fs, (int, float, np.number)) or not math.isfinite(fs) or fs <= 0:
        raise ModelError(f"sample_rate_hz = {fs!r} Hz must be a finite value > 0")
    fs = float(fs)
    amps = np.asarray(shaper.amplitudes, dtype=float)
    pos = np.asarray(shaper.times, dtype=float) * fs
    # checked before any cast to int: a huge float casts to INT64_MIN, a negative delay
    # that would index outside any buffer
    if not (np.all(np.isfinite(pos)) and pos[-1] <= MAX_DELAY_SAMPLES):
        raise ModelError(
            f"shaper {shaper.name!r}: duration {shaper.duration!r} s is {pos[-1]!r} samples at {fs!r} Hz, "
            f"more than {MAX_DELAY_SAMPLES} samples"
        )
    if method == "nearest":
        return _merge(np.rint(pos).astype(np.int64), amps)

    k = np.floor(pos)
    tau = pos - k
    snap_up = tau > 1.0 - 1e-9
    k[snap_up] += 1.0
    tau[snap_up | (tau < 1e-9)] = 0.0
    k = k.astype(np.int64)
    split = tau > 0.0
    if method == "linear":
        lo, hi = amps * (1.0 - tau), amps * tau
        return _merge(np.concatenate((k, k[split] + 1)), np.concatenate((lo, hi[split])))

    omega_n = shaper.omega_n if omega_n is None else omega_n
    zeta = shaper.zeta if zeta is None else zeta
    if omega_n is None or zeta is None:
        raise ModelError(
            f"method 'vector' needs the design mode of shaper {shaper.name!r}: pass omega_n "
            "and zeta, or build the shaper with shaper() or zv_family()"
        )
    _check_mode(omega_n, zeta, 1.0, False, "discretize_shaper")
    s = complex(zeta * omega_n, omega_n * math.sqrt(1.0 - zeta * zeta)) / fs
    theta = s.imag
    if theta >= math.pi / 2:
        raise ModelError(
            f"sample_rate_hz = {fs!r} Hz is below the minimum {4 * s.imag * fs / (2 * math.pi):.6g}"
            " Hz (4 samples per damped period) for method 'vector'"
        )
    rho = math.exp(s.real)
    lo = amps * rho**tau * np.sin((1.0 - tau) * theta) / math.sin(theta)
    hi = amps * rho ** (tau - 1.0) * np.sin(tau * theta) / math.sin(theta)
    lo[~split], hi[~split] = amps[~split], 0.0
    delays, weights = _merge(np.concatenate((k, k[split] + 1)), np.concatenate((lo, hi[split])))
    # Restore sum 1 with the smallest change that leaves the design-mode vector untouched.
    zd = np.exp(s * delays)
    target = complex(np.sum(amps * np.exp(s * pos)))
    m = np.vstack((np.ones_like(weights), zd.real, zd.imag))
    got = complex(np.sum(weights * zd))
    rhs = np.array([1.0 - weights.sum(), target.real - got.real, target.imag - got.imag])
    weights = weights + np.linalg.lstsq(m, rhs, rcond=None)[0]
    return delays, weights / weights.sum()


def _merge(delays: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uniq, inverse = np.unique(delays, return_inverse=True)
    merged = np.zeros(uniq.shape, dtype=float)
    np.add.at(merged, inverse, weights)
    keep = merged != 0.0
    keep[0] = True
    return uniq[keep].astype(np.int64), merged[keep] / merged[keep].sum()
