"""Sensitivity curves of a shaper: residual vibration against the mode's frequency and damping.

:func:`sensitivity_curves` evaluates the residual-vibration ratio
(:func:`piezo_hil.numerics.shaping.residual_vibration`) of a shaper on modes away from its
design: ``omega / omega_n`` at the design damping, and ``zeta / zeta_design`` at the design
frequency. :func:`residual_from_response` measures the same ratio on a step response (recorded
or simulated), from the oscillation left after the shaper's last impulse, so a curve can be
checked against a rig or a simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_hil.errors import ModelError
from piezo_hil.numerics.records import as_record
from piezo_hil.numerics.shaping import Shaper, residual_vibration

__all__ = ["SensitivityCurves", "sensitivity_curves", "residual_from_response"]


@dataclass(frozen=True)
class SensitivityCurves:
    """A shaper's residual vibration around its design mode.

    Attributes
    ----------
    name : str
        The shaper's name.
    ratios : ndarray
        ``omega / omega_n`` of the frequency curve.
    vs_omega : ndarray
        Residual-vibration ratio at each ratio (design damping).
    factors : ndarray
        ``zeta / zeta_design`` of the damping curve.
    vs_zeta : ndarray
        Residual-vibration ratio at each factor (design frequency).
    """

    name: str
    ratios: np.ndarray
    vs_omega: np.ndarray
    factors: np.ndarray
    vs_zeta: np.ndarray

    def band(self, tolerance: float) -> tuple[float, float]:
        """The interval of ratios around 1 on which ``vs_omega <= tolerance`` (grid resolution).

        Raises
        ------
        ModelError
            If the curve exceeds the tolerance at the grid point nearest 1.
        """
        i = int(np.argmin(np.abs(self.ratios - 1.0)))
        if self.vs_omega[i] > tolerance:
            raise ModelError(f"{self.name}: V = {self.vs_omega[i]:.4g} at omega / omega_n = "
                             f"{self.ratios[i]:.4g} exceeds tolerance = {tolerance!r}")
        lo = i
        while lo > 0 and self.vs_omega[lo - 1] <= tolerance:
            lo -= 1
        hi = i
        while hi < self.ratios.size - 1 and self.vs_omega[hi + 1] <= tolerance:
            hi += 1
        return float(self.ratios[lo]), float(self.ratios[hi])


def sensitivity_curves(shaper: Shaper, ratios=None, factors=None) -> SensitivityCurves:
    """Residual vibration of ``shaper`` against ``omega / omega_n`` and against ``zeta / zeta``.

    Parameters
    ----------
    shaper : Shaper
        With its design mode (``omega_n``, ``zeta``), as every registry shaper has.
    ratios : array_like, optional
        Frequency ratios (default 0.5 to 1.5, 1001 points).
    factors : array_like, optional
        Damping factors (default 0.1 to 10, 201 points, geometric); ``factors * zeta`` must stay
        below 1.

    Returns
    -------
    SensitivityCurves

    Raises
    ------
    ModelError
        For a shaper without its design mode, or a damping outside [0, 1).

    Examples
    --------
    >>> from piezo_hil.numerics.shaping import shaper
    >>> c = sensitivity_curves(shaper("zv", 3092.0, 0.029), ratios=[1.0, 1.1])
    >>> [round(float(v), 3) for v in c.vs_omega]
    [0.0, 0.149]
    """
    if shaper.omega_n is None or shaper.zeta is None:
        raise ModelError(f"shaper {shaper.name!r} has no design mode (omega_n, zeta)")
    r = np.asarray(np.linspace(0.5, 1.5, 1001) if ratios is None else ratios, dtype=float)
    f = np.asarray(np.geomspace(0.1, 10.0, 201) if factors is None else factors, dtype=float)
    wn, zeta = float(shaper.omega_n), float(shaper.zeta)
    a, t = shaper.amplitudes, shaper.times
    vs_omega = np.atleast_1d(residual_vibration(a, t, r * wn, zeta))
    vs_zeta = np.array([residual_vibration(a, t, wn, float(zeta * x)) for x in f])
    return SensitivityCurves(shaper.name, r, vs_omega, f, vs_zeta)


def residual_from_response(t, y, after_s: float, omega_n: float, zeta: float, lag_s: float = 0.0,
                           final: float = 1.0) -> float:
    """Residual-vibration ratio measured on a shaped unit-step response.

    After ``after_s`` (the shaper's last impulse) the response of ``D(s) / (tau s + 1)`` is
    ``final + c exp(-t / tau) + exp(-zeta omega_n t) (a cos omega_d t + b sin omega_d t)``; the
    mode's amplitude ``hypot(a, b)`` is fitted by linear least squares over the rest of the record
    and divided by that of an unshaped step of the same plant at its start, which is the ratio
    ``V`` of the residual-vibration formula whatever the lag.

    Parameters
    ----------
    t, y : array_like, shape (n,)
        The response (s, output units per unit step), the step at ``t = 0``.
    after_s : float
        From when the input is constant (s).
    omega_n, zeta : float
        The plant's mode (rad/s, ``0 <= zeta < 1``).
    lag_s : float
        The plant's first-order lag in front of the mode (s, 0: none).
    final : float
        The final value (the step's size).

    Returns
    -------
    float
        ``V``, 0 for a perfect cancellation, 1 for an unshaped step.

    Raises
    ------
    ModelError
        For a record with fewer than 8 samples after ``after_s``, or a bad mode.
    """
    t, y = as_record(t, y, 8)
    if not (math.isfinite(omega_n) and omega_n > 0 and math.isfinite(zeta) and 0 <= zeta < 1):
        raise ModelError(f"omega_n = {omega_n!r} rad/s must be > 0 and zeta = {zeta!r} in [0, 1)")
    keep = t >= after_s
    if np.count_nonzero(keep) < 8:
        raise ModelError(f"after_s = {after_s!r} s leaves {np.count_nonzero(keep)} samples; at least 8 needed")
    tt = t[keep] - after_s
    sigma, wd = zeta * omega_n, omega_n * math.sqrt(1.0 - zeta * zeta)
    env = np.exp(-sigma * tt)
    basis = [env * np.cos(wd * tt), env * np.sin(wd * tt)]
    if lag_s > 0:
        basis.append(np.exp(-tt / lag_s))
    coef = np.linalg.lstsq(np.column_stack(basis), y[keep] - final, rcond=None)[0]
    # an unshaped unit step leaves the mode amplitude 2 |c| at t = 0, c the residue of G(s)/s at
    # s1; the shaped one 2 |c| V at the last impulse: the formula's V (relative to a step at 0)
    s1 = complex(-sigma, wd)
    unshaped = abs(omega_n * omega_n / (1j * wd * s1 * (lag_s * s1 + 1.0)))
    return float(math.hypot(coef[0], coef[1]) / unshaped)
