"""The shortest 2 % settling ANY input can reach over a box of lagged plants: a lower bound, by linear programming.

The loop sends one value per sample, held until the next (zero-order hold): what the amplifier
receives is a staircase. Through the full compensation chain (lag model, hysteresis inverse,
exact lag inverse) the hysteresis cancels and the linear part left between the shaped reference
and the deflection is ``D(s) / (tau s + 1)`` (:func:`piezo_hil.numerics.dynamics.lagged_step`),
so the staircase of the reference (in um, a fraction of the step here) is the input. Sampled at
the sample instants the response to a staircase is exact:
``y[k] = sum_{j < k} du[j] g(k - j)``, ``g`` the plant's step response at ``(k - j) / fs``.

:func:`settling_bound` finds the smallest sample ``n`` such that ONE staircase (its change
``du[j]`` at every sample ``j``, free, also after ``n``) keeps every plant of the box
    * at or below ``1 + overshoot`` at every sample (the overshoot bound),
    * within ``1 +- band`` from sample ``n`` on (settled),
with the staircase within the position range the model reaches inside the voltage limits
(:func:`model_reach`) and, optionally, its changes within a slew bound, the final value the step.
Each ``n`` is a feasibility linear programme (:func:`scipy.optimize.linprog`, HiGHS); ``n`` is
bisected (the constraints of ``n + 1`` are a subset of those of ``n``: monotone). Only the
sample instants are checked, over a finite horizon: fewer constraints than a real response has,
so the result stays a lower bound (for the linear part; the sim adds its nonlinearity). A
response measured by :func:`piezo_hil.analysis.step_metrics` settles later than ``(n - 1) / fs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.linalg import toeplitz
from scipy.optimize import linprog

from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import lagged_step

__all__ = ["Reach", "SettlingBound", "model_reach", "plant_box", "settling_bound"]


@dataclass(frozen=True)
class Reach:
    """What the model's hysteresis reaches within a voltage range.

    Attributes
    ----------
    low_um, high_um : float
        Lowest and highest static deflection over every history within the range (um).
    slope_um_per_v : float
        Largest local slope of the map (um/V): no change of ``dv`` volts moves the deflection by
        more than ``slope_um_per_v * dv``.
    """

    low_um: float
    high_um: float
    slope_um_per_v: float


@dataclass(frozen=True)
class SettlingBound:
    """The shortest settling over the box and the input that reaches it.

    Attributes
    ----------
    settle_samples : int
        First sample (after the step at sample 0) from which every plant stays in the band;
        ``settle_samples - 1`` is infeasible for every input.
    settle_s : float
        ``settle_samples / sample_rate_hz`` (s).
    increments : ndarray, shape (horizon_samples,)
        The witness: the input's change at each sample (fraction of the step), sample 0 the step.
    peak : float
        Largest ``|cumulative input|`` of the witness (fraction of the step); the witness is the
        feasible input with the smallest peak.
    sample_rate_hz : float
    horizon_samples : int
        Samples checked (1 .. horizon_samples).
    plants : tuple of (omega_n, zeta, lag_s)
    """

    settle_samples: int
    settle_s: float
    increments: np.ndarray
    peak: float
    sample_rate_hz: float
    horizon_samples: int
    plants: tuple


def _positive(name: str, value, low: float = 0.0, high: float = math.inf, strict: bool = True) -> float:
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (low < value if strict else low <= value) and value <= high
    if not ok:
        op = "<" if strict else "<="
        raise ModelError(f"settling_bound: {name} = {value!r} must satisfy {low:g} {op} {name} <= {high:g}")
    return float(value)


def model_reach(model, v_min: float, v_max: float) -> Reach:
    """The deflection range and largest slope of ``model``'s hysteresis within ``[v_min, v_max]`` V.

    The direct model (the asymmetric PI if the model has one, else the classical PI; creep is
    seconds-slow and left out) runs from rest over ``0 -> v_max -> v_min -> v_max`` in 0.01 V
    steps: every branch a history within the range can be on lies between these (play operators
    with positive weights), so the extremes bound every history's.

    Parameters
    ----------
    model : CompensationModel
    v_min, v_max : float
        The limiter's range (V), ``v_min <= 0 <= v_max``, ``v_min < v_max``.

    Returns
    -------
    Reach
    """
    if not (isinstance(v_min, (int, float)) and isinstance(v_max, (int, float)) and math.isfinite(v_min)
            and math.isfinite(v_max) and v_min <= 0.0 <= v_max and v_min < v_max):
        raise ModelError(f"model_reach: [v_min, v_max] = [{v_min!r}, {v_max!r}] V must be finite, "
                         "contain 0 V and have v_min < v_max")
    direct = model.asymmetric if model.asymmetric is not None else model.pi
    step = 0.01
    legs = [np.arange(0.0, v_max, step), np.arange(v_max, v_min, -step), np.arange(v_min, v_max + step / 2, step)]
    v = np.concatenate(legs)
    y = direct.run(v)
    slope = float(np.max(np.abs(np.diff(y)) / np.maximum(np.abs(np.diff(v)), 1e-12)))
    return Reach(float(np.min(y)), float(np.max(y)), slope)


def plant_box(omega_n: float, zeta: float, lag_s: float, omega_factors: Sequence[float] = (0.9, 1.0, 1.1),
              zeta_factors: Sequence[float] = (0.5, 1.0, 2.0),
              lag_factors: Sequence[float] = (0.9, 1.0, 1.1)) -> tuple:
    """Every ``(omega_n * a, zeta * b, lag_s * c)`` of the factors: the issue's box by default."""
    return tuple((omega_n * a, zeta * b, lag_s * c) for a in omega_factors for b in zeta_factors for c in lag_factors)


