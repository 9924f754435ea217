"""Step-response metrics of a recorded or simulated response (Table I of the paper).

``t[0]`` is the step time: every time is measured from it. Crossing times (rise, settling)
are interpolated linearly between samples, so they are accurate to a fraction of the
sample period; the peak is the largest sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_hil.errors import ModelError
from piezo_hil.numerics.records import as_record

__all__ = ["StepMetrics", "step_metrics"]


@dataclass(frozen=True)
class StepMetrics:
    """Named step-response metrics (times in s from the step, values in output units).

    Attributes
    ----------
    overshoot_percent : float
        ``100 (peak - final) / (final - initial)``, 0 if the response never passes ``final``.
    settling_time_s : float
        Last time ``|y - final| > band |final - initial|``, interpolated to the band edge;
        0 if never outside the band, ``inf`` if still outside at the end of the record.
    rise_time_s : float
        10 % to 90 % of the step; ``nan`` if the record never reaches 90 %.
    peak : float
        Extreme sample in the direction of the step.
    peak_time_s : float
        Time of ``peak``.
    final, initial : float
        The values the metrics refer to.
    steady_state_error : float
        Mean of the tail minus ``final`` (0 by construction when ``final`` is estimated).
    residual_vibration : float
        Peak-to-peak of ``y`` over the tail, output units.
    band : float
        Settling band (fraction of the step).
    """

    overshoot_percent: float
    settling_time_s: float
    rise_time_s: float
    peak: float
    peak_time_s: float
    final: float
    initial: float
    steady_state_error: float
    residual_vibration: float
    band: float


def _first_crossing(t: np.ndarray, u: np.ndarray, level: float) -> float:
    """First time the normalised response ``u`` reaches ``level`` (interpolated)."""
    idx = np.nonzero(u >= level)[0]
    if idx.size == 0:
        return math.nan
    k = int(idx[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - u[k - 1]) * (t[k] - t[k - 1]) / (u[k] - u[k - 1]))


def step_metrics(t, y, final=None, band: float = 0.02, initial=None, *, tail: float = 0.1) -> StepMetrics:
    """Overshoot, settling, rise time and residual vibration of a step response.

    Works for steps up and down: everything is computed on ``(y - initial) / (final -
    initial)``.

    Parameters
    ----------
    t : array_like, shape (n,)
        Times in s, strictly increasing; ``t[0]`` is the step time.
    y : array_like, shape (n,)
        Response (e.g. deflection in um).
    final : float, optional
        Target value; default the mean of the tail (the last ``tail`` fraction of samples).
        Pass the commanded value to measure a steady-state error.
    band : float
        Settling band as a fraction of ``|final - initial|``, in (0, 1); default 2 %.
    initial : float, optional
        Value before the step; default ``y[0]``.
    tail : float
        Fraction of the record used for the default ``final``, the steady-state error and
        the residual vibration, in (0, 1].

    Returns
    -------
    StepMetrics

    Examples
    --------
    >>> t = np.linspace(0.0, 0.1, 2001)
    >>> y = 1 - np.exp(-500 * t)
    >>> m = step_metrics(t, y, final=1.0)
    >>> m.overshoot_percent, round(m.rise_time_s * 1e3, 2), round(m.settling_time_s * 1e3, 2)
    (0.0, 4.39, 7.82)
    """
    t, y = as_record(t, y, 2)
    if not 0.0 < band < 1.0:
        raise ModelError(f"band = {band!r} is outside (0, 1)")
    if not 0.0 < tail <= 1.0:
        raise ModelError(f"tail = {tail!r} is outside (0, 1]")
    n_tail = max(int(round(tail * y.size)), 1)
    y_tail = y[-n_tail:]
    y0 = float(y[0]) if initial is None else float(initial)
    yf = float(np.mean(y_tail)) if final is None else float(final)
    delta = yf - y0
    if not math.isfinite(delta) or delta == 0.0:
        raise ModelError(f"final = {yf!r} equals initial = {y0!r}: no step to measure")
    u = (y - y0) / delta  # 0 -> 1 whatever the direction
    tr = t - t[0]

    k_peak = int(np.argmax(u))
    overshoot = max(0.0, 100.0 * (u[k_peak] - 1.0))

    outside = np.nonzero(np.abs(u - 1.0) > band)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == u.size - 1:
        settling = math.inf
    else:
        k = int(outside[-1])
        # Interpolate where |u - 1| comes back to the band between samples k and k+1.
        edge = 1.0 + band if u[k] > 1.0 else 1.0 - band
        settling = float(tr[k] + (edge - u[k]) * (tr[k + 1] - tr[k]) / (u[k + 1] - u[k]))

    rise = _first_crossing(tr, u, 0.9) - _first_crossing(tr, u, 0.1)
    return StepMetrics(
        overshoot_percent=float(overshoot),
        settling_time_s=settling,
        rise_time_s=float(rise),
        peak=float(y[k_peak]),
        peak_time_s=float(tr[k_peak]),
        final=yf,
        initial=y0,
        steady_state_error=float(np.mean(y_tail) - yf),
        residual_vibration=float(np.ptp(y_tail)),
        band=float(band),
    )
