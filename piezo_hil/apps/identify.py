"""Identify a complete :class:`~piezo_hil.modelfile.CompensationModel` from two recordings.

The paper's procedure: a 40 V, 1 Hz sine gives the static hysteresis (PI model,
15 operators), a voltage step gives the dynamics (omega_n, zeta). Beyond the paper
(issue 11): the same sine gives the asymmetric PI (``asymmetric=True``), and the same
step, held long enough, gives the creep (``creep_hold``). Used by the demo, by
``tools/make_sim_model.py`` and by ``piezo-hil calibrate``: the same code whether the
recordings come from the simulator or from a rig.
"""

from __future__ import annotations

import math

import numpy as np

from piezo_hil.numerics.creep import creep_inverse_run
from piezo_hil.numerics.creep_identify import identify_creep
from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.numerics.dynamics import identify_second_order
from piezo_hil.errors import ModelError
from piezo_hil.numerics.gpi import identify_asymmetric_pi
from piezo_hil.numerics.hysteresis import hysteresis_percent
from piezo_hil.numerics.hysteresis import identify_pi
from piezo_hil.numerics.lag_refit import refit_through_hysteresis
from piezo_hil.numerics.pi_identify import THRESHOLD_EXPONENT
from piezo_hil.edges.modelfile import CompensationModel

__all__ = ["sine_drive", "step_drive", "identify_model", "creep_settle_s", "amplifier_lagged",
           "CREEP_HORIZON_S"]

_ASYM_FIT_SAMPLES = 4000
CREEP_HORIZON_S = 60.0
"""The hold the creep model must predict (s): issue 11's drift target."""


def sine_drive(amplitude_v: float, frequency_hz: float, cycles: float, sample_rate_hz: float,
               offset_v: float = 0.0) -> np.ndarray:
    """The identification sine ``offset + A sin(2 pi f t)``, starting at the offset (zero state).

    Returns
    -------
    ndarray
        ``round(cycles * fs / f)`` samples of voltage (V).
    """
    n = int(round(cycles * sample_rate_hz / frequency_hz))
    t = np.arange(n) / sample_rate_hz
    return offset_v + amplitude_v * np.sin(2.0 * np.pi * frequency_hz * t)


def step_drive(step_v: float, duration_s: float, sample_rate_hz: float, pre_s: float = 0.0) -> np.ndarray:
    """A voltage step of ``step_v`` after ``pre_s`` seconds at 0 V, ``duration_s`` long in total."""
    n = int(round(duration_s * sample_rate_hz))
    u = np.zeros(n)
    u[int(round(pre_s * sample_rate_hz)):] = step_v
    return u


def amplifier_lagged(u: np.ndarray, tau_s: float, dt_s: float) -> np.ndarray:
    """``u`` through a first-order lag ``tau_s`` from rest, sampled as the actuator sees it.

    Exact for a zero-order-hold input: ``v[k+1] = a v[k] + (1 - a) u[k]``, ``a = exp(-dt / tau)``,
    ``v[0] = 0`` (sample ``k`` is the value at ``t_k``, before ``u[k]`` acts).
    """
    from scipy.signal import lfilter

    u = np.asarray(u, dtype=float)
    if not tau_s > 0:
        return u.copy()
    a = math.exp(-dt_s / tau_s)
    return lfilter([0.0, 1.0 - a], [1.0, -a], u)


