"""Second-order dynamic part D(s) of the cantilever (paper eq. 1) and its identification.

``D(s) = gain / (s^2 / omega_n^2 + 2 zeta s / omega_n + 1)`` (the paper writes ``p`` for
``s``). :class:`SecondOrder` gives the analytic step and impulse responses, the frequency
response and exact zero-order-hold matrices for a numba plant kernel;
:func:`identify_second_order` recovers ``omega_n``, ``zeta`` and the static gain from a
recorded step response.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from piezo_hil.errors import ModelError

__all__ = ["SecondOrder", "DiscreteStateSpace", "SecondOrderFit", "identify_second_order"]


class DiscreteStateSpace(NamedTuple):
    """Exact ZOH discretisation ``x[k+1] = Ad x[k] + Bd u[k]``, ``y[k] = C x[k] + D u[k]``.

    State ``x = (y, dy/dt)`` in output units and output units per s.
    """

    Ad: np.ndarray  # (2, 2)
    Bd: np.ndarray  # (2,)
    C: np.ndarray  # (2,)
    D: float


def _positive(name: str, value: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (
        math.isfinite(value) and value > 0
    ):
        raise ModelError(f"{name} = {value!r}{unit} must be a finite value > 0")
    return float(value)


@dataclass(frozen=True)
class SecondOrder:
    """``D(s) = gain * omega_n^2 / (s^2 + 2 zeta omega_n s + omega_n^2)``.

    Parameters
    ----------
    omega_n : float
        Natural frequency in rad/s, > 0 (paper: 3092).
    zeta : float
        Damping ratio, >= 0 (paper: 0.029). Under-, critically and over-damped are handled.
    gain : float
        Static gain (output units per input unit), finite.

    Examples
    --------
    >>> d = SecondOrder(3092.0, 0.029)
    >>> round(float(d.step(np.pi / d.omega_d)), 3)  # first peak: 1 + exp(-zeta pi / sqrt(1-zeta^2))
    1.913
    """

    omega_n: float
    zeta: float
    gain: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "omega_n", _positive("omega_n", self.omega_n, " rad/s"))
        z = self.zeta
        if isinstance(z, bool) or not isinstance(z, (int, float, np.number)) or not (
            math.isfinite(z) and z >= 0
        ):
            raise ModelError(f"zeta = {z!r} must be a finite value >= 0")
        object.__setattr__(self, "zeta", float(z))
        if not isinstance(self.gain, (int, float, np.number)) or not math.isfinite(self.gain):
            raise ModelError(f"gain = {self.gain!r} must be finite")
        object.__setattr__(self, "gain", float(self.gain))

    @property
    def sigma(self) -> float:
        """Decay rate ``zeta * omega_n`` in 1/s."""
        return self.zeta * self.omega_n

    @property
    def omega_d(self) -> float:
        """Damped frequency ``omega_n sqrt(1 - zeta^2)`` in rad/s (0 if not underdamped)."""
        return self.omega_n * math.sqrt(max(0.0, 1.0 - self.zeta**2))

    @property
    def damped_period_s(self) -> float:
        """``2 pi / omega_d`` in s (inf if not underdamped)."""
        return 2.0 * math.pi / self.omega_d if self.zeta < 1.0 else math.inf

    @property
    def overshoot_fraction(self) -> float:
        """Step overshoot ``exp(-zeta pi / sqrt(1 - zeta^2))`` (0 if not underdamped)."""
        if self.zeta >= 1.0:
            return 0.0
        return math.exp(-self.zeta * math.pi / math.sqrt(1.0 - self.zeta**2))

    @property
    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` polynomial coefficients in ``s``, highest power first."""
        w = self.omega_n
        return np.array([self.gain * w * w]), np.array([1.0, 2.0 * self.zeta * w, w * w])

    def step(self, t):
        """Unit-step response ``gain * (1 - ...)`` at times ``t`` in s (0 for ``t < 0``)."""
        t = np.asarray(t, dtype=float)
        tc = np.maximum(t, 0.0)
        w, z = self.omega_n, self.zeta
        if z < 1.0:
            wd, s = self.omega_d, self.sigma
            y = 1.0 - np.exp(-s * tc) * (np.cos(wd * tc) + (s / wd) * np.sin(wd * tc))
        elif z == 1.0:
            y = 1.0 - np.exp(-w * tc) * (1.0 + w * tc)
        else:
            r = w * math.sqrt(z * z - 1.0)
            p1, p2 = -z * w + r, -z * w - r  # both negative
            y = 1.0 + (p2 * np.exp(p1 * tc) - p1 * np.exp(p2 * tc)) / (p1 - p2)
        return self.gain * np.where(t >= 0.0, y, 0.0)

    def impulse(self, t):
        """Impulse response (derivative of :meth:`step`) at ``t`` in s, in gain/s."""
        t = np.asarray(t, dtype=float)
        tc = np.maximum(t, 0.0)
        w, z = self.omega_n, self.zeta
        if z < 1.0:
            wd = self.omega_d
            h = w * w / wd * np.exp(-self.sigma * tc) * np.sin(wd * tc)
        elif z == 1.0:
            h = w * w * tc * np.exp(-w * tc)
        else:
            r = w * math.sqrt(z * z - 1.0)
            p1, p2 = -z * w + r, -z * w - r
            h = w * w * (np.exp(p1 * tc) - np.exp(p2 * tc)) / (p1 - p2)
        return self.gain * np.where(t >= 0.0, h, 0.0)

    def frequency_response(self, omega):
        """Complex ``D(j omega)`` at angular frequencies ``omega`` in rad/s."""
        w = np.asarray(omega, dtype=float)
        wn = self.omega_n
        return self.gain * wn * wn / (wn * wn - w * w + 2j * self.zeta * wn * w)

    def discretize(self, sample_rate_hz: float) -> DiscreteStateSpace:
        """Exact zero-order-hold matrices at ``sample_rate_hz`` (Hz), via ``expm``.

        Returns
        -------
        DiscreteStateSpace
            ``(Ad, Bd, C, D)``: with a held input the sampled output equals :meth:`step`
            (times the input) at every sample, to rounding.
        """
        dt = 1.0 / _positive("sample_rate_hz", sample_rate_hz, " Hz")
        w = self.omega_n
        m = np.zeros((3, 3))
        m[0, 1] = 1.0
        m[1, 0] = -w * w
        m[1, 1] = -2.0 * self.zeta * w
        m[1, 2] = self.gain * w * w
        e = expm(m * dt)
        return DiscreteStateSpace(
            np.ascontiguousarray(e[:2, :2]), np.ascontiguousarray(e[:2, 2]), np.array([1.0, 0.0]), 0.0
        )


