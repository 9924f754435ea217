"""Creep per sample (:mod:`piezo_hil.numerics.creep`): the direct elements and their exact inverse.

Direct: ``out[k] = s[k] + sum_j c_j``, then ``c_j += r_j (f_j s[k] - c_j)``. Inverse:
``s = x[k] - sum_j c_j`` written to ``out[k]``, then the same update with ``s``. The state ``c``
(the elements' creep, um) means the same in both: a compensator matched to the actuator takes
its state as it is.

The stage's one array is ``[f_1..f_m, r_1..r_m, c_1..c_m]``; :meth:`CreepStage.bind` moves it
into a view of a larger array (a fused chain passes one array for several stages).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.stages.packed import PackedStage
from piezo_hil.numerics.creep import CreepModel, creep_rates

__all__ = ["CreepStage", "creep_kernel", "creep_inverse_kernel"]


def _creep_kernel_py(x, p, out):
    """``p = [f (m), r (m), c (m)]``, ``c`` updated; ``out`` may be ``x``."""
    m = p.shape[0] // 3
    for k in range(x.shape[0]):
        s = x[k]
        total = 0.0
        for j in range(m):
            c = p[2 * m + j]
            total += c
            p[2 * m + j] = c + p[m + j] * (p[j] * s - c)
        out[k] = s + total


creep_kernel = njit(cache=True)(_creep_kernel_py)


def _creep_inverse_kernel_py(x, p, out):
    """``out[k] = x[k] - sum c``, then ``c`` advances with it; ``p`` as in :func:`_creep_kernel_py`."""
    m = p.shape[0] // 3
    total = 0.0
    for j in range(m):
        total += p[2 * m + j]
    for k in range(x.shape[0]):
        s = x[k] - total
        out[k] = s
        total = 0.0  # the elements' next sum, accumulated as they advance: one pass per sample
        for j in range(m):
            c = p[2 * m + j]
            c = c + p[m + j] * (p[j] * s - c)
            p[2 * m + j] = c
            total += c


creep_inverse_kernel = njit(cache=True)(_creep_inverse_kernel_py)


class CreepStage(PackedStage):
    """Creep elements (or their inverse) per sample, with their state.

    Parameters
    ----------
    model : CreepModel
    sample_rate_hz : float
        Loop rate (Hz), > 0.
    state : array_like, shape (m,), optional
        The elements' creep (um); zeros by default.
    inverse : bool
        The inverse (desired creeping output -> static output) instead of the direct model.

    Raises
    ------
    ModelError
        For a model that is not a CreepModel, a bad rate or state.
    """

    __slots__ = ("_model", "_p", "_inverse", "kernel_args")

    _kernels = (creep_kernel, creep_inverse_kernel)

    def __init__(self, model: CreepModel, sample_rate_hz: float, state=None, *, inverse: bool = False) -> None:
        if not isinstance(model, CreepModel):
            raise ModelError(f"model: expected a CreepModel, got {type(model).__name__}")
        if not (isinstance(sample_rate_hz, (int, float, np.floating, np.integer)) and math.isfinite(sample_rate_hz)
                and sample_rate_hz > 0):
            raise ModelError(f"creep sample_rate_hz: must be a finite number > 0, got {sample_rate_hz!r}")
        m = model.n_elements
        self._model = model
        self._inverse = bool(inverse)
        self._p = np.zeros(3 * m)
        self._p[:m] = model.fractions
        self._p[m:2 * m] = creep_rates(model, 1.0 / float(sample_rate_hz))
        self.kernel_args = (self._p,)
        """``(p,)``: ``[f, r, c]``, for a caller fusing kernels; updated in place."""
        self.reset(state)

    @property
    def model(self) -> CreepModel:
        """The creep model."""
        return self._model

    @property
    def inverse(self) -> bool:
        """True for the inverse."""
        return self._inverse

    @property
    def size(self) -> int:
        """Length of the stage's array (``3 m``)."""
        return self._p.shape[0]

    @property
    def state(self) -> np.ndarray:
        """A copy of the elements' creep ``c`` (um)."""
        m = self._model.n_elements
        return self._p[2 * m:].copy()

    def reset(self, state=None) -> None:
        """Set the elements' creep (zeros: none).

        Raises
        ------
        ModelError
            If ``state`` has the wrong length or a non-finite value.
        """
        m = self._model.n_elements
        if state is None:
            self._p[2 * m:] = 0.0
            return
        c = np.asarray(state, dtype=np.float64)
        if c.shape != (m,):
            raise ModelError(f"creep state: expected shape ({m},), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ModelError(f"creep state: must be finite, got {c.tolist()}")
        self._p[2 * m:] = c
