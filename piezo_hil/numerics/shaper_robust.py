"""Minimum-time shapers designed by linear programming over an uncertainty band: ``robust`` and ``si``.

Both put non-negative impulses on a grid of ``1/32`` of the design period (``2 pi / omega_n``;
the stage realises the fractional delays as every shaper's, :mod:`~piezo_hil.numerics.shaper_discrete`)
and find the shortest sequence that meets a bound over a band of plants, by bisection on its
length with a minimax linear programme (:func:`scipy.optimize.linprog`, HiGHS) at each length:

``robust``
    The step response of the linear part the shaped reference drives, ``D(s) / (tau s + 1)``
    (:func:`piezo_hil.numerics.dynamics.lagged_step`), over every plant with ``omega_n`` within
    ``+- omega_band_percent``, ``zeta`` within ``zeta_band`` times the design's and the lag
    within ``+- lag_band_percent``: it never exceeds the final value by more than
    :data:`OVERSHOOT_MARGIN` times ``vibration_percent`` of the step (the rest of the bound is
    left to what the full chain's nonlinearity adds on the simulator), from the design's settling
    time ``settle_s`` on stays within the 2 % band (:data:`SETTLE_BAND`) and from one period of
    the slowest mode later within ``vibration_percent``. The design minimises ``settle_s`` (the
    issue's 2 % settling time, on a grid of half an impulse step); the last impulse is at or
    before it. The response is measured on itself, so the lag's own tail counts (the classic
    ratio of :func:`residual_vibration` ignores it). :mod:`piezo_hil.analysis.settling_bound`
    gives the shortest settling any input could reach.
``si``
    Singhose's specified insensitivity: the classic residual-vibration ratio
    (:func:`~piezo_hil.numerics.shaper_response.residual_vibration`, no lag) stays under
    ``vibration_percent`` over ``omega_n +- omega_band_percent`` at the design damping;
    minimises the duration. ``|V|`` is bounded by 16 half-planes (an inscribed polygon: the
    bound holds exactly, 2 % conservative).

Designs are memoised on their normalised arguments (``functools.lru_cache``): the same mode,
lag and options give the same object without a second optimisation.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import lagged_step
from piezo_hil.numerics.shaper_base import Shaper
from piezo_hil.numerics.shaper_response import residual_vibration

__all__ = ["DesignedShaper", "robust_shaper", "si_shaper", "robust_residual", "GRID_PER_PERIOD", "SETTLE_BAND",
           "OVERSHOOT_MARGIN", "MAX_IMPULSE", "MAX_FIRST_IMPULSE", "MAX_BAND_ZETA"]

GRID_PER_PERIOD = 32
"""Impulse-time grid: this many points per undamped design period (63 us at 492 Hz); a ``robust``
search longer than 192 points (a lag of more than about 1.9 design periods) spreads 192 over it."""

MAX_IMPULSE = 0.5
"""Largest impulse of a ``robust`` design (fraction of the step): a 40 V step's biggest jump
stays within a 20 V per sample slew limit."""

MAX_FIRST_IMPULSE = 0.25
"""Largest first impulse of a ``robust`` design: it starts a new branch of the hysteresis, whose
initial slope (the PI's first weight, 0.198 um/V on the simulator against a 0.375 um/V secant)
asks about twice the voltage per um through the full chain's inverse: 0.266 of a 15 um step
needed 20.07 V in one sample, over the 20 V slew limit."""

MAX_BAND_ZETA = 0.95
"""Largest damping ratio a band may reach (``zeta_band[1] * zeta``): the designs use the
underdamped response."""

_ROBUST_PERIODS = 4  # longest robust design searched, design periods
_SI_PERIODS = 6
_CHECK_POINTS = 2  # response samples per impulse-grid step

SETTLE_BAND = 0.02
"""The settling band ``robust`` minimises the time into (fraction of the step; the issue's 2 %,
or ``vibration_percent`` if wider)."""

OVERSHOOT_MARGIN = 0.8
"""The linear design's overshoot bound is this fraction of ``vibration_percent``: the rest is
what the full chain's hysteresis model error, the fractional delays and the sensor add on the
simulator (tools/robust_table.py over the issue's 27 corners: designed for 0.8 % it overshoots
0.94 % at worst on the shipped model; on the one before it 0.90 %, for 0.85 % 0.96 %, for 1 % 1.03 %)."""
_MAX_GRID = 192  # impulse-grid points a robust search spans at most


@dataclass(frozen=True)
class DesignedShaper(Shaper):
    """A :class:`Shaper` found by optimisation, with what it was designed for and achieves.

    Attributes
    ----------
    lag_s : float
        Lag time constant of the design (s; 0: none).
    omega_band_percent, lag_band_percent : float
        Half-widths of the band (% of ``omega_n``, of ``lag_s``).
    zeta_band : (float, float)
        Damping band, factors of ``zeta``.
    vibration_percent : float
        The bound (% of the step for ``robust``; classic ratio in % for ``si``).
    residual_percent : float
        Worst case over the band of what ``vibration_percent`` bounds, on a grid finer than the
        design's (``robust``: :func:`robust_residual`).
    settle_s : float
        ``robust``: from here on the response stays in the 2 % band (s); ``si``: the duration.
    """

    lag_s: float = 0.0
    omega_band_percent: float = 0.0
    zeta_band: tuple[float, float] = (1.0, 1.0)
    lag_band_percent: float = 0.0
    vibration_percent: float = 0.0
    residual_percent: float = 0.0
    settle_s: float = 0.0

    def report(self) -> dict[str, Any]:
        """The design's figures as published (command reply, status)."""
        return {"settle_s": self.settle_s, "residual_percent": self.residual_percent,
                "vibration_percent": self.vibration_percent, "omega_band_percent": self.omega_band_percent,
                "zeta_band": list(self.zeta_band), "lag_s": self.lag_s, "lag_band_percent": self.lag_band_percent}


# ------------------------------------------------------------------------------------- checks


def _number(who: str, name: str, value: Any, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (
            math.isfinite(value) and low <= value <= high):
        raise ModelError(f"{who}: {name} = {value!r} is outside [{low:g}, {high:g}]")
    return float(value)


def _zeta_band(who: str, zeta: float, band: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError):
        raise ModelError(f"{who}: zeta_band = {band!r} must be two factors [low, high]") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi <= 10.0):
        raise ModelError(f"{who}: zeta_band = {[lo, hi]!r} must satisfy 0 < low <= high <= 10")
    if not hi * zeta <= MAX_BAND_ZETA:
        raise ModelError(f"{who}: zeta_band[1] * zeta = {hi!r} * {zeta!r} = {hi * zeta:.4g} is above "
                         f"{MAX_BAND_ZETA} (the band must stay underdamped)")
    return lo, hi


def _mode(who: str, omega_n: float, zeta: float) -> tuple[float, float]:
    wn = _number(who, "omega_n", omega_n, 1e-300, math.inf)
    if wn <= 0:
        raise ModelError(f"{who}: omega_n = {omega_n!r} rad/s must be > 0")
    return wn, _number(who, "zeta", zeta, 0.0, MAX_BAND_ZETA)


# ------------------------------------------------------------------------------------- robust


def _plants(zeta: float, lag: float, b: float, zband: tuple[float, float], lb: float, fine: bool):
    """(ratio, zeta, normalised lag) of every plant of the band, flattened.

    The design's grid is coarse (``omega_n`` every 10 %, the damping band's ends, the lag's
    ends): the worst cases sit at the band's edges, and :func:`robust_residual` checks the
    design on the fine grid (2.5 % steps, damping factors a factor 1.41 apart, 3 lags).
    """
    n_r = 2 * math.ceil(b / (0.025 if fine else 0.1)) + 1 if b > 0 else 1
    ratios = np.linspace(1.0 - b, 1.0 + b, n_r)
    if zband[1] > zband[0] and zeta > 0:
        octaves = math.log2(zband[1] / zband[0])
        n_z = 2 * math.ceil(octaves) + 1 if fine else max(2, math.ceil(octaves / 2) + 1)
        zetas = zeta * np.geomspace(zband[0], zband[1], n_z)
    else:
        zetas = np.array([zeta * zband[0]])
    if lag > 0 and lb > 0:
        lags = lag * (np.linspace(1.0 - lb, 1.0 + lb, 3) if fine else np.array([1.0 - lb, 1.0 + lb]))
    else:
        lags = np.array([lag])
    r, z, t = (a.ravel() for a in np.meshgrid(ratios, zetas, lags, indexing="ij"))
    return r, z, t


def _responses(r, z, t, times: np.ndarray) -> np.ndarray:
    """Unit-step responses (plants, times) of the band, 0 before 0 (normalised time, omega_n = 1)."""
    return np.stack([lagged_step(times, ri, zi, ti) for ri, zi, ti in zip(r, z, t)])


def _minimax(rows: np.ndarray, rhs_scale: np.ndarray, upper: float, give_up: float,
             first: float | None = None) -> tuple[float, np.ndarray | None]:
    """``min w`` s.t. ``rows @ a <= w * rhs_scale``, ``sum a = 1``, ``0 <= a <= upper`` (``a[0] <=
    first`` if given): ``(w, a)``.

    Cutting planes: solved on a subset of the rows, the most violated rows of the rest added
    until none is violated (the optimum over every row, found on a few hundred of them). A
    subset's optimum is a lower bound of the whole one: above ``give_up`` it is returned at once
    (with ``a = None``), so an infeasible length costs one small programme. Each step is a short
    call, so the thread designing lets the loop's thread in often.
    """
    m, n = rows.shape
    active = np.zeros(m, dtype=bool)
    active[:: max(1, m // 256)] = True
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    a_eq = np.ones((1, n + 1))
    a_eq[0, -1] = 0.0
    bounds = [(0.0, upper if first is None else first)] + [(0.0, upper)] * (n - 1) + [(0.0, None)]
    w, a = math.inf, None
    for _ in range(50):
        sub = rows[active]
        res = linprog(cost, A_ub=np.hstack((sub, -rhs_scale[active, None])), b_ub=np.zeros(sub.shape[0]),
                      A_eq=a_eq, b_eq=[1.0], bounds=bounds, method="highs-ds")
        if res.status != 0:
            return math.inf, None
        a, w = res.x[:-1], float(res.x[-1])
        if w > give_up:
            return w, None
        excess = rows @ a - w * rhs_scale
        bad = np.nonzero((excess > 1e-10) & ~active)[0]
        if bad.size == 0:
            return w, a
        active[bad[np.argsort(excess[bad])[-128:]]] = True
    return w, a


def _robust_rows(g: np.ndarray, j_settle: int, j_tail: int, j_quiet: int, v: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows and their bounds for the impulses at or before the settling time (check point
    ``j_settle``; ``y`` the response): ``y - 1 <= OVERSHOOT_MARGIN * v`` until ``j_tail`` points
    after it, ``1 - y <=`` the settling band from it on and ``1 - y <= v`` from ``j_quiet``
    points after it; built plant by plant."""
    n = j_settle // _CHECK_POINTS
    j = np.arange(1, j_settle + j_tail)
    idx = j[:, None] - _CHECK_POINTS * np.arange(n + 1)[None, :]
    neg = idx < 0
    idx[neg] = 0
    late, quiet = j >= j_settle, j >= j_settle + j_quiet
    ups, lows, rests = [], [], []
    for gp in g:
        y = gp[idx] - 1.0  # (j, k): y - 1 per unit impulse
        y[neg] = -1.0
        ups.append(y)
        lows.append(-y[late])
        rests.append(-y[quiet])
    band = max(SETTLE_BAND, v)
    scale = np.concatenate([np.full(sum(len(x) for x in ups), OVERSHOOT_MARGIN * v),
                            np.full(sum(len(x) for x in lows), band), np.full(sum(len(x) for x in rests), v)])
    return np.vstack(ups + lows + rests), scale


def _shortest(solve, n_max: int, v: float, start: int):
    """Smallest ``n <= n_max`` with ``solve(n)[0] <= v`` (bracketed from ``start``, then bisected)."""
    lo, hi = 0, min(start, n_max)
    best = solve(hi)
    while not best[0] <= v:
        if hi == n_max:
            return None, best
        lo, hi = hi, min(n_max, int(hi * 1.5) + 1)
        best = solve(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        got = solve(mid)
        if got[0] <= v:
            hi, best = mid, got
        else:
            lo = mid
    return hi, best


@functools.lru_cache(maxsize=128)
def _robust_normalised(zeta: float, lag: float, b: float, zband: tuple[float, float], lb: float, v: float):
    """``(amplitudes, times, settle, worst %)`` in normalised time (``omega_n = 1``)."""
    r, z, t = _plants(zeta, lag, b, zband, lb, fine=False)
    # the search reaches 4 design periods beyond the lag's own settling (8 time constants), on at
    # most _MAX_GRID points: a lag-dominated design gets a coarser grid, not a larger programme
    reach = _ROBUST_PERIODS * 2.0 * math.pi + 8.0 * float(t.max())
    dt = max(2.0 * math.pi / GRID_PER_PERIOD, reach / _MAX_GRID)
    h = dt / _CHECK_POINTS
    n_max = math.ceil(reach / dt)
    slow = 2.0 * math.pi / (1.0 - b)  # a period of the slowest mode
    j_quiet = int(math.ceil(slow / h))
    j_tail = j_quiet + int(math.ceil((slow + 4.0 * float(t.max())) / h))  # then another and the lag's decay
    g = _responses(r, z, t, np.arange(_CHECK_POINTS * n_max + j_tail + 1) * h)
    longest = f"{n_max * dt / (2.0 * math.pi):.3g} periods"

    def solve(m: int):  # settled from check point m (half a grid step: the band's edge is finer than the impulses')
        rows, scale = _robust_rows(g, m, j_tail, j_quiet, v)
        w, a = _minimax(rows, scale, MAX_IMPULSE, 1.0, MAX_FIRST_IMPULSE)
        return v * w, a  # w: the fraction of its bound the worst row uses

    hi, best = _shortest(solve, _CHECK_POINTS * n_max, v, _CHECK_POINTS * GRID_PER_PERIOD)
    if hi is None:
        raise ModelError(
            f"robust: no design within {longest} keeps the overshoot under {OVERSHOOT_MARGIN:g} x and the residual "
            f"under vibration_percent = {100 * v:g} % (the longest exceeds these bounds by a factor of at least "
            f"{best[0] / v:.3g}) over omega_n +-{100 * b:g} %, zeta_band = "
            f"{list(zband)}, lag +-{100 * lb:g} %; raise vibration_percent or narrow the band")
    amps = np.asarray(best[1])
    keep = amps > 1e-9
    times = np.arange(amps.size)[keep] * dt
    amps = amps[keep] / amps[keep].sum()
    first = float(times[0])
    times, settle = times - first, hi * h - first
    worst = robust_residual(amps, times, 1.0, zeta, lag, settle, omega_band_percent=100.0 * b, zeta_band=zband,
                            lag_band_percent=100.0 * lb)
    return tuple(amps.tolist()), tuple(times.tolist()), float(settle), worst


def robust_residual(amplitudes, times, omega_n: float, zeta: float, lag_s: float, settle_s: float, *,
                    omega_band_percent: float = 10.0, zeta_band=(0.5, 2.0), lag_band_percent: float = 10.0) -> float:
    """Worst residual (% of the step) of an impulse sequence over a band of lagged plants.

    The largest of ``y - 1`` at any time and ``|y - 1|`` from a period of the slowest mode
    (``2 pi / (omega_n (1 - omega_band_percent / 100))``) after ``settle_s`` on, over plants
    ``D(s) / (tau s + 1)`` with ``omega_n`` in ``+- omega_band_percent``, ``zeta`` in
    ``zeta_band`` times ``zeta`` and ``tau`` in ``lag_s +- lag_band_percent`` (a grid finer
    than the design's: 2.5 % steps of ``omega_n``, damping factors 1.41 apart, 3 lags), sampled every 1/128 of a period
    until two periods and 6 lag time constants after ``settle_s``. What ``robust``'s
    ``vibration_percent`` bounds (its overshoot bound is tighter: :data:`OVERSHOOT_MARGIN`).

    Returns
    -------
    float
        The worst case in % of the step.
    """
    wn, zeta = _mode("robust_residual", omega_n, zeta)
    zband = _zeta_band("robust_residual", zeta, zeta_band)
    b, lb = omega_band_percent / 100.0, lag_band_percent / 100.0
    r, z, t = _plants(zeta, float(lag_s) * wn, b, zband, lb, fine=True)
    a = np.asarray(amplitudes, dtype=float)
    tk = np.asarray(times, dtype=float) * wn
    settle = float(settle_s) * wn
    quiet = settle + 2.0 * math.pi / (1.0 - b)
    end = quiet + 2.0 * math.pi / (1.0 - b) + 6.0 * float(t.max())
    tt = np.arange(0.0, end, 2.0 * math.pi / 128.0)
    worst = 0.0
    for ri, zi, ti in zip(r, z, t):
        y = lagged_step(tt[:, None] - tk[None, :], ri, zi, ti) @ a - 1.0
        worst = max(worst, float(y.max()), float(np.max(np.abs(y[tt >= quiet]), initial=0.0)))
    return 100.0 * worst


def robust_shaper(omega_n: float, zeta: float, lag_s: float = 0.0, *, omega_band_percent: float = 10.0,
                  zeta_band=(0.5, 2.0), lag_band_percent: float = 10.0, vibration_percent: float = 1.0) -> DesignedShaper:
    """The shortest-settling impulse sequence for a band of lagged second-order plants.

    Parameters
    ----------
    omega_n : float
        Design natural frequency (rad/s), > 0.
    zeta : float
        Design damping ratio, ``>= 0``; ``zeta_band[1] * zeta <=`` :data:`MAX_BAND_ZETA`.
    lag_s : float
        The amplifier's first-order lag in front of ``D(s)`` (s, ``>= 0``; 0: none).
    omega_band_percent : float
        Half-width of the ``omega_n`` band, % (default 10, within [0, 50]).
    zeta_band : (float, float)
        Damping band as factors of ``zeta`` (default ``(0.5, 2)``, ``0 < low <= high <= 10``).
    lag_band_percent : float
        Half-width of the lag band, % (default 10, within [0, 50]).
    vibration_percent : float
        Bound on the residual, % of the step (default 1, within [0.1, 20]).

    Returns
    -------
    DesignedShaper
        Named ``robust``; ``settle_s`` its design 2 % settling time, ``residual_percent`` the
        worst case of what ``vibration_percent`` bounds, on a finer grid (:func:`robust_residual`).

    Raises
    ------
    ModelError
        For an argument out of its bound, or when no design within 4 design periods plus 8 lag
        time constants meets the bounds (the message gives the factor by which the longest misses them).

    Examples
    --------
    >>> s = robust_shaper(3092.0, 0.029, 0.395e-3)
    >>> s.settle_s < 3.2e-3, s.residual_percent < 1.0
    (True, True)
    """
    wn, zeta = _mode("robust", omega_n, zeta)
    lag = _number("robust", "lag_s", lag_s, 0.0, 1.0)
    b = _number("robust", "omega_band_percent", omega_band_percent, 0.0, 50.0)
    lb = _number("robust", "lag_band_percent", lag_band_percent, 0.0, 50.0)
    v = _number("robust", "vibration_percent", vibration_percent, 0.1, 20.0)
    zband = _zeta_band("robust", zeta, zeta_band)
    amps, times, settle, worst = _robust_normalised(zeta, lag * wn, b / 100.0, zband, lb / 100.0, v / 100.0)
    times_s = tuple(x / wn for x in times)
    return DesignedShaper("robust", amps, times_s, wn, zeta, lag_s=lag, omega_band_percent=b, zeta_band=zband,
                          lag_band_percent=lb, vibration_percent=v, residual_percent=worst, settle_s=settle / wn)


# ------------------------------------------------------------------------------------- si

_DIRECTIONS = 16


def _si_rows(zeta: float, ratios: np.ndarray, n: int) -> np.ndarray:
    """Rows ``Re(exp(-j theta) sum_k a_k z_k)`` of each ratio's vibration vector, 16 directions."""
    tk = np.arange(n + 1) * 2.0 * math.pi / GRID_PER_PERIOD
    s = ratios[:, None] * complex(zeta, math.sqrt(1.0 - zeta * zeta))
    vec = np.exp(s * (tk[None, :] - tk[-1]))  # (ratios, k): each impulse's vibration vector
    theta = 2.0 * math.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
    return (np.exp(-1j * theta)[:, None, None] * vec[None, :, :]).real.reshape(-1, n + 1)


@functools.lru_cache(maxsize=128)
def _si_normalised(zeta: float, b: float, v: float):
    ratios = np.linspace(1.0 - b, 1.0 + b, 2 * math.ceil(b / 0.005) + 1) if b > 0 else np.ones(1)
    n_max = _SI_PERIODS * GRID_PER_PERIOD
    inscribed = math.cos(math.pi / _DIRECTIONS)

    def solve(n: int):
        rows = _si_rows(zeta, ratios, n)
        return _minimax(rows, np.full(rows.shape[0], inscribed), 1.0, v)

    hi, best = _shortest(solve, n_max, v, GRID_PER_PERIOD // 2)
    if hi is None:
        raise ModelError(f"si: no design within {_SI_PERIODS} periods keeps V under vibration_percent = "
                         f"{100 * v:g} % over omega_n +-{100 * b:g} % (the longest leaves at least {100 * best[0]:.3g} %)")
    amps = np.asarray(best[1])
    keep = amps > 1e-9
    times = np.arange(hi + 1)[keep] * 2.0 * math.pi / GRID_PER_PERIOD
    amps = amps[keep] / amps[keep].sum()
    return tuple(amps.tolist()), tuple((times - times[0]).tolist())


def si_shaper(omega_n: float, zeta: float, *, omega_band_percent: float = 10.0,
              vibration_percent: float = 1.0) -> DesignedShaper:
    """Singhose's specified-insensitivity shaper: the shortest with ``V <= vibration_percent`` over a band.

    Parameters
    ----------
    omega_n : float
        Design natural frequency (rad/s), > 0.
    zeta : float
        Damping ratio of the mode, in ``[0, 0.95]``.
    omega_band_percent : float
        Half-width of the band (% of ``omega_n``; default 10, within [0, 50]).
    vibration_percent : float
        Bound on the classic residual-vibration ratio, % (default 1, within [0.1, 20]).

    Returns
    -------
    DesignedShaper
        Named ``si``; ``residual_percent`` the worst ``V`` over the band on 2001 points.

    Raises
    ------
    ModelError
        For an argument out of bounds, or no design within 6 periods.
    """
    wn, zeta = _mode("si", omega_n, zeta)
    b = _number("si", "omega_band_percent", omega_band_percent, 0.0, 50.0)
    v = _number("si", "vibration_percent", vibration_percent, 0.1, 20.0)
    amps, times = _si_normalised(zeta, b / 100.0, v / 100.0)
    times_s = tuple(x / wn for x in times)
    ratios = np.linspace(1.0 - b / 100.0, 1.0 + b / 100.0, 2001)
    worst = float(np.max(residual_vibration(amps, times_s, ratios * wn, zeta)))
    return DesignedShaper("si", amps, times_s, wn, zeta, omega_band_percent=b, zeta_band=(1.0, 1.0),
                          vibration_percent=v, residual_percent=100.0 * worst, settle_s=times_s[-1])