@dataclass(frozen=True)
class SecondOrderFit:
    """Result of :func:`identify_second_order`.

    Attributes
    ----------
    omega_n : float
        Natural frequency in rad/s.
    zeta : float
        Damping ratio.
    gain : float
        Static gain ``(final - initial) / step_size``.
    initial, final : float
        Output before the step and fitted asymptote (output units).
    t_step : float
        Step time in s.
    omega_d, sigma : float
        Fitted damped frequency (rad/s) and decay rate (1/s).
    fit_start_s : float
        Start of the fitted window, in s after the step.
    residual_rms : float
        RMS of the fit residual (output units): about the sensor noise for a good fit.
    n_points : int
        Samples in the fitted window.
    """

    omega_n: float
    zeta: float
    gain: float
    initial: float
    final: float
    t_step: float
    omega_d: float
    sigma: float
    fit_start_s: float
    residual_rms: float
    n_points: int

    @property
    def model(self) -> SecondOrder:
        """The identified :class:`SecondOrder`."""
        return SecondOrder(self.omega_n, self.zeta, self.gain)


def _crossings(tt: np.ndarray, e: np.ndarray, h: float) -> np.ndarray:
    """Zero-crossing times of ``e`` with hysteresis ``h`` (noise-proof), interpolated."""
    state = np.where(e > h, 1, np.where(e < -h, -1, 0))
    idx = np.nonzero(state)[0]
    if idx.size < 2:
        return np.empty(0)
    flips = np.nonzero(np.diff(state[idx]))[0]
    times = []
    sign = np.signbit(e)
    for f in flips:
        a, b = idx[f], idx[f + 1]
        changes = np.nonzero(sign[a:b] != sign[a + 1 : b + 1])[0]
        j = a + changes[-1]
        times.append(tt[j] - e[j] * (tt[j + 1] - tt[j]) / (e[j + 1] - e[j]))
    return np.array(times)


