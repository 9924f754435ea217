"""The mode and the amplifier lag refitted through the identified hysteresis (issue 12: preview needs the lag).

:func:`~piezo_hil.numerics.dynamics.identify_second_order` fits a *linear* lagged step,
``D(s) / (tau s + 1)``, to the voltage step's response. The step passes through the hysteresis,
whose virgin curve is convex (slope ``d (1 - alpha)`` at first, rising as the operators engage),
so the response starts slower than the lag alone makes it, and the linear fit takes that for lag:
0.483 ms on the simulator whose amplifier has 0.395 ms (+22 %). Preview inverts the lag, and a
22 % error in it is 3 % of range rms at 150 Hz (0.4 % with the right lag).

:func:`refit_through_hysteresis` fits the step with the physics' order instead: voltage -> lag ->
the identified PI model -> ``D(s)`` -> deflection, by least squares from the linear fit.
Off the loop (identification time), numpy/scipy and the PI stage's numba kernel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import optimize, signal

from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.stages import PIStage

__all__ = ["LagRefit", "refit_through_hysteresis", "step_through_hysteresis", "with_refitted_lag"]


@dataclass(frozen=True)
class LagRefit:
    """The mode and lag refitted through the hysteresis (units in the names), and the fit's rms residual (um)."""

    omega_n_rad_s: float
    zeta: float
    lag_s: float
    gain: float
    residual_rms_um: float


def step_through_hysteresis(pi, u, sample_rate_hz: float, omega_n_rad_s: float, zeta: float, lag_s: float,
                            gain: float = 1.0) -> np.ndarray:
    """The deflection the model predicts for the voltage sequence ``u`` from rest (um).

    ``u[k]`` is held over a sample; the lag's output at sample ``k`` (before ``u[k]`` acts) goes through
    the PI model; ``D(s)`` follows it linearly between samples (first-order hold).
    """
    u = np.ascontiguousarray(u, dtype=np.float64)
    fs = float(sample_rate_hz)
    a = math.exp(-1.0 / (fs * lag_s)) if lag_s > 0 else 0.0
    v = signal.lfilter([0.0, 1.0 - a], [1.0, -a], u)  # v[k] = a v[k-1] + (1 - a) u[k-1]
    q = np.empty_like(v)
    PIStage(pi).process(np.ascontiguousarray(v), q)
    wn = omega_n_rad_s
    b, den, _ = signal.cont2discrete(([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), 1.0 / fs, method="foh")
    return gain * signal.lfilter(np.ravel(b), np.ravel(den), q)


def refit_through_hysteresis(pi, u, y, sample_rate_hz: float, omega_n_rad_s: float, zeta: float, lag_s: float
                             ) -> LagRefit:
    """Refit ``omega_n``, ``zeta``, the lag and a gain to a step response through the PI model.

    Parameters
    ----------
    pi : PIModel
        The identified hysteresis (voltage -> static deflection).
    u, y : ndarray, shape (n,)
        The voltage sequence (V) from rest and the measured deflection (um), sample for sample.
    sample_rate_hz : float
    omega_n_rad_s, zeta, lag_s : float
        The starting point (the linear fit's).

    Returns
    -------
    LagRefit

    Raises
    ------
    ModelError
        If the records differ in length, hold too few finite samples, or the fit does not converge
        inside ``omega_n > 0``, ``0 < zeta < 1``, ``0 <= lag <= 20 ms``.
    """
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if u.shape != y.shape or u.ndim != 1:
        raise ModelError(f"u and y: need equal 1-D records, got shapes {u.shape} and {y.shape}")
    ok = np.isfinite(y)
    if ok.sum() < max(100, 0.9 * y.size):
        raise ModelError(f"y: {np.count_nonzero(~ok)} of {y.size} samples are not finite (bound: 10 %)")

    def residual(p):
        return (step_through_hysteresis(pi, u, sample_rate_hz, *p) - y)[ok]

    p0 = np.array([omega_n_rad_s, zeta, max(lag_s, 1e-6), 1.0])
    lo = np.array([0.5 * omega_n_rad_s, 1e-4, 0.0, 0.5])
    hi = np.array([2.0 * omega_n_rad_s, 0.99, 0.02, 2.0])
    fit = optimize.least_squares(residual, np.clip(p0, lo, hi), bounds=(lo, hi),
                                 x_scale=np.array([0.01 * omega_n_rad_s, 0.01, 1e-5, 0.01]))
    if not fit.success:
        raise ModelError(f"the refit through the hysteresis did not converge: {fit.message}")
    wn, z, tau, g = (float(x) for x in fit.x)
    return LagRefit(wn, z, tau, g, float(np.sqrt(np.mean(fit.fun ** 2))))


def with_refitted_lag(model: CompensationModel, u_step, y_step, sample_rate_hz: float) -> CompensationModel:
    """``model`` with its mode and lag refitted to the step through its PI model (:func:`refit_through_hysteresis`).

    ``u_step``, ``y_step``: the step's voltage and deflection from rest, sample for sample. The
    linear fit's values stay in ``provenance["step"]``; the refit is in ``provenance["lag_refit"]``.
    """
    dyn = model.dynamics
    fit = refit_through_hysteresis(model.pi, u_step, y_step, sample_rate_hz, float(dyn.omega_n), float(dyn.zeta),
                                   float(model.amplifier_lag_s or 0.0))
    record = {"omega_n_rad_s": fit.omega_n_rad_s, "zeta": fit.zeta, "amplifier_lag_s": fit.lag_s,
              "gain": fit.gain, "residual_rms_um": fit.residual_rms_um,
              "method": "least squares of voltage -> lag -> PI model -> D(s) to the step"}
    return replace(model, dynamics=SecondOrder(fit.omega_n_rad_s, fit.zeta, 1.0), amplifier_lag_s=fit.lag_s,
                   provenance={**model.provenance, "lag_refit": record})
