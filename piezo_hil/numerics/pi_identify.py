"""Identifying a PI model from a recorded sweep, and measuring a hysteresis loop.

:func:`identify_pi` (or :func:`fit_pi` for the residuals and an optional output offset) is a
bounded linear least-squares fit that keeps the inverse in existence;
:func:`hysteresis_percent` measures a loop the way the paper reports it. The model itself and
the assumptions on the sweep: :mod:`piezo_hil.numerics.hysteresis` (all importable from there);
the model: :mod:`piezo_hil.numerics.pi_model`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from piezo_hil.errors import ModelError
from piezo_hil.numerics.pi_model import DEFAULT_N_OPERATORS, PIModel, _as_vector, play_operators

__all__ = ["PIFit", "fit_pi", "identify_pi", "hysteresis_percent", "pi_thresholds", "THRESHOLD_EXPONENT"]

THRESHOLD_EXPONENT = 1.25
"""Default exponent ``p`` of the identified thresholds ``r_i = A (i / n)^p`` (1: uniform).

With uniform thresholds (2.67 V apart for 15 operators over 40 V) only the linear operator moves
for the first 2.67 V after a reversal, and the model's branch is 8 % too steep there: a 2 um step
after 10 um -> 0 V rested 11 nm off. ``p = 1.25`` (first threshold 1.5 V) halves the sim's
minor-loop errors from 0.25 to 24 V excursions and the staircase's, on four truths
(``python tools/minor_loops.py --exponents 1 1.25 1.5 --truth shipped unseen uniform dense``);
``p = 1.5`` fits the smallest excursions better but the 20-50 V ones worse.
"""


def pi_thresholds(half_range: float, n_operators: int, exponent: float = THRESHOLD_EXPONENT) -> np.ndarray:
    """Thresholds ``r_i = A (i / n)^p``, ``i = 0 .. n - 1``, for a drive of half-range ``A``.

    ``p = 1`` spaces them uniformly (``A / n`` apart); ``p > 1`` packs them near 0, where a
    reversal's small excursions live (the first threshold is ``A / n^p``), and spreads them
    towards ``A``.

    Raises
    ------
    ModelError
        For a half-range that is not finite and > 0, or an exponent outside ``[1, 4]``.
    """
    if not (np.isfinite(half_range) and half_range > 0):
        raise ModelError(f"half_range: must be finite and > 0, got {half_range!r}")
    if not (np.isfinite(exponent) and 1.0 <= exponent <= 4.0):
        raise ModelError(f"threshold_exponent: must be in [1, 4], got {exponent!r}")
    n = int(n_operators)
    return half_range * (np.arange(n) / n) ** float(exponent)


@dataclass(frozen=True)
class PIFit:
    """Result of :func:`fit_pi`.

    Attributes
    ----------
    model : PIModel
        The identified direct model (invertible by construction).
    offset : float
        Output offset subtracted before the fit (unit of ``y``, um); 0 unless fitted.
    residual_rms : float
        RMS of ``y - offset - model.run(u)`` (unit of ``y``).
    residual_max : float
        Largest absolute residual (unit of ``y``).
    """

    model: PIModel
    offset: float
    residual_rms: float
    residual_max: float


def fit_pi(
    u,
    y,
    n_operators: int = DEFAULT_N_OPERATORS,
    *,
    thresholds=None,
    threshold_exponent: float = THRESHOLD_EXPONENT,
    min_partial_sum: float | None = None,
    fit_offset: bool = False,
) -> PIFit:
    """Identify a PI model from a measured sweep by bounded linear least squares.

    The model is parametrised by its partial sums: with ``z_n = 0``,
    ``y = sum_i h_i z_i = sum_i S_i (z_i - z_{i+1})``, so requiring ``S_i >=
    min_partial_sum`` (simple bounds for :func:`scipy.optimize.lsq_linear`) guarantees the
    inverse exists.

    Parameters
    ----------
    u : array_like, shape (N,)
        Drive (V), starting from the actuator's rest state at 0 V (the zero state). The
        paper's sweep: 40 V amplitude, 1 Hz sine.
    y : array_like, shape (N,)
        Measured static deflection (um) at the same samples.
    n_operators : int
        Number of operators ``n`` including the linear one (paper: 15).
    thresholds : array_like, shape (n,), optional
        Explicit thresholds (``r_0 = 0``, increasing). Default :func:`pi_thresholds`,
        ``r_i = A (i / n)^p`` with ``A`` the drive's half-range ``(max u - min u) / 2``, so
        every operator moves on both branches whether the drive is bipolar (``+-A``) or
        unipolar (``0 .. 2A``).
    threshold_exponent : float
        ``p`` of the default thresholds (ignored with explicit ``thresholds``).
    min_partial_sum : float, optional
        Lower bound on every ``S_i`` (um/V). Default ``1e-3`` times the loop's mean slope
        ``ptp(y) / ptp(u)``: the inverse's local gain stays below 1000x the mean inverse gain.
    fit_offset : bool
        Also fit a constant output offset (for a sensor whose zero is not the rest
        deflection, i.e. ``y`` does not start at 0); returned in :attr:`PIFit.offset`.

    Returns
    -------
    PIFit

    Raises
    ------
    ModelError
        For mismatched, non-finite or too short data, a zero drive range, a deflection
        that does not increase with the drive, thresholds that never move, or a bad
        ``n_operators`` / ``min_partial_sum``.
    """
    u = _as_vector("u", u)
    y = _as_vector("y", y)
    if y.shape[0] != u.shape[0]:
        raise ModelError(f"y: length {y.shape[0]} must equal the length of u, {u.shape[0]}")
    valid_n = isinstance(n_operators, (int, np.integer)) and not isinstance(n_operators, bool)
    if not valid_n or n_operators < 1:
        raise ModelError(f"n_operators: must be an integer >= 1, got {n_operators!r}")
    n = int(n_operators)
    n_params = n + int(bool(fit_offset))
    need = 10 * n_params
    if u.shape[0] < need:
        raise ModelError(
            f"u: {u.shape[0]} samples are too few to fit {n_params} parameters (need >= {need})"
        )
    half_range = 0.5 * float(np.ptp(u))
    if not half_range > 0:
        raise ModelError(f"u: drive range max - min = {2 * half_range} must be > 0")
    if thresholds is None:
        r = pi_thresholds(half_range, n, threshold_exponent)
    else:
        r = _as_vector("thresholds", thresholds)
        if r.shape[0] != n:
            raise ModelError(
                f"thresholds: length {r.shape[0]} must equal n_operators = {n} "
                f"(pass n_operators=len(thresholds))"
            )
        PIModel(r, np.ones(n))  # validates r_0 == 0 and ordering
    slope_ls = float(np.polyfit(u, y, 1)[0])
    if not slope_ls > 0:
        raise ModelError(
            f"y: the deflection must increase with the drive (least-squares slope {slope_ls} "
            f"must be > 0); flip the sign of the measurement"
        )
    if min_partial_sum is None:
        eps = 1e-3 * float(np.ptp(y)) / (2 * half_range)
    else:
        eps = float(min_partial_sum)
        if not (np.isfinite(eps) and eps > 0):
            raise ModelError(f"min_partial_sum: must be finite and > 0, got {min_partial_sum!r}")

    z = play_operators(u, r)
    moving = np.ptp(z, axis=0)
    stuck = np.flatnonzero(moving <= 1e-12 * half_range)
    if stuck.size:
        i = stuck[0]
        raise ModelError(
            f"thresholds[{i}]: operator with r = {r[i]} never moves over this drive "
            f"(half-range {half_range}); use thresholds below the half-range"
        )
    a = z - np.concatenate((z[:, 1:], np.zeros((z.shape[0], 1))), axis=1)
    lb = np.full(n, eps)
    ub = np.full(n, np.inf)
    if fit_offset:
        a = np.concatenate((a, np.ones((a.shape[0], 1))), axis=1)
        lb = np.append(lb, -np.inf)
        ub = np.append(ub, np.inf)
    res = lsq_linear(a, y, bounds=(lb, ub), method="bvls")
    s = np.maximum(res.x[:n], eps)  # bvls may land an ulp under its bound
    offset = float(res.x[n]) if fit_offset else 0.0
    model = PIModel(r, np.diff(s, prepend=0.0))
    resid = y - offset - a[:, :n] @ s
    return PIFit(
        model=model,
        offset=offset,
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        residual_max=float(np.max(np.abs(resid))),
    )


def identify_pi(
    u,
    y,
    n_operators: int = DEFAULT_N_OPERATORS,
    *,
    thresholds=None,
    threshold_exponent: float = THRESHOLD_EXPONENT,
    min_partial_sum: float | None = None,
    fit_offset: bool = False,
) -> PIModel:
    """Identify an invertible PI model from a sweep; :func:`fit_pi` without the diagnostics.

    See :func:`fit_pi` for the parameters. With ``fit_offset=True`` the fitted offset is
    not part of the returned model (a PI model has none); use :func:`fit_pi` to get it.
    """
    return fit_pi(
        u,
        y,
        n_operators,
        thresholds=thresholds,
        threshold_exponent=threshold_exponent,
        min_partial_sum=min_partial_sum,
        fit_offset=fit_offset,
    ).model


# -- hysteresis metric -------------------------------------------------------------------


def _turning_points(u: np.ndarray, tol: float) -> list[int]:
    """Indices of the drive's extrema, ignoring reversals smaller than ``tol``."""
    points: list[int] = []
    direction = 0
    ext = 0
    for k in range(1, u.shape[0]):
        v = u[k]
        if direction == 0:
            if abs(v - u[0]) > tol:
                direction = 1 if v > u[0] else -1
                ext = k
        elif direction > 0:
            if v >= u[ext]:
                ext = k
            elif u[ext] - v > tol:
                points.append(ext)
                direction, ext = -1, k
        else:
            if v <= u[ext]:
                ext = k
            elif v - u[ext] > tol:
                points.append(ext)
                direction, ext = 1, k
    return points


