"""Per-sample Prandtl-Ishlinskii stage: a numba kernel plus a stage object owning its state.

The same stage evaluates a direct model (V -> um, e.g. in the simulated cantilever) or a
compensator (the inverse model, um -> V): :meth:`PIStage.inverse_of` builds the latter with
its state matched to the direct model's, so the cascade is exact from the first sample.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.hysteresis import PIModel

__all__ = ["PIStage", "pi_kernel", "carry_play_state"]


def _pi_kernel_py(x, thresholds, weights, state, out):
    """Run a PI model over a block, updating the operator state in place.

    Parameters
    ----------
    x : ndarray, float64, shape (N,)
        Input samples (V for a direct model, um for an inverse one).
    thresholds, weights : ndarray, float64, shape (n,)
        ``r_i`` (``r_0 = 0``, increasing) and ``h_i``.
    state : ndarray, float64, shape (n,)
        Operator outputs ``z_i`` before ``x[0]``; holds those after ``x[-1]`` on return.
    out : ndarray, float64, shape (N,)
        Receives ``y[k] = sum_i h_i z_i[k]``. May be ``x`` itself (each input sample is
        read before its output is written).

    Notes
    -----
    No validation, no allocation: the caller guarantees shapes and dtypes.
    """
    n = thresholds.shape[0]
    for k in range(x.shape[0]):
        u = x[k]
        acc = 0.0
        for i in range(n):
            r = thresholds[i]
            z = state[i]
            lo = u - r
            hi = u + r
            if z < lo:
                z = lo
            elif z > hi:
                z = hi
            state[i] = z
            acc += weights[i] * z
        out[k] = acc


pi_kernel = njit(cache=True)(_pi_kernel_py)


class PIStage:
    """A PI model evaluated per sample, with its operator state.

    Parameters
    ----------
    model : PIModel
        The model to evaluate (direct, or an inverse used as compensator).
    state : array_like, shape (n,), optional
        Initial operator outputs; zeros (rest at 0 input) by default. Copied.

    Raises
    ------
    ModelError
        If ``model`` is not a :class:`PIModel` or ``state`` has the wrong length or
        non-finite values.
    """

    __slots__ = ("_model", "_rhz", "_r", "_h", "_z", "kernel_args")

    def __init__(self, model: PIModel, state=None) -> None:
        if not isinstance(model, PIModel):
            raise ModelError(f"model: expected a PIModel, got {type(model).__name__}")
        self._model = model
        # writable copies: the model's arrays are read-only, a distinct numba type that
        # would compile a second specialization of the kernel
        self._rhz = np.zeros((3, model.n_operators))
        self._rhz[0] = model.thresholds
        self._rhz[1] = model.weights
        self._r, self._h, self._z = self._rhz  # C-contiguous rows
        self.kernel_args = (self._rhz,)
        """``(rhz,)``: thresholds, weights and state as the rows of one array, for a caller
        fusing kernels (:mod:`piezo_hil.chain`), which pays for each array it is passed; the
        stage's own, updated in place, never replaced."""
        self.reset(state)

    @classmethod
    def inverse_of(cls, model: PIModel, direct_state=None) -> PIStage:
        """The compensator for ``model``: its inverse, from the matched state.

        Parameters
        ----------
        model : PIModel
            The direct model (V -> um) to cancel.
        direct_state : array_like, shape (n,), optional
            The direct model's (actuator's) operator state; zeros (rest) by default.

        Raises
        ------
        ModelError
            If ``model`` has no inverse or ``direct_state`` is not reachable.
        """
        inv = model.inverse()
        state = None if direct_state is None else model.inverse_state(direct_state)
        return cls(inv, state)

    @property
    def model(self) -> PIModel:
        """The model this stage evaluates."""
        return self._model

    @property
    def state(self) -> np.ndarray:
        """A copy of the operator outputs ``z`` (shape (n,))."""
        return self._z.copy()

    def reset(self, state=None) -> None:
        """Set the operator state to ``state`` (zeros by default).

        Raises
        ------
        ModelError
            If ``state`` has the wrong length or non-finite values.
        """
        if state is None:
            self._z[:] = 0.0
            return
        z = np.asarray(state, dtype=np.float64)
        if z.shape != self._z.shape:
            raise ModelError(f"state: expected shape {self._z.shape}, got {z.shape}")
        if not np.all(np.isfinite(z)):
            i = int(np.flatnonzero(~np.isfinite(z))[0])
            raise ModelError(f"state[{i}]: must be finite, got {z[i]}")
        self._z[:] = z

    def output(self) -> float:
        """The model output at the current state (the last output sample, or the rest value)."""
        return float(self._h @ self._z)

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """Evaluate one block: ``out[k]`` is the model output for ``x[k]``.

        Parameters
        ----------
        x : ndarray, float64, C-contiguous, shape (N,)
            Input block.
        out : ndarray, float64, C-contiguous, shape (N,)
            Output block (written). Aliasing ``x`` is harmless for this stage.

        Raises
        ------
        ModelError
            If the shapes differ (the only per-call check: it guards the kernel's writes).
        """
        if x.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of x, {x.shape}")
        pi_kernel(x, self._r, self._h, self._z, out)


def carry_play_state(r_old: np.ndarray, z_old: np.ndarray, r_new: np.ndarray) -> np.ndarray:
    """The actuator-state estimate for a new model's thresholds, from the old model's.

    A play operator's state depends only on its threshold and the voltage history, and is
    1-Lipschitz in the threshold: equal thresholds (a recalibration over the same range)
    carry over exactly; other thresholds are interpolated, and beyond the last old one
    decay with slope 1 towards 0, so the state stays reachable (``|z_i - z_{i-1}| <=
    r_i - r_{i-1}``) and the next arm starts from the remanence the old model tracked.
    """
    r_old, z_old, r_new = (np.asarray(a, dtype=np.float64) for a in (r_old, z_old, r_new))
    if r_old.shape == r_new.shape and np.array_equal(r_old, r_new):
        return z_old.copy()
    z = np.interp(r_new, r_old, z_old)
    beyond = r_new > r_old[-1]
    z[beyond] = np.sign(z_old[-1]) * np.maximum(np.abs(z_old[-1]) - (r_new[beyond] - r_old[-1]), 0.0)
    return z
