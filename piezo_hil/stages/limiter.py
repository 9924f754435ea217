"""Output limiter: clamp every voltage sample to the amplifier's range and slew rate.

The last stage before the driver, always on, whatever the commands: a sample is first
clamped to ``[v_min, v_max]``, then its change from the previous output sample to
``+- slew_v_per_s / sample_rate_hz``. A non-finite input (nan, +-inf) holds the previous
output, flagged as clamped: the output is finite whatever the input (the loop faults on it).
Each limited sample gets a flag bit, so telemetry and recordings show where the limits
acted. Because the previous output is always inside the range, the slew-limited value
(between the previous output and the clamped input) is too.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ConfigError, ModelError
from piezo_hil.flags import FLAG_SLEW_LIMITED, FLAG_VOLTAGE_CLAMPED

__all__ = ["LimiterStage", "limiter_kernel", "CLAMPED_FLAG", "SLEW_FLAG"]

CLAMPED_FLAG = FLAG_VOLTAGE_CLAMPED
"""Default bit for a clamped (or non-finite) sample: :data:`piezo_hil.flags.FLAG_VOLTAGE_CLAMPED`."""
SLEW_FLAG = FLAG_SLEW_LIMITED
"""Default bit for a slew-limited sample: :data:`piezo_hil.flags.FLAG_SLEW_LIMITED`."""


def _limiter_kernel_py(x, v_min, v_max, max_step, state, clamped_flag, slew_flag, out, flags):
    """Clamp and slew-limit one block.

    Parameters
    ----------
    x : ndarray, float64, shape (N,)
        Commanded voltage (V).
    v_min, v_max : float
        Range (V), ``v_min < v_max``.
    max_step : float
        Largest change between consecutive output samples (V).
    state : ndarray, float64, shape (1,)
        The previous output sample (V); updated to the last one.
    clamped_flag, slew_flag : int
        Bits OR-ed into ``flags[i]`` where the range / the slew limit acted.
    out : ndarray, float64, shape (N,)
        Limited voltage (V). May alias ``x``.
    flags : ndarray, uint8, shape (N,)
        OR-ed with the bits (not cleared).
    """
    last = state[0]
    for i in range(x.shape[0]):
        v = x[i]
        f = 0
        if not math.isfinite(v):  # nan or +-inf: no command at all, hold (the chain faults)
            f = clamped_flag
            v = last
        elif v < v_min:
            f = clamped_flag
            v = v_min
        elif v > v_max:
            f = clamped_flag
            v = v_max
        d = v - last
        if d > max_step:
            v = last + max_step
            f |= slew_flag
        elif d < -max_step:
            v = last - max_step
            f |= slew_flag
        out[i] = v
        if f:
            flags[i] |= f
        last = v
    state[0] = last


limiter_kernel = njit(cache=True)(_limiter_kernel_py)


class LimiterStage:
    """Voltage range and slew-rate limiter with its last output sample as state.

    Parameters
    ----------
    v_min, v_max : float
        Output range (V).
    slew_v_per_s : float
        Slew-rate limit (V/s), > 0.
    sample_rate_hz : float
        Loop rate (Hz), > 0; the per-sample step is ``slew_v_per_s / sample_rate_hz``.
    initial_v : float
        Output before the first sample (V), inside the range; default 0 V.
    clamped_flag, slew_flag : int
        Flag bits (defaults: the telemetry's ``FLAG_VOLTAGE_CLAMPED``, ``FLAG_SLEW_LIMITED``).

    Raises
    ------
    ConfigError
        Naming the parameter, its value and the bound.

    Examples
    --------
    >>> lim = LimiterStage(-10.0, 10.0, 20000.0, 10000.0)   # 2 V per sample
    >>> out, flags = np.empty(4), np.zeros(4, np.uint8)
    >>> lim.process(np.array([5.0, 5.0, 50.0, -50.0]), out, flags)
    >>> out.tolist(), flags.tolist()
    ([2.0, 4.0, 6.0, 4.0], [4, 4, 6, 6])
    """

    __slots__ = ("_v_min", "_v_max", "_step", "_slew", "_fs", "_params", "_state", "_clamped", "_slew_flag",
                 "_scratch", "kernel_args")

    def __init__(self, v_min: float, v_max: float, slew_v_per_s: float, sample_rate_hz: float,
                 initial_v: float = 0.0, clamped_flag: int = CLAMPED_FLAG, slew_flag: int = SLEW_FLAG) -> None:
        for name, value in (("v_min", v_min), ("v_max", v_max), ("slew_v_per_s", slew_v_per_s),
                            ("sample_rate_hz", sample_rate_hz)):
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ConfigError(f"limiter {name}: must be a finite number, got {value!r}")
        if not v_min < v_max:
            raise ConfigError(f"limiter v_min: {v_min} V must be below v_max = {v_max} V")
        if not slew_v_per_s > 0:
            raise ConfigError(f"limiter slew_v_per_s: must be > 0 V/s, got {slew_v_per_s}")
        if not sample_rate_hz > 0:
            raise ConfigError(f"limiter sample_rate_hz: must be > 0 Hz, got {sample_rate_hz}")
        for name, bit in (("clamped_flag", clamped_flag), ("slew_flag", slew_flag)):
            if not (isinstance(bit, int) and 0 < bit < 256):
                raise ConfigError(f"limiter {name}: must be a uint8 bit mask in 1..255, got {bit!r}")
        self._v_min, self._v_max = float(v_min), float(v_max)
        self._slew, self._fs = float(slew_v_per_s), float(sample_rate_hz)
        self._step = self._slew / self._fs
        self._clamped, self._slew_flag = clamped_flag, slew_flag
        self._params = np.array([self._v_min, self._v_max, self._step, 0.0])
        self._state = self._params[3:]
        self._scratch = np.zeros(0, np.uint8)
        self.kernel_args = (self._params, self._clamped, self._slew_flag)
        """``([v_min, v_max, max_step, last output], clamped_flag, slew_flag)``: the arguments of
        :func:`limiter_kernel` with the state a view of the parameters' array, for a caller
        fusing kernels (:mod:`piezo_hil.chain`); updated in place, never replaced."""
        self.reset(initial_v)

    @property
    def v_min(self) -> float:
        """Lower voltage bound (V)."""
        return self._v_min

    @property
    def v_max(self) -> float:
        """Upper voltage bound (V)."""
        return self._v_max

    @property
    def slew_v_per_s(self) -> float:
        """Slew-rate limit (V/s)."""
        return self._slew

    @property
    def max_step_v(self) -> float:
        """Largest change between consecutive samples (V)."""
        return self._step

    @property
    def last_v(self) -> float:
        """The last output sample (V)."""
        return float(self._state[0])

    @property
    def state(self) -> np.ndarray:
        """A copy of the state: ``[last output sample]`` (V)."""
        return self._state.copy()

    def reset(self, value: float = 0.0) -> None:
        """Set the previous output sample (V).

        Raises
        ------
        ConfigError
            If ``value`` is not finite or outside ``[v_min, v_max]``.
        """
        v = float(value)
        if not (math.isfinite(v) and self._v_min <= v <= self._v_max):
            raise ConfigError(f"limiter initial_v: {value!r} V must be finite and inside [{self._v_min}, {self._v_max}] V")
        self._state[0] = v

    def process(self, x: np.ndarray, out: np.ndarray, flags: np.ndarray | None = None) -> None:
        """Limit one block.

        Parameters
        ----------
        x : ndarray, float64, C-contiguous, shape (N,)
            Commanded voltage (V).
        out : ndarray, float64, C-contiguous, shape (N,)
            Limited voltage (V); may alias ``x``.
        flags : ndarray, uint8, shape (N,), optional
            OR-ed with the clamp / slew bits per sample.

        Raises
        ------
        ModelError
            If the shapes differ (the only per-call check: it guards the kernel's writes).
        """
        if flags is None:
            if self._scratch.shape[0] < x.shape[0]:
                self._scratch = np.zeros(x.shape[0], np.uint8)
            flags = self._scratch[: x.shape[0]]
        if x.shape != out.shape or flags.shape != x.shape:
            raise ModelError(f"out, flags: shapes {out.shape}, {flags.shape} must equal the shape of x, {x.shape}")
        limiter_kernel(x, self._v_min, self._v_max, self._step, self._state, self._clamped, self._slew_flag, out, flags)
