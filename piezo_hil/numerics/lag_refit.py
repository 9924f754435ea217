"""The mode and the amplifier lag fitted through the identified hysteresis (issues 11 and 12).

:func:`~piezo_hil.numerics.dynamics.identify_second_order` fits a *linear* lagged step,
``D(s) / (tau s + 1)``, to the voltage step's response. The step passes through the hysteresis,
whose virgin curve is convex (slope ``d (1 - alpha)`` at first, rising as the operators engage),
so the response starts slower than the lag alone makes it, and the linear fit takes that for lag:
0.483 ms on the simulator whose amplifier has 0.395 ms (+22 %). Preview inverts the lag, and a
22 % error in it is 3 % of range rms at 150 Hz (0.4 % with the right lag).

:func:`refit_through_hysteresis` fits the step in the physics' order instead: voltage -> lag ->
the identified hysteresis model -> ``D(s)`` -> deflection, by bounded least squares from the
linear fit, with standard uncertainties, or raises :class:`~piezo_hil.errors.ModelError` saying
why the record cannot support the result. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from piezo_hil.errors import ModelError

__all__ = ["LagRefit", "refit_through_hysteresis", "step_through_hysteresis", "MAX_LAG_S", "MAX_LAG_REL_STD"]

MAX_LAG_S = 0.02
"""The largest lag the refit searches (s)."""
MAX_LAG_REL_STD = 0.05
"""The refitted lag's standard uncertainty may be at most this fraction of it (or of a sample)."""
MAX_RESIDUAL_RATIO = 1.5
"""The refit's rms residual may exceed the linear fit's by at most this factor: the model must describe the step."""
_RMS_FLOOR_UM = 1e-3  # below any sensor's noise: a noiseless record's two fits both leave ~0


@dataclass(frozen=True)
class LagRefit:
    """The mode, lag and gain fitted through the hysteresis, their standard uncertainties (``*_std``,
    white residual assumed), and the fit's rms residual (um)."""

    omega_n_rad_s: float
    zeta: float
    lag_s: float
    gain: float
    omega_n_std_rad_s: float
    zeta_std: float
    lag_std_s: float
    gain_std: float
    residual_rms_um: float

    def record(self) -> dict:
        """JSON-ready, for a model's provenance."""
        return {"omega_n_rad_s": self.omega_n_rad_s, "zeta": self.zeta, "amplifier_lag_s": self.lag_s,
                "gain": self.gain, "residual_rms_um": self.residual_rms_um,
                "std": {"omega_n_rad_s": self.omega_n_std_rad_s, "zeta": self.zeta_std,
                        "amplifier_lag_s": self.lag_std_s, "gain": self.gain_std},
                "method": "least squares of voltage -> lag -> hysteresis model -> D(s) to the step"}


def _lagged(u: np.ndarray, fs: float, lag_s: float) -> np.ndarray:
    a = math.exp(-1.0 / (fs * lag_s)) if lag_s > 0 else 0.0
    return signal.lfilter([0.0, 1.0 - a], [1.0, -a], u)  # v[k] = a v[k-1] + (1 - a) u[k-1]