def _check_plants(plants) -> tuple:
    try:
        out = tuple((float(w), float(z), float(t)) for w, z, t in plants)
    except (TypeError, ValueError):
        raise ModelError(f"settling_bound: plants = {plants!r} must be (omega_n, zeta, lag_s) triples") from None
    if not out:
        raise ModelError("settling_bound: plants is empty; give at least one (omega_n, zeta, lag_s)")
    for w, z, t in out:
        _positive("omega_n", w)
        _positive("zeta", z, 0.0, 0.999)
        _positive("lag_s", t, 0.0, 1.0, strict=False)
    return out


def _cutting_planes(a, b, rows, active, a_fixed, b_fixed, bounds, peak: bool, margin: float = 2e-3):
    """``(feasible, x)`` of ``a[rows] x <= b[rows]``, ``a_fixed x <= b_fixed`` within ``bounds``;
    ``peak``: the ``x`` of smallest ``max |x|`` (else any).

    Solved on the ``active`` rows (updated in place, so the next call starts from them), the
    most violated of the rest added until none is: the answer over every row from programmes of
    a tenth of them. An infeasible subset makes the whole programme infeasible.
    """
    n = a.shape[1]
    extra = 1 if peak else 0
    cost = np.zeros(n + extra)
    box = list(bounds)
    fa, fb = a_fixed, b_fixed
    if peak:  # variable p last: -p <= x <= p
        cost[-1] = 1.0
        eye = np.eye(n)
        p_rows = np.hstack([np.vstack([eye, -eye]), -np.ones((2 * n, 1))])
        fa = p_rows if fa is None else np.vstack([np.hstack([fa, np.zeros((fa.shape[0], 1))]), p_rows])
        fb = np.zeros(2 * n) if fb is None else np.concatenate([fb, np.zeros(2 * n)])
        box.append((0.0, None))
    for _ in range(200):
        use = active & rows
        sub = a[use] if not peak else np.hstack([a[use], np.zeros((int(use.sum()), 1))])
        a_ub = sub if fa is None else np.vstack([sub, fa])
        b_ub = b[use] if fb is None else np.concatenate([b[use], fb])
        res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=box, method="highs-ds")
        if res.status == 2:  # proven infeasible; anything else unproven would raise the bound wrongly
            return False, None
        if res.status != 0:
            raise ModelError(f"settling_bound: the linear programme failed ({res.message}); the bound is unknown")
        x = res.x[:n]
        excess = a @ x - b
        if not np.any((excess > 1e-9) & rows & ~active):
            return True, x
        # the violated rows and those within a margin of it: the peaks move a little between
        # rounds, and taking their neighbourhood at once saves rounds
        active |= (excess > -margin) & rows
    raise ModelError("settling_bound: the cutting planes did not converge in 200 rounds")