def identify_second_order(
    t,
    y,
    *,
    t_step: float | None = None,
    step_size: float = 1.0,
    fit_start_s: float | None = None,
) -> SecondOrderFit:
    """Identify ``omega_n``, ``zeta`` and the static gain from a recorded step response.

    The oscillation period and decay envelope carry ``omega_n`` and ``zeta``; the early
    transient does not (the rig's amplifier adds a first-order lag of about 0.43 ms in
    front of D(s) that changes the rise and the first overshoot but not the free
    oscillation). So the free response ``y = G + exp(-sigma t)(a cos omega_d t + b sin
    omega_d t)`` is fitted by nonlinear least squares on the record from the second
    extremum on (at the first peak the lag's own transient has not died out: starting
    there biases zeta by about -0.6 %, half a period later by under 0.1 %), started from
    the period of the zero crossings (with hysteresis against noise) and
    the log decrement of the peaks. Then ``omega_n = sqrt(sigma^2 + omega_d^2)``,
    ``zeta = sigma / omega_n``, ``gain = (G - initial) / step_size``.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times in s, strictly increasing.
    y : array_like, shape (n,)
        Recorded output (e.g. deflection in um), with noise.
    t_step : float, optional
        Step time in s; default ``t[0]``. Samples before it give ``initial`` (their mean),
        otherwise ``initial = y[0]``.
    step_size : float
        Input step amplitude (e.g. in V or um of command), nonzero; the gain is per unit.
    fit_start_s : float, optional
        Start of the fitted window in s after the step; default the second extremum (the
        first undershoot after the first peak).

    Returns
    -------
    SecondOrderFit

    Raises
    ------
    ModelError
        Bad arrays, or fewer than two periods of oscillation above 2 % of the step (an
        overdamped or shaped response has nothing to identify).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size < 20:
        raise ModelError(f"t {t.shape} and y {y.shape} must be equal 1-D arrays of >= 20 samples")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ModelError("t and y must be finite")
    if np.any(np.diff(t) <= 0):
        raise ModelError("t must be strictly increasing")
    if not isinstance(step_size, (int, float, np.number)) or not math.isfinite(step_size) or step_size == 0:
        raise ModelError(f"step_size = {step_size!r} must be finite and nonzero")
    t0 = float(t[0]) if t_step is None else float(t_step)
    pre = t < t0
    post = ~pre
    if np.count_nonzero(post) < 20:
        raise ModelError(f"t_step = {t0!r} s leaves fewer than 20 samples after the step")
    initial = float(np.mean(y[pre])) if pre.any() else float(y[0])
    tt, yy = t[post] - t0, y[post]
    g0 = float(np.mean(yy[-max(yy.size // 10, 1) :]))
    delta = g0 - initial
    if delta == 0.0:
        raise ModelError("the record shows no step (final value equals initial value)")

    e = yy - g0
    cross = np.empty(0)
    for frac in (0.02, 0.005):
        cross = _crossings(tt, e, frac * abs(delta))
        if cross.size >= 5:
            break
    if cross.size < 5:
        raise ModelError(
            f"found {cross.size} zero crossings of the oscillation, need at least 5 "
            "(two periods) to identify omega_n and zeta"
        )
    half = np.polyfit(np.arange(cross.size - 1), cross[1:], 1)[0]
    wd0 = math.pi / half
    peaks_t, peaks_a = [], []
    for a, b in zip(cross[:-1], cross[1:]):
        seg = np.nonzero((tt >= a) & (tt <= b))[0]
        if seg.size:
            k = seg[np.argmax(np.abs(e[seg]))]
            peaks_t.append(tt[k])
            peaks_a.append(abs(e[k]))
    peaks_t, peaks_a = np.array(peaks_t), np.array(peaks_a)
    slope = np.polyfit(peaks_t[1:], np.log(peaks_a[1:]), 1)[0] if peaks_t.size >= 3 else 0.0
    sigma0 = max(-slope, 1e-6 * wd0)

    start = float(peaks_t[1]) if fit_start_s is None else float(fit_start_s)
    win = tt >= start
    if np.count_nonzero(win) < 10:
        raise ModelError(f"fit_start_s = {start!r} s leaves fewer than 10 samples")
    tw, yw = tt[win] - start, yy[win]

    def basis(sigma: float, wd: float) -> np.ndarray:
        env = np.exp(-sigma * tw)
        return np.column_stack((np.ones_like(tw), env * np.cos(wd * tw), env * np.sin(wd * tw)))

    lin = np.linalg.lstsq(basis(sigma0, wd0), yw, rcond=None)[0]
    scale = abs(delta)

    def residual(p: np.ndarray) -> np.ndarray:
        g, a, b, sigma, wd = p
        env = np.exp(-sigma * tw)
        return (g + env * (a * np.cos(wd * tw) + b * np.sin(wd * tw)) - yw) / scale

    fit = least_squares(
        residual,
        np.array([lin[0], lin[1], lin[2], sigma0, wd0]),
        x_scale=np.array([scale, scale, scale, max(sigma0, 1.0), wd0]),
        method="lm",
        xtol=1e-12,
        ftol=1e-12,
    )
    g, _, _, sigma, wd = fit.x
    wd = abs(wd)
    if not (fit.success and sigma >= 0 and wd > 0):
        raise ModelError(f"the oscillation fit failed ({fit.message}); sigma = {sigma!r} 1/s")
    omega_n = math.hypot(sigma, wd)
    rms = float(np.sqrt(np.mean(fit.fun**2))) * scale
    return SecondOrderFit(
        omega_n=omega_n,
        zeta=sigma / omega_n,
        gain=(float(g) - initial) / float(step_size),
        initial=initial,
        final=float(g),
        t_step=t0,
        omega_d=wd,
        sigma=float(sigma),
        fit_start_s=start,
        residual_rms=rms,
        n_points=int(tw.size),
    )
