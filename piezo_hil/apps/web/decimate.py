"""Telemetry decimation for the scope: a min/max envelope per pixel column (numpy only, no I/O).

A plot ``width`` pixels wide showing ``window`` samples draws one column per
``samples_per_column(window, width)`` consecutive samples; :func:`envelope` gives the
smallest and largest sample of each column, so every sample, a one-sample spike included,
lies inside the drawn band. Columns are aligned on absolute sample indices
(:func:`column_of`), so a stream can send only the columns that changed.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["samples_per_column", "column_of", "envelope", "stride_points"]


def samples_per_column(window_samples: int, width_px: int) -> int:
    """Samples per pixel column so that ``window_samples`` fit in ``width_px`` columns (at least 1).

    Parameters
    ----------
    window_samples : int
        Samples in the plotted window (> 0).
    width_px : int
        Plot width in pixel columns (> 0).

    Raises
    ------
    ValueError
        A non-positive window or width.

    Examples
    --------
    >>> samples_per_column(200, 800), samples_per_column(1_200_000, 1000)
    (1, 1200)
    """
    if window_samples <= 0 or width_px <= 0:
        raise ValueError(f"window_samples = {window_samples} and width_px = {width_px} must both be > 0")
    return max(1, math.ceil(window_samples / width_px))


def column_of(sample: int, spc: int) -> int:
    """Index of the column holding absolute sample ``sample`` when columns are ``spc`` samples wide."""
    return sample // spc


def envelope(values: np.ndarray, spc: int) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum of each run of ``spc`` consecutive samples.

    Parameters
    ----------
    values : ndarray, shape (n,)
        Samples, the first one starting a column; NaN marks a missing or invalid sample.
    spc : int
        Samples per column (>= 1). The last column holds the ``n % spc`` remaining samples
        when ``n`` is not a multiple of ``spc``.

    Returns
    -------
    lo, hi : ndarray, shape (ceil(n / spc),)
        Per column, the smallest and largest non-NaN sample (NaN only for a column of NaN
        alone), in the dtype of ``values``.

    Examples
    --------
    >>> lo, hi = envelope(np.array([0.0, 9.0, 1.0, 2.0, -3.0]), 2)
    >>> lo.tolist(), hi.tolist()
    ([0.0, 1.0, -3.0], [9.0, 2.0, -3.0])
    """
    if spc < 1:
        raise ValueError(f"spc = {spc} must be >= 1")
    v = np.asarray(values)
    full = v.size // spc
    ncol = -(-v.size // spc)
    lo = np.empty(ncol, dtype=v.dtype)
    hi = np.empty(ncol, dtype=v.dtype)
    if full:
        head = v[: full * spc].reshape(full, spc)
        np.fmin.reduce(head, axis=1, out=lo[:full])
        np.fmax.reduce(head, axis=1, out=hi[:full])
    if ncol > full:
        rest = v[full * spc:]
        lo[full] = np.fmin.reduce(rest)
        hi[full] = np.fmax.reduce(rest)
    return lo, hi


def stride_points(x: np.ndarray, y: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Every k-th pair of ``(x, y)`` with k the smallest stride giving at most ``max_points`` pairs.

    For the XY (hysteresis-loop) plot, where the shape of the loop matters, not each sample;
    the last pair is always kept.
    """
    if max_points < 1:
        raise ValueError(f"max_points = {max_points} must be >= 1")
    n = min(len(x), len(y))
    if n <= max_points:
        return np.asarray(x[:n]), np.asarray(y[:n])
    k = math.ceil(n / max_points)
    idx = np.arange(n - 1, -1, -k)[::-1]
    return np.asarray(x)[idx], np.asarray(y)[idx]