def _branches(u: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices of the ascending and descending branches.

    The last complete run of each direction (between two turning points: the last full
    period); without one, every sample of that direction's (partial) runs.
    """
    tp = _turning_points(u, tol)
    bounds = [0, *tp, u.shape[0] - 1]
    runs = []  # (complete, start, stop, ascending)
    for j in range(len(bounds) - 1):
        a, b = bounds[j], bounds[j + 1]
        if b > a:
            runs.append((0 < j < len(bounds) - 2, a, b, bool(u[b] > u[a])))
    picked = []
    for ascending in (True, False):
        same = [x for x in runs if x[3] == ascending]
        if not same:
            word = "ascending" if ascending else "descending"
            raise ModelError(f"u: the drive has no {word} run (need a loop, got a one-way sweep)")
        full = [x for x in same if x[0]]
        chosen = full[-1:] or same
        picked.append(np.unique(np.concatenate([np.arange(x[1], x[2] + 1) for x in chosen])))
    return picked[0], picked[1]


def _binned_curve(u: np.ndarray, y: np.ndarray, edges: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Per bin, a local straight-line fit of ``y(u)`` evaluated at ``at[b]`` (nan if empty).

    Vectorised with per-bin sums (``np.bincount``), so its cost is one pass over the data
    whatever the number of bins.
    """
    nb = edges.shape[0] - 1
    inside = (u >= edges[0]) & (u <= edges[-1])
    ui, yi = u[inside], y[inside]
    idx = np.clip(np.searchsorted(edges, ui, side="right") - 1, 0, nb - 1)
    cnt = np.bincount(idx, minlength=nb).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        um = np.bincount(idx, ui, nb) / cnt
        ym = np.bincount(idx, yi, nb) / cnt
        du = ui - um[idx]
        var = np.bincount(idx, du * du, nb)
        cov = np.bincount(idx, du * (yi - ym[idx]), nb)
        fit = (cnt >= 2) & (var > 0)
        slope = np.where(fit, cov / np.where(fit, var, 1.0), 0.0)
    out = np.where(cnt > 0, ym + slope * (at - um), np.nan)
    return out


def hysteresis_percent(
    u, y, *, n_bins: int | None = None, turning_tolerance: float = 0.01
) -> float:
    """Hysteresis of a (U, deflection) loop in percent of the deflection range.

    The largest vertical gap between the ascending and descending branches, divided by
    the deflection's peak-to-peak range, times 100 (the paper's 18.6 % at 1 Hz, 40 V).

    The branches are the last complete ascending and descending runs of ``u`` (between
    consecutive turning points, i.e. the last full period); when the data hold no
    complete run of one direction, all samples of that direction are used (an initial
    loading curve from rest then counts as part of the branch). Both branches are
    compared on a common grid of ``n_bins`` equal bins over the overlap of their ``u``
    ranges: in each bin a straight line is fitted to the branch's samples and evaluated
    at the bin centre, which averages sensor noise without the bias of a plain bin mean.
    The peak-to-peak range is taken from the same fits (bin centres, and the end bins
    evaluated at the overlap's ends), so noise does not inflate it. Noise of standard
    deviation ``sigma`` still biases the maximum gap upwards, by about
    ``2 sigma sqrt(2 / samples_per_bin)`` (0.3 points of percent for 1 % p-p noise and
    100 samples a bin).

    Parameters
    ----------
    u : array_like, shape (N,)
        Drive (V); reversals smaller than ``turning_tolerance * ptp(u)`` are noise.
    y : array_like, shape (N,)
        Deflection (um).
    n_bins : int, optional
        Grid size; default ``clip(min(branch lengths) // 100, 8, 64)`` (at least about
        100 samples a bin, so the noise in the maximum gap shrinks with the record's
        length). Fewer bins average more noise but round off sharp peaks of the gap.
    turning_tolerance : float
        Smallest reversal of ``u`` counted as a turning point, as a fraction of ``ptp(u)``.

    Returns
    -------
    float
        Hysteresis in percent; 0 for a loop without hysteresis (up to noise).

    Raises
    ------
    ModelError
        For mismatched or non-finite data, a constant drive, a drive without both
        directions, or a branch overlap too short to compare.
    """
    u = _as_vector("u", u)
    y = _as_vector("y", y)
    if y.shape[0] != u.shape[0]:
        raise ModelError(f"y: length {y.shape[0]} must equal the length of u, {u.shape[0]}")
    span = float(np.ptp(u)) if u.shape[0] else 0.0
    if not span > 0:
        raise ModelError(f"u: drive range max - min = {span} must be > 0")
    if not 0 < turning_tolerance < 0.5:
        raise ModelError(f"turning_tolerance: must be in (0, 0.5), got {turning_tolerance}")
    asc, desc = _branches(u, turning_tolerance * span)
    ua, ya, ud, yd = u[asc], y[asc], u[desc], y[desc]
    lo = max(float(ua.min()), float(ud.min()))
    hi = min(float(ua.max()), float(ud.max()))
    if not hi - lo > 0.1 * span:
        raise ModelError(
            f"u: the ascending and descending branches overlap over {hi - lo} "
            f"(< 10 % of the drive range {span}); record a full loop"
        )
    if n_bins is None:
        n_bins = int(np.clip(min(ua.shape[0], ud.shape[0]) // 100, 8, 64))
    elif not (isinstance(n_bins, (int, np.integer)) and n_bins >= 1):
        raise ModelError(f"n_bins: must be an integer >= 1, got {n_bins!r}")
    edges = np.linspace(lo, hi, n_bins + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    curve_a = _binned_curve(ua, ya, edges, centres)
    curve_d = _binned_curve(ud, yd, edges, centres)
    gap = curve_a - curve_d
    if np.all(np.isnan(gap)):
        raise ModelError("y: no bin holds samples of both branches; increase the record or n_bins")
    at_ends = centres.copy()
    at_ends[0], at_ends[-1] = lo, hi
    values = np.concatenate(
        (curve_a, curve_d)
        + tuple(_binned_curve(uu, yy, edges, at_ends)[[0, -1]] for uu, yy in ((ua, ya), (ud, yd)))
    )
    ptp = float(np.nanmax(values) - np.nanmin(values))
    if not ptp > 0:
        raise ModelError(f"y: deflection peak-to-peak range {ptp} must be > 0")
    return float(100.0 * np.nanmax(np.abs(gap)) / ptp)
