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
from piezo_hil.numerics.records import as_record

__all__ = ["SecondOrder", "DiscreteStateSpace", "SecondOrderFit", "identify_second_order", "lagged_step"]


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
        Fitted output before the step and asymptote (output units).
    t_step : float
        Step time in s.
    omega_d, sigma : float
        Damped frequency (rad/s) and decay rate (1/s) of the fitted model.
    fit_start_s : float
        Start of the fitted window, in s after the step (negative: pre-step samples included).
    residual_rms : float
        RMS of the fit residual (output units): about the sensor noise for a good fit.
    n_points : int
        Samples in the fitted window.
    tau_s : float
        Time constant of the first-order lag (the amplifier) in front of D(s), in s (0: none seen).
    omega_n_std, zeta_std, tau_std_s, gain_std : float
        Standard uncertainties of the fitted parameters (from the Jacobian at the solution and the
        residual's variance; white noise assumed), in the parameters' units.
    method : str
        ``"whole response"`` (the lagged model fits the whole record to the noise) or ``"free
        oscillation"`` (it does not, e.g. hysteresis shapes the rise: ``omega_n`` and ``zeta`` come
        from the free oscillation after the lag, ``tau`` is the lag that fits the rise best).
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
    tau_s: float = 0.0
    omega_n_std: float = 0.0
    zeta_std: float = 0.0
    tau_std_s: float = 0.0
    gain_std: float = 0.0
    method: str = "whole response"

    @property
    def model(self) -> SecondOrder:
        """The identified :class:`SecondOrder` (without the lag; see :attr:`tau_s`)."""
        return SecondOrder(self.omega_n, self.zeta, self.gain)


# What identify_second_order accepts (see its Raises section).
MAX_RESIDUAL_FRACTION = 0.01  # residual rms / step amplitude
MAX_OMEGA_N_REL_STD = 0.01 / 3  # 3 standard uncertainties inside the 1 % target
MAX_ZETA_REL_STD = 0.05 / 3  # 3 inside 5 %
MIN_SAMPLES_PER_PERIOD = 5.0  # 2 pi / (omega_n dt)
ZETA_MAX = 0.99
LACK_OF_FIT_RATIO = 1.3  # whole-response residual rms / noise
_FIT_POINTS = 2000  # samples of the grid and the multi-start fits


def lagged_step(t, omega_n: float, zeta, tau: float):
    """Unit-step response of ``D(s) / (tau s + 1)`` (unit gain) at ``t`` in s, 0 for ``t < 0``.

    ``0 < zeta < 1`` and ``tau >= 0`` (0: no lag). ``omega_n`` (and ``zeta``) may be arrays
    broadcasting against ``t``. Sampled at the instants of a zero-order-hold step this is the
    exact discretised model.
    """
    t = np.asarray(t, dtype=float)
    tc = np.maximum(t, 0.0)
    wn = np.asarray(omega_n, dtype=float)
    zeta = np.asarray(zeta, dtype=float)
    sigma = zeta * wn
    wd = wn * np.sqrt(1.0 - zeta * zeta)
    # partial fractions: 1 + A exp(-t/tau) + exp(-sigma t) (B cos wd t + C sin wd t), with
    # y(0) = y'(0) = 0; written so that tau -> 0 is continuous
    q = 1.0 - 2.0 * sigma * tau + (wn * tau) ** 2  # (1 - sigma tau)^2 + (wd tau)^2 > 0
    a_coef = -((wn * tau) ** 2) / q
    a_over_tau = -wn * wn * tau / q
    b_coef = -1.0 - a_coef
    c_coef = (a_over_tau + sigma * b_coef) / wd
    y = 1.0 + np.exp(-sigma * tc) * (b_coef * np.cos(wd * tc) + c_coef * np.sin(wd * tc))
    if tau > 0.0:
        with np.errstate(over="ignore"):  # tau -> 0: exp(-inf) = 0
            y = y + a_coef * np.exp(-tc / tau)
    return np.where(t >= 0.0, y, 0.0)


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


