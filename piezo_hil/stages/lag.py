"""The amplifier's first-order lag per sample, and its exact inverse.

The amplifier follows a held command ``u`` with time constant ``tau``; sampled every ``dt``
(the simulated cantilever's exact discretisation):

    y[k+1] = y[k] + b (u[k] - y[k]),      b = 1 - exp(-dt / tau).

The direct stage writes ``out[k] = y[k+1]``: the output one sample after input ``k``, the value
the hysteresis sees next. Once within ``1e-13 (1 + |u|)`` of its input it takes the input's value
(a hold settles exactly instead of decaying through subnormal numbers, which also made the
inverse's command dither at 1e-161 V). The inverse maps a desired output sequence ``w`` (``w[k]`` wanted one
sample after command ``k``) to the command, ``u[k] = w[k-1] + (w[k] - w[k-1]) / b``, i.e.
``(w[k] - a w[k-1]) / (1 - a)`` with ``a = 1 - b``; its state is ``w[k-1]`` (the amplifier's
output now), so the inverse from the direct stage's state returns the direct stage's input. It
is causal in the chain because the lag model in front of it makes ``w[k]`` from input ``k``.
Its gain for a jump is ``1 / b`` (8.4 at 20 kHz with the shipped 0.395 ms): the limiter, last in
the chain, bounds what reaches the amplifier.

The stage's one array is ``[b, 1 / b, state]``; :meth:`LagStage.bind` moves it into a view of
a larger array, so a fused chain passes one array for several stages.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.stages.packed import PackedStage

__all__ = ["LagStage", "lag_kernel", "lag_inverse_kernel", "lag_rate", "LAG_SIZE"]

LAG_SIZE = 3
"""Length of a lag stage's array: ``[b, 1 / b, state]``."""
_SNAP = 1e-13  # |input - output| below this (relative to 1 + |input|): the lag has settled on the input


def lag_rate(time_constant_s: float, sample_rate_hz: float) -> float:
    """``b = 1 - exp(-dt / tau)`` (``-expm1``: exact for a short lag, no cancellation).

    Raises
    ------
    ModelError
        If ``time_constant_s`` is not finite and ``> 0`` or ``sample_rate_hz`` not finite and ``> 0``.
    """
    for name, value in (("time_constant_s", time_constant_s), ("sample_rate_hz", sample_rate_hz)):
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
            raise ModelError(f"lag {name}: must be a finite number > 0, got {value!r}")
    return -math.expm1(-1.0 / (float(sample_rate_hz) * float(time_constant_s)))


def _lag_kernel_py(x, p, out):
    """``out[k] = y[k+1] = y[k] + b (x[k] - y[k])``; ``p = [b, 1/b, y]`` (``y`` updated). ``out`` may be ``x``."""
    b = p[0]
    y = p[2]
    for k in range(x.shape[0]):
        xk = x[k]
        d = xk - y
        if abs(d) <= _SNAP * (1.0 + abs(xk)):
            y = xk  # settled: without this a hold at 0 decays through 1e-300 and subnormals forever
        else:
            y = y + b * d
        out[k] = y
    p[2] = y


lag_kernel = njit(cache=True)(_lag_kernel_py)


def _lag_inverse_kernel_py(x, p, out):
    """``out[k] = w + (x[k] - w) / b``, then ``w = x[k]``; ``p = [b, 1/b, w]`` (``w`` updated). ``out`` may be ``x``."""
    inv_b = p[1]
    w = p[2]
    for k in range(x.shape[0]):
        xk = x[k]
        out[k] = w + (xk - w) * inv_b
        w = xk
    p[2] = w


lag_inverse_kernel = njit(cache=True)(_lag_inverse_kernel_py)


class LagStage(PackedStage):
    """The amplifier's lag (or its exact inverse) per sample, with its state.

    Parameters
    ----------
    time_constant_s : float
        ``tau`` (s), > 0.
    sample_rate_hz : float
        Loop rate (Hz), > 0.
    state : float
        The amplifier's output now (V, or um for a lag model of the deflection); default 0.
    inverse : bool
        The inverse (desired output -> command) instead of the lag.

    Raises
    ------
    ModelError
        For a bad time constant, rate or state.

    Examples
    --------
    >>> lag, inv = LagStage(4e-4, 20000.0), LagStage(4e-4, 20000.0, inverse=True)
    >>> y, u = np.empty(3), np.empty(3)
    >>> lag.process(np.array([1.0, 1.0, 2.0]), y); inv.process(y, u)
    >>> np.round(u, 12).tolist()
    [1.0, 1.0, 2.0]
    """

    __slots__ = ("_p", "_inverse", "_tau", "kernel_args")

    _kernels = (lag_kernel, lag_inverse_kernel)

    def __init__(self, time_constant_s: float, sample_rate_hz: float, state: float = 0.0, *,
                 inverse: bool = False) -> None:
        b = lag_rate(time_constant_s, sample_rate_hz)
        self._tau = float(time_constant_s)
        self._inverse = bool(inverse)
        self._p = np.array([b, 1.0 / b, 0.0])
        self.kernel_args = (self._p,)
        """``(p,)``: ``[b, 1/b, state]``, for a caller fusing kernels; updated in place."""
        self.reset(state)

    @property
    def inverse(self) -> bool:
        """True for the inverse (desired output -> command)."""
        return self._inverse

    @property
    def time_constant_s(self) -> float:
        """``tau`` (s)."""
        return self._tau

    @property
    def rate(self) -> float:
        """``b = 1 - exp(-dt / tau)``."""
        return float(self._p[0])

    @property
    def state(self) -> np.ndarray:
        """A copy of the state: ``[the lag's output now]``."""
        return self._p[2:].copy()

    def reset(self, state: float = 0.0) -> None:
        """Set the lag's output now (the inverse's: the output its last command leads to).

        Raises
        ------
        ModelError
            If ``state`` is not finite.
        """
        v = float(state)
        if not math.isfinite(v):
            raise ModelError(f"lag state: must be finite, got {state!r}")
        self._p[2] = v
