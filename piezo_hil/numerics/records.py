"""The check every fit and metric of a recorded response starts with (numpy only)."""

from __future__ import annotations

import numpy as np

from piezo_hil.errors import ModelError

__all__ = ["as_record"]


def as_record(t, y, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` as float arrays of one recorded response, checked.

    Raises
    ------
    ModelError
        Unequal or non-1-D arrays, fewer than ``min_samples`` samples, a non-finite value, or
        ``t`` not strictly increasing.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size < min_samples:
        raise ModelError(f"t {t.shape} and y {y.shape} must be equal 1-D arrays of >= {min_samples} samples")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ModelError("t and y must be finite")
    if np.any(np.diff(t) <= 0):
        raise ModelError("t must be strictly increasing")
    return t, y