def _log_decrement(tt: np.ndarray, e: np.ndarray, delta: float) -> tuple[float, float] | None:
    """``(omega_n, zeta)`` from the zero crossings' period and the peaks' decay, or None."""
    cross = np.empty(0)
    for frac in (0.02, 0.005):
        cross = _crossings(tt, e, frac * abs(delta))
        if cross.size >= 5:
            break
    if cross.size < 5:
        return None
    wd = math.pi / np.polyfit(np.arange(cross.size - 1), cross[1:], 1)[0]
    peaks_t, peaks_a = [], []
    for a, b in zip(cross[:-1], cross[1:]):
        seg = np.nonzero((tt >= a) & (tt <= b))[0]
        if seg.size:
            k = seg[np.argmax(np.abs(e[seg]))]
            peaks_t.append(tt[k])
            peaks_a.append(abs(e[k]))
    slope = np.polyfit(peaks_t[1:], np.log(peaks_a[1:]), 1)[0] if len(peaks_t) >= 3 else 0.0
    sigma = max(-slope, 1e-4 * wd)
    wn = math.hypot(sigma, wd)
    return wn, min(sigma / wn, 0.9)


_ZETA_GRID = np.array([0.005, 0.02, 0.05, 0.1, 0.2, 0.3, 0.42, 0.55, 0.68, 0.8, 0.9])


def _grid_starts(tw, yw, wlo, whi, dt, t_len, extra, n_best=3):
    """Best ``(omega_n, zeta, tau)`` of a grid by variable projection (offset and amplitude solved)."""
    n = tw.size  # every early sample (the transient of a damped rig), then geometrically sparser
    idx = np.unique(np.concatenate((np.arange(min(n, 256)), np.geomspace(min(n, 256), n - 1, 512).astype(int))))
    ts, ys = tw[idx], yw[idx]
    yc = ys - ys.mean()
    syy = float(yc @ yc)
    wgrid = np.geomspace(wlo, whi, int(math.ceil(math.log(whi / wlo) / math.log(1.12))) + 1)
    taus = np.concatenate(([0.0], np.geomspace(dt / 2, max(t_len / 4, dt), 5)))
    rows = []
    for tau in taus:
        for z in _ZETA_GRID:
            s = lagged_step(ts[None, :], wgrid[:, None], z, tau)
            sc = s - s.mean(axis=1, keepdims=True)
            sxx = np.einsum("ij,ij->i", sc, sc)
            sxy = sc @ yc
            cost = syy - sxy * sxy / np.maximum(sxx, 1e-300)
            for k in np.argsort(cost)[:2]:
                rows.append((float(cost[k]), float(wgrid[k]), float(z), float(tau)))
    rows.sort()
    starts, seen = [], []
    for _, w, z, tau in rows:  # distinct basins: omega_n apart by more than 15 %
        if all(abs(math.log(w / w2)) > 0.15 for w2 in seen):
            starts.append((w, z, tau))
            seen.append(w)
        if len(starts) == n_best:
            break
    return list(extra) + starts