def _filled(y: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``y`` with its non-finite samples linearly interpolated (a recursive filter must not see NaN)."""
    if ok.all():
        return y
    k = np.arange(y.shape[0])
    return np.interp(k, k[ok], y[ok])


def _hysteresis(u_sine, y_static, ok, lag_s: float, dt: float, asymmetric: bool, n_operators: int, degree: int,
                p: float):
    """``(asym, pi, u_fit)``: the classical PI on ``u_sine``, or the asymmetric PI on it through the lag."""
    if not asymmetric:
        return None, identify_pi(u_sine[ok], y_static[ok], n_operators=n_operators, threshold_exponent=p), u_sine
    # the actuator sees the voltage through the amplifier's lag: 0.4 ms at 1 Hz / 40 V is 0.1 V
    # of apparent loop width, which a static model fitted to u would add to its hysteresis
    u_fit = amplifier_lagged(u_sine, lag_s, dt)
    # every 10th sample of a 20 kHz sine is still a fine path for the play operators (they
    # depend on the extrema) and makes the constrained fit ten times cheaper
    keep = np.flatnonzero(ok)[::max(1, int(ok.sum()) // _ASYM_FIT_SAMPLES)]
    asym = identify_asymmetric_pi(u_fit[keep], y_static[keep], n_operators=n_operators, degree=degree,
                                  threshold_exponent=p)
    return asym, asym.pi, u_fit


def creep_settle_s(omega_n: float, zeta: float) -> float:
    """When a step's oscillation has decayed (envelope ``exp(-8)``, 0.03 %), at least 50 ms (s)."""
    return max(0.05, 8.0 / max(zeta * omega_n, 1e-9))


def identify_model(u_sine: np.ndarray, y_sine: np.ndarray, t_step: np.ndarray, y_step: np.ndarray,
                   *, u_step: np.ndarray, n_operators: int = 15, provenance: dict | None = None, asymmetric: bool = False,
                   degree: int = 3, creep_hold: tuple | None = None,
                   creep_horizon_s: float = CREEP_HORIZON_S,
                   threshold_exponent: float = THRESHOLD_EXPONENT) -> CompensationModel:
    """Identify the PI model from a sine sweep and the dynamics from a step response.

    Parameters
    ----------
    u_sine, y_sine : ndarray
        Voltage (V) and measured deflection (um) of the identification sine, starting from rest.
    t_step, y_step : ndarray
        Time (s, zero at the step) and deflection (um) of the step response.
    u_step : ndarray
        The step's voltage (V), sample for sample with ``y_step`` (``u_step[k]`` acts from sample
        ``k + 1``; ``y_step[0]`` is the rest): the mode and the amplifier lag are refitted through
        the identified hysteresis (:func:`~piezo_hil.numerics.lag_refit.refit_through_hysteresis`),
        as the linear fit takes the convex virgin curve for lag.
    n_operators : int
        Number of PI operators (the paper: 15).
    provenance : dict, optional
        Merged into the model's provenance record.
    asymmetric : bool
        Also fit the asymmetric PI ``y = P(Gamma[u])`` (output polynomial of ``degree``) on the
        sine; the model's ``pi`` is then its ``Gamma``.
    degree : int
        Degree of ``P``.
    creep_hold : (t, y, start_um), optional
        The step held at least ``creep_horizon_s / 6`` (s from the step, deflection in um, the
        deflection at rest before it): creep identified from the moment the identified dynamics
        have settled (:func:`creep_settle_s`) on.
    creep_horizon_s : float
        The hold the creep model must predict (s).
    threshold_exponent : float
        ``p`` of the PI thresholds ``r_i = A (i / n)^p`` (:func:`~piezo_hil.numerics.pi_identify.pi_thresholds`).

    Returns
    -------
    CompensationModel
        Dynamics with unit DC gain (the static gain lives in the PI model) and the amplifier lag,
        both refitted through the hysteresis (the linear fit in ``provenance["step"]``, the refit
        with its uncertainties in ``provenance["lag_refit"]``); ``asymmetric`` and ``creep`` when asked for (``creep`` None when the hold
        shows none).

    Raises
    ------
    ModelError
        A recording that supports no model (the identification's message), e.g. a step the
        refit through the hysteresis cannot support.
    """
    u_sine = np.asarray(u_sine, dtype=float)
    y_sine = np.asarray(y_sine, dtype=float)
    ok = np.isfinite(y_sine)
    if ok.sum() < 0.9 * len(y_sine):
        raise ModelError(f"y_sine: {np.count_nonzero(~ok)} of {len(y_sine)} samples are not finite (bound: 10 %)")
    t_step = np.asarray(t_step, float)
    y_step = np.asarray(y_step, float)
    dt = float(t_step[1] - t_step[0])
    fit = identify_second_order(t_step, y_step)
    creep = None
    creep_record = None
    if creep_hold is not None:
        t_hold, y_hold, start_um = creep_hold
        cfit = identify_creep(np.asarray(t_hold, float), np.asarray(y_hold, float),
                              settle_s=creep_settle_s(float(fit.omega_n), float(fit.zeta)),
                              start_um=float(start_um), horizon_s=float(creep_horizon_s))
        creep, creep_record = cfit.model, cfit.record()
    # the hysteresis is fitted to the static output: the sine's measurement with its creep removed
    # (the exact inverse of the identified elements, from rest), or 1 % creep at 1 s looks like
    # 0.15 % of extra loop width
    y_static = y_sine if creep is None else creep_inverse_run(_filled(y_sine, ok), dt, creep)
    asym, pi, u_fit = _hysteresis(u_sine, y_static, ok, float(fit.tau_s), dt, asymmetric, n_operators, degree,
                                  threshold_exponent)
    refit = refit_through_hysteresis(pi if asym is None else asym, u_step, y_step, 1.0 / dt, float(fit.omega_n),
                                     float(fit.zeta), float(fit.tau_s), linear_rms_um=float(fit.residual_rms))
    if asymmetric:  # the sine seen through the refitted lag
        asym, pi, u_fit = _hysteresis(u_sine, y_static, ok, refit.lag_s, dt, asymmetric, n_operators, degree,
                                  threshold_exponent)
    y_model = pi.run(u_fit) if asym is None else asym.run(u_fit)
    residual = y_static[ok] - y_model[ok]
    record = {
        "tool": "piezo_hil.identify.identify_model",
        "n_operators": int(n_operators),
        "threshold_exponent": float(threshold_exponent),
        "hysteresis_model": "classical PI" if asym is None else f"asymmetric PI, output polynomial degree {degree}",
        "sine": {"amplitude_v": float(np.ptp(u_sine) / 2), "samples": int(len(u_sine))},
        "pi_fit_rms_um": float(np.sqrt(np.mean(residual**2))),
        "pi_fit_max_um": float(np.max(np.abs(residual))),
        "hysteresis_percent_measured": float(hysteresis_percent(u_sine[ok], y_sine[ok])),
        "step": {"omega_n_rad_s": float(fit.omega_n), "zeta": float(fit.zeta), "gain_um": float(fit.gain),
                 "amplifier_lag_s": float(fit.tau_s), "method": fit.method,
                 "std": {"omega_n_rad_s": float(fit.omega_n_std), "zeta": float(fit.zeta_std),
                         "amplifier_lag_s": float(fit.tau_std_s)},
                 "residual_rms_um": float(fit.residual_rms)},
        "lag_refit": refit.record(),
    }
    if creep_record is not None:
        record["creep"] = creep_record
    record.update(provenance or {})
    return CompensationModel(
        pi=pi,
        dynamics=SecondOrder(refit.omega_n_rad_s, refit.zeta, 1.0),
        input_range_v=(float(u_sine.min()), float(u_sine.max())),
        output_range_um=(float(y_model.min()), float(y_model.max())),
        gain_um_per_v=float(np.ptp(y_sine[ok]) / np.ptp(u_sine[ok])),
        provenance=record,
        amplifier_lag_s=refit.lag_s,
        asymmetric=asym,
        creep=creep,
    )
