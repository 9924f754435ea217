"""Input shaper stage: a sparse FIR filter over a ring buffer of past inputs.

The shaper's impulse times become integer sample delays and weights
(:func:`piezo_hil.shaping.discretize_shaper`, exact on the design mode by default). Each
output sample is ``sum_k weights[k] * x[n - delays[k]]``. The ring buffer holds the last
``history`` inputs, so a new shaper can take over the same history (:meth:`with_shaper`):
after a constant input the switch is bumpless, since every shaper's weights sum to 1.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaping import DISCRETIZE_METHODS
from piezo_hil.numerics.shaping import Shaper
from piezo_hil.numerics.shaping import discretize_shaper

__all__ = ["ShaperStage", "shaper_kernel", "MAX_HISTORY"]


def _shaper_kernel_py(x, delays, weights, ring, pos_arr, out):
    """Shape one block.

    Parameters
    ----------
    x : ndarray, float64, shape (N,)
        Input samples (any unit, e.g. um).
    delays : ndarray, int64, shape (M,)
        Tap delays in samples, each ``< ring.shape[0]``.
    weights : ndarray, float64, shape (M,)
        Tap weights.
    ring : ndarray, float64, shape (L,)
        Past inputs; ``ring[pos_arr[0]]`` is the newest. Updated in place.
    pos_arr : ndarray, int64, shape (1,)
        Index of the newest input in ``ring``. Updated in place.
    out : ndarray, float64, shape (N,)
        Shaped output. Each input is stored before its output is written, so ``out`` may
        alias ``x``. Only ``min(len(x), len(out))`` samples are processed.
    """
    n = min(x.shape[0], out.shape[0])
    size = ring.shape[0]
    taps = delays.shape[0]
    pos = pos_arr[0]
    for i in range(n):
        pos += 1
        if pos == size:
            pos = 0
        ring[pos] = x[i]
        acc = 0.0
        for k in range(taps):
            j = pos - delays[k]
            if j < 0:
                j += size
            acc += weights[k] * ring[j]
        out[i] = acc
    pos_arr[0] = pos


shaper_kernel = njit(cache=True)(_shaper_kernel_py)

MAX_HISTORY = 1 << 22
"""Longest ring buffer a stage allocates (samples: 32 MiB, 3.5 min at 20 kHz)."""


def _check_taps(name: str, delays: np.ndarray, weights: np.ndarray, history: int) -> None:
    """Refuse taps the kernel could not index safely: every ``ring[pos - delay]`` (wrapped
    once) is inside the ring iff ``0 <= delay < history``; weights must be finite."""
    if delays.ndim != 1 or delays.shape != weights.shape or delays.size == 0 or delays.dtype != np.int64:
        raise ModelError(f"shaper {name!r}: delays {delays.dtype}{delays.shape} and weights {weights.shape} "
                         "must be non-empty int64 / float64 arrays of equal length")
    if delays[0] < 0 or np.any(np.diff(delays) <= 0):
        raise ModelError(f"shaper {name!r}: delays {delays.tolist()} must be >= 0 and strictly increasing")
    if delays[-1] >= history:
        raise ModelError(
            f"history = {history} samples must exceed the largest delay "
            f"{int(delays[-1])} samples of shaper {name!r}"
        )
    if not np.all(np.isfinite(weights)):
        raise ModelError(f"shaper {name!r}: weights {weights.tolist()} must be finite")


class ShaperStage:
    """Per-sample input shaper.

    Parameters
    ----------
    shaper : Shaper
        The impulse sequence (see :func:`piezo_hil.shaping.shaper`).
    sample_rate_hz : float
        Loop sample rate in Hz.
    history : int
        Ring-buffer length in samples, at most :data:`MAX_HISTORY`; must exceed the largest
        tap delay (4096 samples is 205 ms at 20 kHz).
    method : {"vector", "linear", "nearest"}
        Discretisation of impulse times (:func:`piezo_hil.shaping.discretize_shaper`).

    Raises
    ------
    ModelError
        For a history outside ``[1, MAX_HISTORY]`` or not above the largest delay, a
        negative or non-increasing delay, or a non-finite weight: so every index the kernel
        reads, ``pos - delay`` wrapped once, lies inside the ring.

    Notes
    -----
    ``process`` is the hot path: one kernel call, no checks. ``x`` and ``out`` must be
    float64, C-contiguous and of equal length (the kernel never writes past either).

    Examples
    --------
    >>> from piezo_hil.shaping import shaper
    >>> stage = ShaperStage(shaper("zv", 3092.0, 0.029), 20_000.0)
    >>> x = np.ones(40); out = np.empty(40)
    >>> stage.process(x, out)
    >>> round(float(out[0]), 4), round(float(out[-1]), 12)
    (0.5221, 1.0)
    """

    def __init__(
        self,
        shaper: Shaper,
        sample_rate_hz: float,
        history: int = 4096,
        method: str = "vector",
    ) -> None:
        if not isinstance(shaper, Shaper):
            raise ModelError(f"shaper must be a Shaper, got {type(shaper).__name__}")
        if method not in DISCRETIZE_METHODS:
            raise ModelError(f"method = {method!r}; valid methods: {', '.join(DISCRETIZE_METHODS)}")
        delays, weights = discretize_shaper(shaper, sample_rate_hz, method)
        if isinstance(history, bool) or not isinstance(history, (int, np.integer)):
            raise ModelError(f"history = {history!r} must be an integer number of samples")
        if not 1 <= history <= MAX_HISTORY:
            raise ModelError(f"history = {history} samples is outside [1, {MAX_HISTORY}] samples")
        _check_taps(shaper.name, delays, weights, int(history))
        self._shaper = shaper
        self._fs = float(sample_rate_hz)
        self._method = method
        taps = len(delays)
        # two arrays, [pos, delays...] and [weights..., ring...], the kernel's four are views:
        # a fused kernel (piezo_hil.chain) pays for each array it is passed
        self._ints = np.zeros(1 + taps, dtype=np.int64)
        self._floats = np.zeros(taps + int(history), dtype=np.float64)
        self._pos, self._delays = self._ints[:1], self._ints[1:]
        self._weights, self._ring = self._floats[:taps], self._floats[taps:]
        self._delays[:] = delays
        self._weights[:] = weights
        self._kernel = shaper_kernel
        self.kernel_args = (self._ints, self._floats)
        """``([pos, delays...], [weights..., ring...])``: the arrays of :func:`shaper_kernel`
        packed, for a caller fusing kernels (:mod:`piezo_hil.chain`); the stage's own, updated
        in place, never replaced."""

    # ----------------------------------------------------------------- hot path

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """Shape one block ``x`` into ``out`` (equal length float64 arrays)."""
        self._kernel(x, self._delays, self._weights, self._ring, self._pos, out)

    # ----------------------------------------------------------------- state

    def reset(self, value: float = 0.0) -> None:
        """Fill the input history with ``value``.

        Starting at a non-zero setpoint with ``reset(setpoint)`` makes the first outputs
        equal the setpoint (bumpless start) instead of ramping up from 0.
        """
        if not math.isfinite(value):
            raise ModelError(f"reset value = {value!r} must be finite")
        self._ring.fill(float(value))
        self._pos[0] = 0

    @property
    def state(self) -> np.ndarray:
        """Copy of the input history, oldest first, newest last, shape ``(history,)``."""
        return np.roll(self._ring, -(int(self._pos[0]) + 1))

    def _load_history(self, past: np.ndarray) -> None:
        """Load past inputs (oldest first); a shorter record is padded with its oldest value."""
        size = self._ring.shape[0]
        if past.shape[0] >= size:
            self._ring[:] = past[past.shape[0] - size :]
        else:
            self._ring[: size - past.shape[0]] = past[0]
            self._ring[size - past.shape[0] :] = past
        self._pos[0] = size - 1

    def take_history(self, other: ShaperStage) -> None:
        """Continue from ``other``'s input history (the bumpless switch of :meth:`with_shaper`).

        With equal history lengths this copies in place (no allocation: the loop thread
        swaps in a stage built elsewhere); otherwise the newest inputs that fit are taken.
        """
        if other._ring.shape[0] == self._ring.shape[0]:
            self._ring[:] = other._ring
            self._pos[0] = other._pos[0]
        else:
            self._load_history(other.state)

    def with_shaper(self, new_shaper: Shaper) -> ShaperStage:
        """A stage running ``new_shaper`` on this stage's input history.

        The new stage has the same sample rate and discretisation method, and a history at
        least as long as this one (longer if the new shaper needs it). Its first output is
        what it would have produced had it run from the start on the same inputs (within the
        history), so a switch after a constant input is bumpless. This stage is unchanged.
        """
        if not isinstance(new_shaper, Shaper):
            raise ModelError(f"new_shaper must be a Shaper, got {type(new_shaper).__name__}")
        delays, _ = discretize_shaper(new_shaper, self._fs, self._method)
        history = max(self._ring.shape[0], int(delays[-1]) + 1)
        stage = ShaperStage(new_shaper, self._fs, history, self._method)
        stage.take_history(self)
        return stage

    # ----------------------------------------------------------------- read-only views

    @property
    def shaper(self) -> Shaper:
        """The continuous impulse sequence."""
        return self._shaper

    @property
    def sample_rate_hz(self) -> float:
        """Sample rate in Hz."""
        return self._fs

    @property
    def method(self) -> str:
        """Discretisation method."""
        return self._method

    @property
    def history(self) -> int:
        """Ring-buffer length in samples."""
        return int(self._ring.shape[0])

    @property
    def delays(self) -> np.ndarray:
        """Copy of the tap delays (samples, int64)."""
        return self._delays.copy()

    @property
    def weights(self) -> np.ndarray:
        """Copy of the tap weights (sum 1)."""
        return self._weights.copy()

    @property
    def delay_s(self) -> float:
        """Largest tap delay in s (the shaper's added lag)."""
        return float(self._delays[-1]) / self._fs

    def __repr__(self) -> str:
        return (
            f"ShaperStage({self._shaper.name!r}, {self._fs:g} Hz, taps={self._delays.size}, "
            f"delay={self._delays[-1]} samples)"
        )