def identify_second_order(
    t,
    y,
    *,
    t_step: float | None = None,
    step_size: float = 1.0,
    fit_start_s: float | None = None,
) -> SecondOrderFit:
    """Identify ``omega_n``, ``zeta``, the amplifier lag ``tau`` and the gain from a step response.

    The whole record is fitted by nonlinear least squares with the exact sampled model
    ``y = initial + G s(t)``, ``s`` the unit step response of ``D(s) / (tau s + 1)``
    (:func:`lagged_step`; the rig's amplifier adds a first-order lag, about 0.4 ms, in front
    of D(s)). The fit starts from the best points of a grid over ``(omega_n, zeta, tau)``
    (offset and amplitude solved linearly) and from the zero-crossing period and log
    decrement of the oscillation, and is bounded (``omega_n`` below the Nyquist frequency,
    ``0 < zeta < 0.99``, ``tau >= 0``). The result carries the residual and the parameters'
    standard uncertainties, and is refused (``ModelError``) rather than returned when it
    cannot be trusted; see Raises.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times in s, strictly increasing.
    y : array_like, shape (n,)
        Recorded output (e.g. deflection in um), with noise.
    t_step : float, optional
        Step time in s (the input changes at this sample and is held); default ``t[0]``.
        Samples before it are fitted as the constant ``initial``.
    step_size : float
        Input step amplitude (e.g. in V or um of command), nonzero; the gain is per unit.
    fit_start_s : float, optional
        Fit only the samples from this many s after the step (default: the whole record).

    Returns
    -------
    SecondOrderFit

    Raises
    ------
    ModelError
        Bad arrays; no step; a fitted ``omega_n`` with fewer than ``MIN_SAMPLES_PER_PERIOD``
        samples per period (sample faster); a record shorter than the fitted 2 % settling
        time; a residual rms above ``MAX_RESIDUAL_FRACTION`` of the step (the record is not
        a lagged second-order step response); ``zeta`` at its bound (over- or critically
        damped); or standard uncertainties of ``omega_n`` or ``zeta`` above
        ``MAX_OMEGA_N_REL_STD`` / ``MAX_ZETA_REL_STD`` (not identifiable from this record:
        too noisy, too short, or the lag hides the resonance).
    """
    t, y = as_record(t, y, 20)
    if not isinstance(step_size, (int, float, np.number)) or not math.isfinite(step_size) or step_size == 0:
        raise ModelError(f"step_size = {step_size!r} must be finite and nonzero")
    t0 = float(t[0]) if t_step is None else float(t_step)
    tt = t - t0
    post = tt >= 0.0
    if np.count_nonzero(post) < 20:
        raise ModelError(f"t_step = {t0!r} s leaves fewer than 20 samples after the step")
    initial0 = float(np.mean(y[~post])) if (~post).any() else float(y[0])
    yp = y[post]
    g0 = float(np.mean(yp[-max(yp.size // 10, 1) :]))
    delta = g0 - initial0
    if delta == 0.0:
        raise ModelError("the record shows no step (final value equals initial value)")
    dt = float(np.median(np.diff(t)))
    t_len = float(tt[-1])

    start = float(tt[0]) if fit_start_s is None else float(fit_start_s)
    win = tt >= start
    if np.count_nonzero(win) < 10:
        raise ModelError(f"fit_start_s = {start!r} s leaves fewer than 10 samples")
    tw, yw = tt[win], y[win]

    w_nyq = math.pi / dt
    w_lo = 2.0 * math.pi / t_len
    if not w_lo < w_nyq:
        raise ModelError(f"the record after the step is {t_len!r} s: too short to hold one period")
    guess = _log_decrement(tt[post], yp - g0, delta)
    extra = [] if guess is None else [(min(max(guess[0], w_lo * 1.01), w_nyq * 0.99), guess[1], tau)
                                      for tau in (0.0, 0.3 / guess[0], 1.0 / guess[0])]
    starts = _grid_starts(tw, yw, w_lo, w_nyq, dt, t_len, extra)

    scale = abs(delta)

    def residual_on(ts: np.ndarray, ys: np.ndarray):
        def residual(p: np.ndarray) -> np.ndarray:
            off, amp, lw, z, tau = p
            return (off + amp * lagged_step(ts, math.exp(lw), z, tau) - ys) / scale
        return residual

    lower = np.array([-np.inf, -np.inf, math.log(w_lo), 1e-4, 0.0])
    upper = np.array([np.inf, np.inf, math.log(w_nyq), ZETA_MAX, t_len / 2])
    best = None
    for w, z, tau in starts:  # on a decimated record (>= 8 samples per period), then polished on all
        stride = max(1, min(tw.size // _FIT_POINTS, int(2.0 * math.pi / (w * dt) / 8)))
        coarse = residual_on(tw[::stride], yw[::stride])
        s = lagged_step(tw, w, z, tau)
        amp, off = np.linalg.lstsq(np.column_stack((s, np.ones_like(s))), yw, rcond=None)[0]
        x0 = np.clip(np.array([off, amp, math.log(w), z, tau]), lower, upper)
        x0[3] = min(max(x0[3], 1e-4), ZETA_MAX - 1e-6)
        x0[4] = min(x0[4], upper[4] * 0.999)
        fit = least_squares(coarse, x0, bounds=(lower, upper), x_scale="jac", method="trf",
                            xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
        if best is None or fit.cost < best.cost:
            best = fit
    best = least_squares(residual_on(tw, yw), best.x, bounds=(lower, upper), x_scale="jac", method="trf",
                         xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    whole = _estimate(best, scale)
    off, amp, wn, z, tau = whole.x
    per_period = 2.0 * math.pi / (wn * dt)
    if per_period < MIN_SAMPLES_PER_PERIOD:
        raise ModelError(
            f"omega_n = {wn:.6g} rad/s has {per_period:.3g} samples per period at {1 / dt:.6g} Hz; "
            f"need at least {MIN_SAMPLES_PER_PERIOD:g} (omega_n <= {2 * math.pi / (MIN_SAMPLES_PER_PERIOD * dt):.6g} "
            "rad/s): sample faster"
        )
    if z >= ZETA_MAX * (1 - 1e-6):
        raise ModelError(f"zeta reached its bound {ZETA_MAX}: the response is over- or critically damped, "
                         "no second-order resonance to identify")
    settle = max(math.log(50.0) / (z * wn), math.log(50.0) * tau)
    if t_len < settle:
        raise ModelError(
            f"the record after the step is {t_len * 1e3:.4g} ms, shorter than the fitted 2 % settling time "
            f"{settle * 1e3:.4g} ms (omega_n = {wn:.6g} rad/s, zeta = {z:.4g}, tau = {tau * 1e3:.4g} ms): "
            "record the step longer"
        )
    # Is the transient a lagged second order? Compare the residual with the noise: the residual of the
    # free oscillation after the lag (which a nonlinearity acting before the lag, such as hysteresis,
    # leaves exact), or where there is none, the sample-to-sample scatter of the settled tail.
    free = _fit_free(tw, yw, max(start, 5.0 * tau), tau, wn, z, dt, scale)
    free_ok = free is not None and _identifiable(free)
    tail = yw[tw >= tw[-1] - 0.25 * t_len]
    noise = free.rms if free_ok else float(np.std(np.diff(tail)) / math.sqrt(2.0))
    method = "whole response"
    if whole.rms > LACK_OF_FIT_RATIO * noise:
        if not free_ok:
            raise ModelError(
                f"the step response is not a lagged second order: the residual rms {whole.rms:.4g} is "
                f"{whole.rms / noise:.3g} x the noise {noise:.3g} (bound {LACK_OF_FIT_RATIO:g} x), and the free "
                "oscillation after the lag is too short or too small to identify omega_n and zeta alone"
            )
        method = "free oscillation"
        wn, z = free.x[4], free.x[5]
        off, amp = initial0, free.x[0] - initial0  # the rise is not the model's: its own ends
        lag = _fit_lag(tw, yw, wn, z, off, amp, tau, scale, t_len)
        tau = float(lag.x[0])
        whole = _estimate(lag, scale, fixed=(off, amp, wn, z, free.std))
    if whole.rms > MAX_RESIDUAL_FRACTION * abs(amp) and method == "whole response":
        raise ModelError(
            f"the residual rms {whole.rms:.4g} is {100 * whole.rms / abs(amp):.3g} % of the step (bound "
            f"{100 * MAX_RESIDUAL_FRACTION:g} %): the record is not a lagged second-order step response"
        )
    est = whole if method == "whole response" else free
    if not _identifiable(est):
        wn_rel, z_rel = est.std[est.iw] / wn, est.std[est.iw + 1] / z
        raise ModelError(
            f"omega_n and zeta are not identifiable from this record: standard uncertainties "
            f"{100 * wn_rel:.3g} % of omega_n = {wn:.6g} rad/s (bound {100 * MAX_OMEGA_N_REL_STD:.3g} %) and "
            f"{100 * z_rel:.3g} % of zeta = {z:.4g} (bound {100 * MAX_ZETA_REL_STD:.3g} %), with tau = "
            f"{tau * 1e3:.4g} ms and noise {whole.rms:.3g}: the transient is too short or too small against the "
            "noise (average repeated steps, or sample faster)"
        )
    return SecondOrderFit(
        omega_n=float(wn),
        zeta=float(z),
        gain=float(amp) / float(step_size),
        initial=float(off),
        final=float(off + amp),
        t_step=t0,
        omega_d=float(wn * math.sqrt(1.0 - z * z)),
        sigma=float(z * wn),
        fit_start_s=start if method == "whole response" else float(free.start),
        residual_rms=whole.rms,
        n_points=int(tw.size) if method == "whole response" else int(free.n),
        tau_s=float(tau),
        omega_n_std=float(est.std[est.iw]),
        zeta_std=float(est.std[est.iw + 1]),
        tau_std_s=float(whole.std[4]),
        gain_std=float(whole.std[1]) / abs(float(step_size)),
        method=method,
    )


class _Estimate(NamedTuple):
    x: np.ndarray  # parameters, omega_n in rad/s
    std: np.ndarray  # their standard uncertainties
    rms: float
    n: int
    iw: int  # index of omega_n (zeta follows)
    start: float = 0.0


def _estimate(fit, scale: float, fixed=None, iw: int = 2, start: float = 0.0) -> _Estimate:
    """Parameters and standard uncertainties (white residual assumed) of a fit in log omega_n.

    ``fixed``: ``(off, amp, omega_n, zeta, free-fit stds)`` held fixed by a fit of ``tau``.
    """
    res = fit.fun * scale
    jac = fit.jac * scale
    s2 = float(res @ res) / max(res.size - fit.x.size, 1)
    std = np.sqrt(np.maximum(np.diag(s2 * np.linalg.pinv(jac.T @ jac)), 0.0))
    rms = float(np.sqrt(np.mean(res**2)))
    if fixed is not None:
        off, amp, wn, z, fstd = fixed
        return _Estimate(np.array([off, amp, wn, z, fit.x[0]]), np.array([0.0, fstd[0], *fstd[4:6], std[0]]),
                         rms, res.size, 2, start)
    x = fit.x.copy()
    x[iw] = math.exp(x[iw])
    std[iw] *= x[iw]
    return _Estimate(x, std, rms, res.size, iw, start)


def _identifiable(e: _Estimate) -> bool:
    wn, z = e.x[e.iw], e.x[e.iw + 1]
    return bool(e.std[e.iw] <= MAX_OMEGA_N_REL_STD * wn and e.std[e.iw + 1] <= MAX_ZETA_REL_STD * z)


def _fit_free(tw, yw, t_free, tau, wn0, z0, dt, scale) -> _Estimate | None:
    """Free oscillation ``G + c exp(-t/tau) + exp(-sigma t)(a cos + b sin)`` from ``t_free`` on (tau fixed)."""
    m = tw >= t_free
    if np.count_nonzero(m) < 20 or tw[-1] - t_free < 2.0 * math.pi / wn0:
        return None
    ts, ys = tw[m] - t_free, yw[m]
    lag = np.exp(-(ts + t_free) / tau) if tau > 0.1 * dt else None

    def model(p):
        wn, z = math.exp(p[4]), p[5]
        env = np.exp(-z * wn * ts)
        wd = wn * math.sqrt(1.0 - z * z)
        y = p[0] + env * (p[2] * np.cos(wd * ts) + p[3] * np.sin(wd * ts))
        return y + p[1] * lag if lag is not None else y

    wd0 = wn0 * math.sqrt(1.0 - z0 * z0)
    env = np.exp(-z0 * wn0 * ts)
    cols = [np.ones_like(ts), lag if lag is not None else np.zeros_like(ts), env * np.cos(wd0 * ts),
            env * np.sin(wd0 * ts)]
    lin = np.linalg.lstsq(np.column_stack(cols), ys, rcond=None)[0]
    x0 = np.array([*lin, math.log(wn0), z0])
    fit = least_squares(lambda p: (model(p) - ys) / scale, x0, x_scale="jac", method="trf",
                        bounds=([-np.inf] * 4 + [-np.inf, 1e-5], [np.inf] * 4 + [np.inf, ZETA_MAX]),
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    if lag is None:
        fit.jac[:, 1] = 0.0
    return _Estimate._make(_estimate(fit, scale, iw=4, start=t_free))


def _fit_lag(tw, yw, wn, z, off, amp, tau0, scale, t_len):
    """``tau`` with everything else fixed (the free oscillation's ``omega_n``, ``zeta``, final value)."""
    return least_squares(lambda p: (off + amp * lagged_step(tw, wn, z, p[0]) - yw) / scale,
                         np.array([min(tau0, t_len / 2 * 0.999)]), x_scale="jac", method="trf",
                         bounds=([0.0], [t_len / 2]),
                         xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