def _mode(q: np.ndarray, fs: float, omega_n_rad_s: float, zeta: float) -> np.ndarray:
    wn = omega_n_rad_s
    b, den, _ = signal.cont2discrete(([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), 1.0 / fs, method="foh")
    return signal.lfilter(np.ravel(b), np.ravel(den), q)


def step_through_hysteresis(hysteresis, u, sample_rate_hz: float, omega_n_rad_s: float, zeta: float, lag_s: float,
                            gain: float = 1.0) -> np.ndarray:
    """The deflection the model predicts for the voltage sequence ``u`` from rest (um).

    Parameters
    ----------
    hysteresis : PIModel or AsymmetricPIModel
        Anything with ``run(v) -> y`` from rest (voltage -> static deflection).
    u : ndarray, shape (n,)
        Voltage (V); ``u[k]`` is held over sample ``k`` and acts from sample ``k + 1`` on.
    sample_rate_hz, omega_n_rad_s, zeta, lag_s, gain : float
        The lag's output at sample ``k`` goes through ``hysteresis``; ``D(s)`` (unit DC gain, times
        ``gain``) follows it linearly between samples (first-order hold).
    """
    u = np.ascontiguousarray(u, dtype=np.float64)
    fs = float(sample_rate_hz)
    q = np.asarray(hysteresis.run(_lagged(u, fs, lag_s)), dtype=np.float64)
    return gain * _mode(q, fs, omega_n_rad_s, zeta)


def refit_through_hysteresis(hysteresis, u, y, sample_rate_hz: float, omega_n_rad_s: float, zeta: float,
                             lag_s: float, linear_rms_um: float | None = None) -> LagRefit:
    """Fit ``omega_n``, ``zeta``, the lag and a gain to a step response through the hysteresis model.

    Parameters
    ----------
    hysteresis : PIModel or AsymmetricPIModel
        The identified hysteresis (voltage -> static deflection), ``run(v)`` from rest.
    u, y : ndarray, shape (n,)
        The voltage sequence (V) from rest and the measured deflection (um), sample for sample
        (``u[k]`` acts from sample ``k + 1``: ``y[0]`` is the rest).
    sample_rate_hz : float
    omega_n_rad_s, zeta, lag_s : float
        The starting point (the linear fit's). The deflection at rest is fitted too.
    linear_rms_um : float, optional
        The linear fit's rms residual: the refit must fit the step about as well
        (:data:`MAX_RESIDUAL_RATIO`).

    Returns
    -------
    LagRefit

    Raises
    ------
    ModelError
        If the records differ in length or hold too few finite samples, the voltage never
        leaves 0 V, the fit does not converge, ends on a bound of ``omega_n`` (0.5..2 times the start),
        ``zeta`` (1e-4..0.99), the lag (at most :data:`MAX_LAG_S`) or the gain (0.5..2), leaves
        the lag uncertain by more than :data:`MAX_LAG_REL_STD`, or fits worse than the linear fit.
    """
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if u.shape != y.shape or u.ndim != 1:
        raise ModelError(f"u_step and y_step: need equal 1-D records, got shapes {u.shape} and {y.shape}")
    ok = np.isfinite(y)
    if ok.sum() < max(100, 0.9 * y.size):
        raise ModelError(f"y_step: {np.count_nonzero(~ok)} of {y.size} samples are not finite (bound: 10 %)")
    if not np.all(np.isfinite(u)) or not np.any(u != 0):
        raise ModelError(f"u_step: the voltage must be finite and leave the rest (0 V); largest |u| "
                         f"{np.max(np.abs(u)):g} V")
    fs = float(sample_rate_hz)
    cache: dict[float, np.ndarray] = {}  # the hysteresis depends on the lag alone: finite differences reuse it

    def residual(p):
        wn, z, tau, g, off = p
        q = cache.get(tau)
        if q is None:
            q = cache.setdefault(tau, np.asarray(hysteresis.run(_lagged(u, fs, tau)), dtype=np.float64))
        return (off + g * _mode(q, fs, wn, z) - y)[ok]

    # the fifth parameter: the deflection at rest (a remanence left by the history before the step)
    lo = np.array([0.5 * omega_n_rad_s, 1e-4, 0.0, 0.5, -np.inf])
    hi = np.array([2.0 * omega_n_rad_s, 0.99, MAX_LAG_S, 2.0, np.inf])
    p0 = np.clip(np.array([omega_n_rad_s, zeta, max(lag_s, 1e-6), 1.0, float(y[ok][0])]), lo, hi)
    scale = np.array([0.01 * omega_n_rad_s, 0.01, 1e-5, 0.01, 0.01])
    fit = optimize.least_squares(residual, p0, bounds=(lo, hi), x_scale=scale)
    if not fit.success:
        raise ModelError(f"the step's refit through the hysteresis did not converge: {fit.message}")
    x = fit.x
    names = ("omega_n", "zeta", "amplifier lag", "gain")
    for i, name in enumerate(names):
        at_lo = x[i] <= lo[i] + 1e-6 * scale[i] and i != 2  # a lag of 0 is a rig without one
        if at_lo or x[i] >= hi[i] - 1e-6 * scale[i]:
            raise ModelError(f"the step's refit through the hysteresis ends on a bound: {name} = {x[i]:.6g} "
                             f"(bounds [{lo[i]:.6g}, {hi[i]:.6g}]); the hysteresis model does not describe the step")
    res = fit.fun
    rms = float(np.sqrt(np.mean(res ** 2)))
    s2 = float(res @ res) / max(res.size - x.size, 1)
    std = np.sqrt(np.maximum(np.diag(s2 * np.linalg.pinv(fit.jac.T @ fit.jac)), 0.0))
    wn, z, tau, g = (float(v) for v in x[:4])
    bound = max(MAX_LAG_REL_STD * tau, MAX_LAG_REL_STD / fs)
    if std[2] > bound:
        raise ModelError(f"the step's refit leaves the amplifier lag uncertain: {1e3 * tau:.4f} ms +- "
                         f"{1e3 * std[2]:.4f} ms (bound: {1e3 * bound:.4f} ms, {100 * MAX_LAG_REL_STD:g} %)")
    if linear_rms_um is not None and rms > MAX_RESIDUAL_RATIO * max(float(linear_rms_um), _RMS_FLOOR_UM):
        raise ModelError(f"the step's refit through the hysteresis leaves {rms:.4g} um rms, the linear fit "
                         f"{linear_rms_um:.4g} um (bound: {MAX_RESIDUAL_RATIO:g} x): the hysteresis model does "
                         "not describe the step")
    return LagRefit(wn, z, tau, g, float(std[0]), float(std[1]), float(std[2]), float(std[3]), rms)
