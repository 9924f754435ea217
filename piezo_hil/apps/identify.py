"""Identify a complete :class:`~piezo_hil.modelfile.CompensationModel` from two recordings.

The paper's procedure: a 40 V, 1 Hz sine gives the static hysteresis (PI model,
15 operators), a voltage step gives the dynamics (omega_n, zeta). Used by the
demo, by ``tools/make_sim_model.py`` and by ``piezo-hil calibrate``: the same
code whether the recordings come from the simulator or from a rig.
"""

from __future__ import annotations

import numpy as np

from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.numerics.dynamics import identify_second_order
from piezo_hil.errors import ModelError
from piezo_hil.numerics.hysteresis import hysteresis_percent
from piezo_hil.numerics.hysteresis import identify_pi
from piezo_hil.edges.modelfile import CompensationModel

__all__ = ["sine_drive", "step_drive", "identify_model"]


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


def identify_model(u_sine: np.ndarray, y_sine: np.ndarray, t_step: np.ndarray, y_step: np.ndarray,
                   *, n_operators: int = 15, provenance: dict | None = None) -> CompensationModel:
    """Identify the PI model from a sine sweep and the dynamics from a step response.

    Parameters
    ----------
    u_sine, y_sine : ndarray
        Voltage (V) and measured deflection (um) of the identification sine, starting from rest.
    t_step, y_step : ndarray
        Time (s, zero at the step) and deflection (um) of the step response.
    n_operators : int
        Number of PI operators (the paper: 15).
    provenance : dict, optional
        Merged into the model's provenance record.

    Returns
    -------
    CompensationModel
        Dynamics with unit DC gain (the static gain lives in the PI model) and the identified
        amplifier lag.
    """
    u_sine = np.asarray(u_sine, dtype=float)
    y_sine = np.asarray(y_sine, dtype=float)
    ok = np.isfinite(y_sine)
    if ok.sum() < 0.9 * len(y_sine):
        raise ModelError(f"y_sine: {np.count_nonzero(~ok)} of {len(y_sine)} samples are not finite (bound: 10 %)")
    pi = identify_pi(u_sine[ok], y_sine[ok], n_operators=n_operators)
    fit = identify_second_order(np.asarray(t_step, float), np.asarray(y_step, float))
    y_model = pi.run(u_sine)
    residual = y_sine[ok] - y_model[ok]
    record = {
        "tool": "piezo_hil.identify.identify_model",
        "n_operators": int(n_operators),
        "sine": {"amplitude_v": float(np.ptp(u_sine) / 2), "samples": int(len(u_sine))},
        "pi_fit_rms_um": float(np.sqrt(np.mean(residual**2))),
        "pi_fit_max_um": float(np.max(np.abs(residual))),
        "hysteresis_percent_measured": float(hysteresis_percent(u_sine[ok], y_sine[ok])),
        "step": {"omega_n_rad_s": float(fit.omega_n), "zeta": float(fit.zeta), "gain_um": float(fit.gain),
                 "amplifier_lag_s": float(fit.tau_s), "method": fit.method,
                 "std": {"omega_n_rad_s": float(fit.omega_n_std), "zeta": float(fit.zeta_std),
                         "amplifier_lag_s": float(fit.tau_std_s)},
                 "residual_rms_um": float(fit.residual_rms)},
    }
    record.update(provenance or {})
    return CompensationModel(
        pi=pi,
        dynamics=SecondOrder(float(fit.omega_n), float(fit.zeta), 1.0),
        input_range_v=(float(u_sine.min()), float(u_sine.max())),
        output_range_um=(float(y_model.min()), float(y_model.max())),
        gain_um_per_v=float(np.ptp(y_sine[ok]) / np.ptp(u_sine[ok])),
        provenance=record,
        amplifier_lag_s=float(fit.tau_s),
    )
