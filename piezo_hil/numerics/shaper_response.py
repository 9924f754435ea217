"""Evaluating an impulse sequence on a mode: residual vibration, sensitivity, robustness band.

Residual vibration of a sequence ``(A_i, t_i)`` on a mode ``(omega, zeta)`` is defined in
:mod:`piezo_hil.numerics.shaping`; all functions here are pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaper_base import Shaper

__all__ = ["residual_vibration", "sensitivity", "RobustnessBand", "robustness_band"]


def residual_vibration(amplitudes, times, omega, zeta: float):
    """Residual-vibration ratio of an impulse sequence on a mode.

    ``V = exp(-zeta*omega*t_N) |sum_i A_i exp(zeta*omega*t_i) exp(j*omega_d*t_i)|``,
    evaluated as ``|sum_i A_i exp((zeta*omega + j*omega_d)(t_i - t_N))|`` to avoid overflow.

    Parameters
    ----------
    amplitudes, times : array_like, shape (n,)
        Impulse amplitudes and times in s.
    omega : float or array_like
        Natural frequency (or frequencies) of the mode in rad/s, >= 0.
    zeta : float
        Damping ratio of the mode, in [0, 1).

    Returns
    -------
    float or ndarray
        V, same shape as ``omega``. 1 for a single impulse; 0 for a perfect cancellation.
    """
    a = np.asarray(amplitudes, dtype=float)
    t = np.asarray(times, dtype=float)
    if a.ndim != 1 or a.shape != t.shape or a.size == 0:
        raise ModelError(f"amplitudes {a.shape} and times {t.shape} must be equal non-empty (n,)")
    if not math.isfinite(zeta) or not 0.0 <= zeta < 1.0:
        raise ModelError(f"zeta = {zeta!r} is outside [0, 1)")
    w = np.asarray(omega, dtype=float)
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ModelError(f"omega must be finite and >= 0 rad/s, got {omega!r}")
    s = complex(zeta, math.sqrt(1.0 - zeta * zeta))
    phase = np.multiply.outer(w, (t - t[-1])) * s
    v = np.abs(np.exp(phase) @ a)
    return float(v) if w.ndim == 0 else v


def sensitivity(shaper: Shaper, omega_n: float, zeta: float, ratios) -> np.ndarray:
    """Residual vibration of ``shaper`` on modes ``omega = ratios * omega_n``.

    Parameters
    ----------
    shaper : Shaper
    omega_n : float
        Reference frequency in rad/s (usually the design ``shaper.omega_n``). Pass 1.0 to
        give absolute frequencies in rad/s as ``ratios``.
    zeta : float
        Damping ratio of the actual mode.
    ratios : array_like
        Frequency ratios ``omega / omega_n``.

    Returns
    -------
    ndarray
        V at each ratio (the classic sensitivity curve).
    """
    r = np.atleast_1d(np.asarray(ratios, dtype=float))
    return residual_vibration(shaper.amplitudes, shaper.times, r * float(omega_n), zeta)


@dataclass(frozen=True)
class RobustnessBand:
    """Frequency band around the design point where ``V <= tolerance``.

    Attributes
    ----------
    low, high : float
        Band edges as ratios ``omega / omega_n``.
    tolerance : float
        The vibration tolerance used.
    """

    low: float
    high: float
    tolerance: float

    @property
    def width(self) -> float:
        """``high - low`` (ratio)."""
        return self.high - self.low

    @property
    def minus_percent(self) -> float:
        """How far below the design frequency the band reaches, in %."""
        return 100.0 * (1.0 - self.low)

    @property
    def plus_percent(self) -> float:
        """How far above the design frequency the band reaches, in %."""
        return 100.0 * (self.high - 1.0)


def robustness_band(
    shaper: Shaper,
    omega_n: float | None = None,
    zeta: float | None = None,
    tolerance: float = 0.05,
    *,
    r_max: float = 3.0,
    rtol: float = 5e-3,
) -> RobustnessBand:
    """The band of frequency ratios around 1 on which the residual vibration stays low.

    The band is the connected interval containing ``omega / omega_n = 1`` on which
    ``V <= tolerance * (1 + rtol)``. The slack lets a hump that touches the tolerance count
    as inside: a damped EI design meets ``V = tolerance`` at the design point, and its hump
    peaks marginally beside it (4e-5 relative at zeta = 0.03, 2e-3 at 0.15). It moves a band
    edge by a negligible ``tolerance * rtol / |dV/dr|`` (0.02 % for ZV). Found on a grid of
    step 1e-4, then refined by root finding.

    Parameters
    ----------
    shaper : Shaper
    omega_n, zeta : float, optional
        Reference frequency (rad/s) and the mode damping; default the shaper's design mode.
    tolerance : float
        Vibration tolerance (fraction), in (0, 1).
    r_max : float
        Highest ratio searched.
    rtol : float
        Relative slack on the tolerance.

    Returns
    -------
    RobustnessBand

    Raises
    ------
    ModelError
        If the design mode is unknown, ``V`` at the design point exceeds the tolerance, or
        the band reaches ``r_max``.
    """
    omega_n = shaper.omega_n if omega_n is None else omega_n
    zeta = shaper.zeta if zeta is None else zeta
    if omega_n is None or zeta is None:
        raise ModelError(f"shaper {shaper.name!r} has no design mode: pass omega_n and zeta")
    if not 0.0 < tolerance < 1.0:
        raise ModelError(f"tolerance = {tolerance!r} is outside (0, 1)")
    limit = tolerance * (1.0 + rtol)
    v1 = float(sensitivity(shaper, omega_n, zeta, [1.0])[0])
    if v1 > limit:
        raise ModelError(
            f"shaper {shaper.name!r}: V = {v1:.4g} at the design point exceeds "
            f"tolerance = {tolerance!r}; no band"
        )

    def excess(r: float) -> float:
        return float(sensitivity(shaper, omega_n, zeta, [r])[0]) - limit

    step = 1e-4
    edges = []
    for grid in (np.arange(1.0, 1e-3, -step), np.arange(1.0, r_max, step)):
        outside = np.nonzero(sensitivity(shaper, omega_n, zeta, grid) > limit)[0]
        if outside.size == 0:
            raise ModelError(f"band reaches the search limit ({grid[-1]:.4g}); raise r_max")
        k = outside[0]
        edges.append(brentq(excess, grid[k - 1], grid[k], xtol=1e-12))
    return RobustnessBand(min(edges), max(edges), float(tolerance))