def settling_bound(plants, sample_rate_hz: float, *, overshoot_percent: float = 1.0, band_percent: float = 2.0,
                   input_range: tuple[float, float] = (-math.inf, math.inf), max_increment: float | None = None,
                   positive: bool = False, max_settle_s: float | None = None,
                   horizon_s: float | None = None) -> SettlingBound:
    """The shortest worst-case settling any sampled staircase input reaches on every plant of a box.

    Parameters
    ----------
    plants : sequence of (omega_n, zeta, lag_s)
        The box (rad/s, ratio in (0, 0.999], s >= 0), e.g. :func:`plant_box`.
    sample_rate_hz : float
        The loop's rate (Hz), > 0.
    overshoot_percent : float
        Largest ``y - 1`` at any sample, % of the step (> 0; default 1).
    band_percent : float
        Settling band, % of the step (> 0, >= ``overshoot_percent`` is not required; default 2).
    input_range : (float, float)
        Range of the cumulative input, fractions of the step (``low <= 0`` and ``high >= 1``);
        from the model: ``(reach.low_um / step_um, reach.high_um / step_um)``.
    max_increment : float, optional
        Largest ``|du|`` per sample (fraction of the step; the slew limit times the model's slope
        over the step); None: free.
    positive : bool
        Only non-negative changes (a shaper of positive impulses).
    max_settle_s : float, optional
        Longest settling searched (s; default 2 periods of the slowest plant).
    horizon_s : float, optional
        Samples checked after ``max_settle_s`` (s; default 3 periods of the slowest plant plus 6 of
        its largest lags).

    Returns
    -------
    SettlingBound

    Raises
    ------
    ModelError
        For an argument out of its bound (naming it, its value and the bound), or when no input
        settles within ``max_settle_s``.
    """
    plants = _check_plants(plants)
    fs = _positive("sample_rate_hz", sample_rate_hz)
    over = _positive("overshoot_percent", overshoot_percent, 0.0, 100.0) / 100.0
    band = _positive("band_percent", band_percent, 0.0, 100.0) / 100.0
    try:
        lo, hi = (float(x) for x in input_range)
    except (TypeError, ValueError):
        raise ModelError(f"settling_bound: input_range = {input_range!r} must be (low, high)") from None
    if not (lo <= 0.0 and hi >= 1.0):
        raise ModelError(f"settling_bound: input_range = {(lo, hi)!r} must contain [0, 1] (rest and the step)")
    du_max = math.inf if max_increment is None else _positive("max_increment", max_increment)
    period = max(2.0 * math.pi / (w * math.sqrt(1.0 - z * z)) for w, z, _ in plants)
    lag = max(t for _, _, t in plants)
    settle = 2.0 * period if max_settle_s is None else _positive("max_settle_s", max_settle_s, 0.0, 10.0)
    after = (3.0 * period + 6.0 * lag if horizon_s is None
             else _positive("horizon_s", horizon_s, 0.0, 10.0, strict=False))
    n_max, n_h = (int(math.ceil(x * fs - 1e-6)) for x in (settle, after))  # whole samples stay whole
    if n_max + n_h > 4000:
        raise ModelError(f"settling_bound: (max_settle_s + horizon_s) * sample_rate_hz = {n_max + n_h} samples "
                         "is above 4000; lower the rate, the horizon or max_settle_s")
    total = n_max + n_h
    k = np.arange(total + 1) / fs
    # H_p[k - 1, j] = h_p(k - j): sample k's response to the level held from sample j (j < k), the
    # variables being the levels r[j] of the staircase (du[j] = r[j] - r[j - 1], r[-1] = 0)
    resp = []
    for w, z, t in plants:
        g = lagged_step(k, w, z, t)
        resp.append(toeplitz(np.diff(g), np.zeros(total)))
    slew = None
    if math.isfinite(du_max) or positive:
        d = np.eye(total) - np.eye(total, k=-1)  # du = d @ r
        slew = [-d] if positive else []
        slew_rhs = [np.zeros(total)] if positive else []
        if math.isfinite(du_max):
            slew += [d] if positive else [d, -d]
            slew_rhs += [np.full(total, du_max)] * (1 if positive else 2)
        slew, slew_rhs = np.vstack(slew), np.concatenate(slew_rhs)
    bounds = [(lo, hi)] * (total - 1) + [(1.0, 1.0)]  # the input ends at the step

    # every row for every n: y <= 1 + over at each sample, y >= 1 - band (and <= 1 + band if
    # tighter) from a sample on; programme(n) enables the band's rows of samples n.. only
    blocks, rhs, sample = [*resp, *[-m for m in resp]], [1.0 + over, band - 1.0], [False, True]
    if band < over:
        blocks += resp
        rhs.append(1.0 + band)
        sample.append(True)
    a_all = np.vstack(blocks)
    b_all = np.concatenate([np.full(total, v) for v in rhs for _ in resp])
    k_row = np.tile(np.arange(1, total + 1), len(blocks))
    banded = np.repeat(np.repeat(sample, len(resp)), total)
    active = np.zeros(a_all.shape[0], dtype=bool)
    active[::16] = True

    def programme(n: int, peak: bool):
        rows = ~banded | (k_row >= n)
        return _cutting_planes(a_all, b_all, rows, active, slew, None if slew is None else slew_rhs, bounds, peak)

    if not programme(n_max, False)[0]:
        raise ModelError(f"settling_bound: no input settles within max_settle_s = {n_max / fs:.6g} s "
                         f"({n_max} samples) over the {len(plants)} plants; raise max_settle_s, "
                         "overshoot_percent or band_percent, or widen input_range")
    low, high = 0, n_max  # low infeasible (sample 0 is the step: nothing has moved), high feasible
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (low, mid) if programme(mid, False)[0] else (mid, high)
    _, levels = programme(high, True)
    if levels is None:  # cannot happen for a feasible n; kept as a clear failure
        raise ModelError(f"settling_bound: the programme at {high} samples lost feasibility when minimising the peak")
    return SettlingBound(high, high / fs, np.diff(levels, prepend=0.0), float(np.max(np.abs(levels))), fs, total,
                         plants)
