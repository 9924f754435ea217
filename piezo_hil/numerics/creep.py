"""Creep as a sum of first-order elements, its exact discrete inverse (numpy only).

The actuator's static output ``s`` (um, after the hysteresis) creeps: the deflection's input is

    p = s + sum_j c_j,        c_j' = (f_j s - c_j) / tau_j,

so a held ``s`` ends at ``p = (1 + sum_j f_j) s``, element ``j`` reaching its share ``f_j s``
with time constant ``tau_j``. Discretised with ``s`` held over each sample period ``dt`` (as the
simulated cantilever does):

    p[k] = s[k] + sum_j c_j[k],      c_j[k+1] = c_j[k] + r_j (f_j s[k] - c_j[k]),
    r_j = 1 - exp(-dt / tau_j).

The inverse is exact and explicit, with the same state: ``s[k] = p[k] - sum_j c_j[k]``, then the
same update. The state ``c`` is that of the sample about to be computed, in both directions, so a
compensator starts matched to the direct model by copying its state.

Bounds (:class:`CreepModel`): 1 to 8 elements; each ``f_j >= 0`` and ``sum_j f_j < 1`` (creep
never more than doubles the deflection: piezo stacks and benders creep a few to ~20 % over
their lifetime's holds); each ``tau_j`` in ``[1e-3, 1e5]`` s (creep is slow next to the
resonance, and a longer element cannot be identified from any lab's hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_hil.errors import ModelError

__all__ = ["CreepModel", "creep_run", "creep_inverse_run", "creep_final_state", "creep_rates",
           "MAX_ELEMENTS", "TAU_MIN_S", "TAU_MAX_S"]

MAX_ELEMENTS = 8
"""Most creep elements a model may have."""
TAU_MIN_S = 1e-3
"""Shortest creep time constant (s)."""
TAU_MAX_S = 1e5
"""Longest creep time constant (s)."""


@dataclass(frozen=True)
class CreepModel:
    """Creep elements ``c_j' = (f_j s - c_j) / tau_j`` added to the static output ``s``.

    Parameters
    ----------
    fractions : tuple of float
        ``f_j``: the final creep of each element over the static output; each ``>= 0``,
        their sum ``< 1``.
    time_constants_s : tuple of float
        ``tau_j`` (s), each in ``[1e-3, 1e5]``; as many as ``fractions`` (1 to 8).

    Raises
    ------
    ModelError
        Naming the field, the element, its value and the bound.

    Examples
    --------
    >>> m = CreepModel(fractions=(0.01, 0.02), time_constants_s=(1.0, 20.0))
    >>> round(m.static_gain, 6)
    1.03
    """

    fractions: tuple[float, ...]
    time_constants_s: tuple[float, ...]

    def __post_init__(self) -> None:
        f = _vector("CreepModel.fractions", self.fractions)
        tau = _vector("CreepModel.time_constants_s", self.time_constants_s)
        if not 1 <= f.shape[0] <= MAX_ELEMENTS:
            raise ModelError(f"CreepModel.fractions: {f.shape[0]} elements, must be 1 to {MAX_ELEMENTS}")
        if tau.shape[0] != f.shape[0]:
            raise ModelError(f"CreepModel.time_constants_s: {tau.shape[0]} elements, must be as many as "
                             f"fractions ({f.shape[0]})")
        for j, v in enumerate(f):
            if not v >= 0.0:
                raise ModelError(f"CreepModel.fractions[{j}]: {v} must be >= 0")
        if not float(f.sum()) < 1.0:
            raise ModelError(f"CreepModel.fractions: sum {float(f.sum())} must be < 1")
        for j, v in enumerate(tau):
            if not TAU_MIN_S <= v <= TAU_MAX_S:
                raise ModelError(f"CreepModel.time_constants_s[{j}]: {v} s is outside [{TAU_MIN_S}, {TAU_MAX_S}] s")
        object.__setattr__(self, "fractions", tuple(float(v) for v in f))
        object.__setattr__(self, "time_constants_s", tuple(float(v) for v in tau))

    @property
    def n_elements(self) -> int:
        """Number of elements ``m``."""
        return len(self.fractions)

    @property
    def static_gain(self) -> float:
        """``p / s`` once every element has settled: ``1 + sum_j f_j``."""
        return 1.0 + math.fsum(self.fractions)


def _vector(name: str, value) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelError(f"{name}: expected a sequence of numbers, got {value!r}") from None
    if a.ndim != 1:
        raise ModelError(f"{name}: expected a 1-D sequence, got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ModelError(f"{name}[{bad[0]}]: must be finite, got {a[bad[0]]}")
    return a


def creep_rates(model: CreepModel, dt: float) -> np.ndarray:
    """Per-sample rates ``r_j = 1 - exp(-dt / tau_j)`` for the sample period ``dt`` (s, > 0)."""
    if not (isinstance(dt, (int, float, np.floating, np.integer)) and math.isfinite(dt) and dt > 0):
        raise ModelError(f"dt: must be a finite number > 0 s, got {dt!r}")
    return -np.expm1(-float(dt) / np.asarray(model.time_constants_s))


def _state(model: CreepModel, state) -> np.ndarray:
    if state is None:
        return np.zeros(model.n_elements)
    c = _vector("state", state)
    if c.shape[0] != model.n_elements:
        raise ModelError(f"state: expected {model.n_elements} elements, got {c.shape[0]}")
    return c


def _run(x, dt: float, model: CreepModel, state, inverse: bool) -> tuple[np.ndarray, np.ndarray]:
    x = _vector("p" if inverse else "s", x)
    f = np.asarray(model.fractions)
    r = creep_rates(model, dt)
    c = _state(model, state)
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        total = float(c.sum())
        s = x[k] - total if inverse else x[k]
        out[k] = s if inverse else s + total
        c = c + r * (f * s - c)
    return out, c


def creep_run(s, dt: float, model: CreepModel, state=None) -> np.ndarray:
    """The creeping output ``p`` for a static output ``s``.

    Parameters
    ----------
    s : array_like, shape (N,)
        Static output (um), one value per sample period.
    dt : float
        Sample period (s).
    model : CreepModel
    state : array_like, shape (m,), optional
        ``c_j`` before ``s[0]`` (um); zeros (no creep) by default. Not modified.

    Returns
    -------
    ndarray, shape (N,)
        ``p[k] = s[k] + sum_j c_j[k]``.
    """
    return _run(s, dt, model, state, inverse=False)[0]


def creep_final_state(s, dt: float, model: CreepModel, state=None) -> np.ndarray:
    """The elements' state ``c`` after the static output ``s`` (the state of the next sample)."""
    return _run(s, dt, model, state, inverse=False)[1]


def creep_inverse_run(p, dt: float, model: CreepModel, state=None) -> np.ndarray:
    """The static output ``s`` that makes the creeping output ``p``, exactly.

    ``s[k] = p[k] - sum_j c_j[k]``, then the elements advance with ``s[k]``. The state is the
    direct model's (:func:`creep_final_state` of the ``s`` returned continues it).

    Parameters
    ----------
    p : array_like, shape (N,)
        Desired creeping output (um).
    dt : float
        Sample period (s).
    model : CreepModel
    state : array_like, shape (m,), optional
        ``c_j`` before ``p[0]`` (um); zeros by default. Not modified.

    Returns
    -------
    ndarray, shape (N,)
        ``creep_run(creep_inverse_run(p)) == p`` to rounding.
    """
    return _run(p, dt, model, state, inverse=True)[0]
