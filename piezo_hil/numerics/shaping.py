"""Input shapers: impulse sequences that cancel a lightly damped mode.

A shaper is a pure function of the mode (``omega_n`` in rad/s, damping ratio ``zeta``)
returning amplitudes and times, as in Klipper's ``shaper_defs.py``. :data:`SHAPERS` is the
registry (builder, impulse count, limits, options); :func:`shaper` checks a request against
it. :func:`residual_vibration`, :func:`sensitivity` and :func:`robustness_band` evaluate a
sequence on a mode, and :func:`discretize_shaper` turns it into integer sample delays and
weights for the per-sample kernel in :mod:`piezo_hil.stages.shaper`.

Residual vibration of a sequence ``(A_i, t_i)`` on a mode ``(omega, zeta)`` (NOTES.md)::

    V = exp(-zeta*omega*t_N) * |sum_i A_i exp(zeta*omega*t_i) exp(j*omega_d*t_i)|

with ``omega_d = omega*sqrt(1 - zeta**2)``: the amplitude of the vibration left after the
last impulse relative to that of a single unit impulse.

The ZV family and MZV are closed forms. The extra-insensitive (EI) shapers are solved
numerically from their defining conditions (Singhose, Seering and Singer), starting from the
exact undamped closed forms and continued in ``zeta``; the solutions agree with the
published damped curve fits (used by Klipper) to about 1e-3.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from scipy.optimize import brentq, root

from piezo_hil.errors import ModelError

__all__ = [
    "Shaper",
    "ShaperSpec",
    "RobustnessBand",
    "SHAPERS",
    "zv_family",
    "shaper",
    "shaper_names",
    "residual_vibration",
    "sensitivity",
    "robustness_band",
    "discretize_shaper",
    "DISCRETIZE_METHODS",
    "MAX_DELAY_SAMPLES",
]

_SUM_TOL = 1e-9


@dataclass(frozen=True)
class Shaper:
    """An impulse sequence.

    Parameters
    ----------
    name : str
        Registry name (``"zv"``, ``"ei"``, ...) or a free label.
    amplitudes : tuple of float
        Impulse amplitudes, summing to 1 (unit static gain).
    times : tuple of float
        Impulse times in s, ``times[0] == 0``, strictly increasing.
    omega_n, zeta : float or None
        The mode the shaper was designed for (rad/s, damping ratio), if known. Needed by
        ``discretize_shaper(..., method="vector")`` and as defaults of :func:`robustness_band`.
    """

    name: str
    amplitudes: tuple[float, ...]
    times: tuple[float, ...]
    omega_n: float | None = field(default=None)
    zeta: float | None = field(default=None)

    def __post_init__(self) -> None:
        a = tuple(float(v) for v in self.amplitudes)
        t = tuple(float(v) for v in self.times)
        object.__setattr__(self, "amplitudes", a)
        object.__setattr__(self, "times", t)
        if len(a) == 0 or len(a) != len(t):
            raise ModelError(
                f"shaper {self.name!r}: amplitudes ({len(a)}) and times ({len(t)}) "
                "must be non-empty and of equal length"
            )
        if not all(math.isfinite(v) for v in a + t):
            raise ModelError(f"shaper {self.name!r}: amplitudes and times must be finite")
        if abs(sum(a) - 1.0) > _SUM_TOL:
            raise ModelError(f"shaper {self.name!r}: amplitudes sum to {sum(a)!r}, must sum to 1")
        if t[0] != 0.0:
            raise ModelError(f"shaper {self.name!r}: times[0] = {t[0]!r} s, must be 0")
        if any(t1 <= t0 for t0, t1 in zip(t, t[1:])):
            raise ModelError(f"shaper {self.name!r}: times {t!r} must be strictly increasing")

    @property
    def duration(self) -> float:
        """Time of the last impulse in s (the delay the shaper adds)."""
        return self.times[-1]

    @property
    def impulses(self) -> int:
        """Number of impulses."""
        return len(self.amplitudes)


@dataclass(frozen=True)
class ShaperSpec:
    """Registry record of a shaper family.

    Attributes
    ----------
    name : str
        Registry key.
    builder : callable
        ``builder(omega_n, zeta, **options) -> (amplitudes, times)``.
    impulses : int
        Number of impulses.
    description : str
        One line, for listings.
    max_zeta : float
        Damping ratio limit (exclusive when ``zeta_inclusive`` is False).
    zeta_inclusive : bool
        Whether ``zeta == max_zeta`` is allowed.
    options : mapping
        ``{option: (default, low, high)}`` accepted keyword options with inclusive bounds.
    """

    name: str
    builder: Callable[..., tuple[Sequence[float], Sequence[float]]]
    impulses: int
    description: str
    max_zeta: float = 1.0
    zeta_inclusive: bool = False
    options: Mapping[str, tuple[float, float, float]] = field(
        default_factory=lambda: MappingProxyType({})
    )


# --------------------------------------------------------------------------- closed forms


def _damped(omega_n: float, zeta: float) -> tuple[float, float]:
    """(K, T_d): the ZV amplitude ratio and half damped period in s."""
    df = math.sqrt(1.0 - zeta * zeta)
    return math.exp(-zeta * math.pi / df), math.pi / (omega_n * df)


_ZV_NAMES = {1: "none", 2: "zv", 3: "zvd", 4: "zvdd"}


def _zv_family_lists(omega_n: float, zeta: float, impulses: int) -> tuple[list[float], list[float]]:
    k, t_d = _damped(omega_n, zeta)
    m = impulses
    norm = (1.0 + k) ** (m - 1)
    amps = [math.comb(m - 1, i) * k**i / norm for i in range(m)]
    return amps, [i * t_d for i in range(m)]


def zv_family(omega_n: float, zeta: float, impulses: int) -> Shaper:
    """The m-impulse shaper of the paper (eq. 5-6, corrected in NOTES.md).

    ``A_i = C(m-1, i-1) K^(i-1) / (1+K)^(m-1)``, ``t_i = (i-1) T_d`` with
    ``T_d = pi / (omega_n sqrt(1-zeta^2))`` and ``K = exp(-zeta pi / sqrt(1-zeta^2))``:
    ZV convolved with itself ``m-1`` times. ``m = 1`` is no shaping, 2 is ZV, 3 ZVD, 4 ZVDD.

    Parameters
    ----------
    omega_n : float
        Natural frequency in rad/s, > 0.
    zeta : float
        Damping ratio in [0, 1).
    impulses : int
        Number of impulses m >= 1.

    Returns
    -------
    Shaper
        Named ``none``, ``zv``, ``zvd``, ``zvdd``, then ``zv`` + ``d`` * (m-2).

    Examples
    --------
    >>> s = zv_family(3092.0, 0.029, 2)
    >>> round(s.amplitudes[0], 4), round(s.times[1] * 1e3, 4)
    (0.5228, 1.0165)
    """
    if isinstance(impulses, bool) or not isinstance(impulses, (int, np.integer)) or impulses < 1:
        raise ModelError(f"impulses = {impulses!r} must be an integer >= 1")
    _check_mode(omega_n, zeta, 1.0, False, "zv_family")
    m = int(impulses)
    amps, times = _zv_family_lists(float(omega_n), float(zeta), m)
    name = _ZV_NAMES.get(m, "zv" + "d" * (m - 2))
    return Shaper(name, tuple(amps), tuple(times), float(omega_n), float(zeta))


def _mzv(omega_n: float, zeta: float) -> tuple[list[float], list[float]]:
    # Klipper's MZV: three impulses over 3/4 of a damped period, vectors at 0, 135, 270 deg.
    df = math.sqrt(1.0 - zeta * zeta)
    k = math.exp(-0.75 * zeta * math.pi / df)
    period = 2.0 * math.pi / (omega_n * df)
    a1 = 1.0 - 1.0 / math.sqrt(2.0)
    amps = [a1, (math.sqrt(2.0) - 1.0) * k, a1 * k * k]
    total = sum(amps)
    return [a / total for a in amps], [0.0, 0.375 * period, 0.75 * period]


# ------------------------------------------------------------- EI family (numerical design)
# Normalised units: design frequency 2*pi rad per unit time, so times are in undamped
# periods and frequencies are ratios r = omega / omega_n.


def _vec(a: np.ndarray, t: np.ndarray, r: float, zeta: float) -> complex:
    s = complex(zeta, math.sqrt(1.0 - zeta * zeta)) * 2.0 * math.pi * r
    return complex(np.sum(a * np.exp(s * t)))


def _vib(a: np.ndarray, t: np.ndarray, r: float, zeta: float) -> float:
    return math.exp(-zeta * 2.0 * math.pi * r * t[-1]) * abs(_vec(a, t, r, zeta))


def _dvib(a: np.ndarray, t: np.ndarray, r: float, zeta: float) -> float:
    """d V / d r."""
    s = complex(zeta, math.sqrt(1.0 - zeta * zeta)) * 2.0 * math.pi
    c = complex(np.sum(a * np.exp(s * r * t)))
    dc = complex(np.sum(a * t * s * np.exp(s * r * t)))
    mag = abs(c)
    w = 2.0 * math.pi * zeta * t[-1]
    return math.exp(-w * r) * (-w * mag + (c.real * dc.real + c.imag * dc.imag) / mag)


def _zero(a: np.ndarray, t: np.ndarray, r: float, zeta: float) -> list[float]:
    c = _vec(a, t, r, zeta)
    return [c.real, c.imag]


def _hump(a: np.ndarray, t: np.ndarray, r: float, zeta: float, vt: float) -> list[float]:
    return [_vib(a, t, r, zeta) - vt, _dvib(a, t, r, zeta)]


def _ei_residual(x: np.ndarray, zeta: float, vt: float) -> list[float]:
    # V(1) = Vtol, zero vibration at r_lo and r_hi, last impulse one damped period.
    a, t = x[0:3], np.array([0.0, x[3], x[4]])
    return (
        [a.sum() - 1.0, _vib(a, t, 1.0, zeta) - vt, t[2] - 1.0 / math.sqrt(1.0 - zeta * zeta)]
        + _zero(a, t, x[5], zeta)
        + _zero(a, t, x[6], zeta)
    )


def _ei_start(vt: float) -> np.ndarray:
    r = math.acos(-(1.0 - vt) / (1.0 + vt)) / math.pi
    return np.array([(1 + vt) / 4, (1 - vt) / 2, (1 + vt) / 4, 0.5, 1.0, r, 2.0 - r])


def _ei2_residual(x: np.ndarray, zeta: float, vt: float) -> list[float]:
    # Zero at the design point, humps of height Vtol either side, zeros beyond them.
    a, t = x[0:4], np.concatenate(([0.0], x[4:7]))
    out = [a.sum() - 1.0] + _zero(a, t, 1.0, zeta)
    out += _hump(a, t, x[7], zeta, vt) + _hump(a, t, x[8], zeta, vt)
    return out + _zero(a, t, x[9], zeta) + _zero(a, t, x[10], zeta)


def _ei2_start(vt: float) -> np.ndarray:
    v2 = vt * vt
    xx = (v2 * (math.sqrt(1.0 - v2) + 1.0)) ** (1.0 / 3.0)
    a1 = (3.0 * xx * xx + 2.0 * xx + 3.0 * v2) / (16.0 * xx)
    # Undamped V(r) = |cos x| |8 a1 cos^2 x - 8 a1 + 1| with x = pi r / 2.
    rz = 2.0 * math.acos(math.sqrt(1.0 - 1.0 / (8.0 * a1))) / math.pi
    rh = 2.0 * math.acos(math.sqrt((8.0 * a1 - 1.0) / (24.0 * a1))) / math.pi
    return np.array([a1, 0.5 - a1, 0.5 - a1, a1, 0.5, 1.0, 1.5, rh, 2 - rh, rz, 2 - rz])


def _ei3_residual(x: np.ndarray, zeta: float, vt: float) -> list[float]:
    # Hump of height Vtol at the design point and either side, four zeros between/beyond.
    a, t = x[0:5], np.concatenate(([0.0], x[5:9]))
    out = [a.sum() - 1.0] + _hump(a, t, 1.0, zeta, vt)
    out += _hump(a, t, x[9], zeta, vt) + _hump(a, t, x[10], zeta, vt)
    for r in x[11:15]:
        out += _zero(a, t, r, zeta)
    return out


def _ei3_start(vt: float) -> np.ndarray:
    a1 = 0.0625 * (1.0 + 3.0 * vt + 2.0 * math.sqrt(2.0 * (vt + 1.0) * vt))
    a2 = 0.25 * (1.0 - vt)
    a3 = 0.5 * (1.0 + vt) - 2.0 * a1
    # Undamped V(r) = |4 a1 c^2 + 2 a2 c + a3 - 2 a1| with c = cos(pi r).
    rh = math.acos(-a2 / (4.0 * a1)) / math.pi
    disc = math.sqrt(4.0 * a2 * a2 - 16.0 * a1 * (a3 - 2.0 * a1))
    r1 = math.acos((-2.0 * a2 + disc) / (8.0 * a1)) / math.pi
    r2 = math.acos((-2.0 * a2 - disc) / (8.0 * a1)) / math.pi
    zeros = sorted([r1, r2, 2.0 - r1, 2.0 - r2])
    return np.array([a1, a2, a3, a2, a1, 0.5, 1.0, 1.5, 2.0, rh, 2.0 - rh, *zeros])


_EI_DESIGNS = {
    "ei": (3, _ei_residual, _ei_start),
    "2hump_ei": (4, _ei2_residual, _ei2_start),
    "3hump_ei": (5, _ei3_residual, _ei3_start),
}


@functools.lru_cache(maxsize=256)
def _ei_normalised(kind: str, zeta: float, vt: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Solve an EI design at (zeta, vt) by continuation from the undamped closed form."""
    n, residual, start = _EI_DESIGNS[kind]
    x = start(vt)
    x_prev, z_prev, z_cur, step = None, 0.0, 0.0, 0.005
    while z_cur < zeta:
        z_next = min(zeta, z_cur + step)
        guess = x if x_prev is None else x + (x - x_prev) * (z_next - z_cur) / (z_cur - z_prev)
        sol = root(residual, guess, args=(z_next, vt), method="hybr", options={"xtol": 1e-13})
        if np.max(np.abs(residual(sol.x, z_next, vt))) > 1e-10:
            step /= 2.0
            if step < 1e-5:
                raise ModelError(
                    f"{kind} design did not converge at zeta = {z_next!r} "
                    f"(vibration_tolerance = {vt!r}); use a smaller zeta"
                )
            continue
        x_prev, z_prev, x, z_cur = x, z_cur, sol.x, z_next
    amps = x[:n] / np.sum(x[:n])
    times = np.concatenate(([0.0], x[n : 2 * n - 1]))
    if np.any(amps <= 0.0) or np.any(np.diff(times) <= 0.0):
        raise ModelError(f"{kind} design at zeta = {zeta!r} is degenerate; use a smaller zeta")
    return tuple(float(v) for v in amps), tuple(float(v) for v in times)


def _ei_builder(kind: str) -> Callable[..., tuple[Sequence[float], Sequence[float]]]:
    def build(omega_n: float, zeta: float, vibration_tolerance: float = 0.05):
        amps, times = _ei_normalised(kind, float(zeta), float(vibration_tolerance))
        period = 2.0 * math.pi / omega_n
        return list(amps), [t * period for t in times]

    build.__name__ = f"_build_{kind}"
    return build


def _zv_builder(m: int) -> Callable[..., tuple[Sequence[float], Sequence[float]]]:
    def build(omega_n: float, zeta: float):
        return _zv_family_lists(omega_n, zeta, m)

    build.__name__ = f"_build_{_ZV_NAMES[m]}"
    return build


_EI_ZETA_MAX = 0.15
_EI_OPTIONS = MappingProxyType({"vibration_tolerance": (0.05, 0.01, 0.10)})

SHAPERS: Mapping[str, ShaperSpec] = MappingProxyType(
    {
        "none": ShaperSpec("none", _zv_builder(1), 1, "no shaping (one unit impulse)"),
        "zv": ShaperSpec("zv", _zv_builder(2), 2, "zero vibration, T_d/2-spaced (paper eq. 5)"),
        "zvd": ShaperSpec("zvd", _zv_builder(3), 3, "zero vibration and derivative (ZV*ZV)"),
        "zvdd": ShaperSpec("zvdd", _zv_builder(4), 4, "zero vibration, two derivatives (ZV*ZV*ZV)"),
        "mzv": ShaperSpec("mzv", _mzv, 3, "modified ZV over 3/4 damped period (Klipper)"),
        "ei": ShaperSpec(
            "ei", _ei_builder("ei"), 3, "extra-insensitive: V = tolerance at the design point",
            _EI_ZETA_MAX, True, _EI_OPTIONS,
        ),
        "2hump_ei": ShaperSpec(
            "2hump_ei", _ei_builder("2hump_ei"), 4, "two-hump EI: V = 0 at design, humps = tolerance",
            _EI_ZETA_MAX, True, _EI_OPTIONS,
        ),
        "3hump_ei": ShaperSpec(
            "3hump_ei", _ei_builder("3hump_ei"), 5, "three-hump EI: three humps = tolerance",
            _EI_ZETA_MAX, True, _EI_OPTIONS,
        ),
    }
)


def shaper_names() -> list[str]:
    """Registry names, in registry order."""
    return list(SHAPERS)


def _check_mode(omega_n: float, zeta: float, max_zeta: float, inclusive: bool, who: str) -> None:
    if not isinstance(omega_n, (int, float, np.number)) or not math.isfinite(omega_n) or omega_n <= 0:
        raise ModelError(f"{who}: omega_n = {omega_n!r} rad/s must be a finite value > 0")
    bad = (
        not isinstance(zeta, (int, float, np.number))
        or not math.isfinite(zeta)
        or zeta < 0
        or (zeta > max_zeta if inclusive else zeta >= max_zeta)
    )
    if bad:
        close = "]" if inclusive else ")"
        raise ModelError(f"{who}: zeta = {zeta!r} is outside [0, {max_zeta!r}{close}")


def shaper(name: str, omega_n: float, zeta: float, **options: float) -> Shaper:
    """Build a registry shaper for the mode ``(omega_n, zeta)``.

    Parameters
    ----------
    name : str
        One of :func:`shaper_names`: ``none, zv, zvd, zvdd, mzv, ei, 2hump_ei, 3hump_ei``.
    omega_n : float
        Design natural frequency in rad/s, > 0.
    zeta : float
        Design damping ratio, in ``[0, spec.max_zeta)`` (``[0, 0.15]`` for the EI family).
    **options
        Only the EI family has one: ``vibration_tolerance`` (fraction, default 0.05,
        within [0.01, 0.10]). Unknown options are rejected.

    Returns
    -------
    Shaper
        With ``omega_n`` and ``zeta`` recorded as the design mode.

    Raises
    ------
    ModelError
        Unknown name (the message lists the valid ones), ``omega_n`` or ``zeta`` out of
        range, unknown option or option out of its bounds.

    Examples
    --------
    >>> s = shaper("zvd", 3092.0, 0.029)
    >>> s.impulses, round(s.duration * 1e3, 3)
    (3, 2.033)
    """
    spec = SHAPERS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise ModelError(f"unknown shaper name {name!r}; valid names: {', '.join(SHAPERS)}")
    _check_mode(omega_n, zeta, spec.max_zeta, spec.zeta_inclusive, f"shaper {name!r}")
    kwargs: dict[str, float] = {}
    for key, value in options.items():
        if key not in spec.options:
            valid = ", ".join(spec.options) or "(none)"
            raise ModelError(f"shaper {name!r}: unknown option {key!r}; valid options: {valid}")
        _, low, high = spec.options[key]
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float, np.number))
            or not low <= value <= high
        ):
            raise ModelError(f"shaper {name!r}: {key} = {value!r} is outside [{low}, {high}]")
        kwargs[key] = float(value)
    amps, times = spec.builder(float(omega_n), float(zeta), **kwargs)
    return Shaper(name, tuple(amps), tuple(times), float(omega_n), float(zeta))


# --------------------------------------------------------------------------- evaluation


def residual_vibration(amplitudes, times, omega, zeta: float):
    """Residual-vibration ratio of an impulse sequence on a mode.

    ``V = exp(-zeta*omega*t_N) |sum_i A_i exp(zeta*omega*t_i) exp(j*omega_d*t_i)|``,
    evaluated as ``|sum_i A_i exp((zeta*omega + j*omega_d)(t_i - t_N))|`` to avoid overflow.

    Parameters
    ----------
    amplitudes, times : array_like, shape (n,)
        Impulse amplitudes and times in s.
    omega : float or array_like
        Natural frequency (or frequencies) of the mode in rad/s, >= 0.
    zeta : float
        Damping ratio of the mode, in [0, 1).

    Returns
    -------
    float or ndarray
        V, same shape as ``omega``. 1 for a single impulse; 0 for a perfect cancellation.
    """
    a = np.asarray(amplitudes, dtype=float)
    t = np.asarray(times, dtype=float)
    if a.ndim != 1 or a.shape != t.shape or a.size == 0:
        raise ModelError(f"amplitudes {a.shape} and times {t.shape} must be equal non-empty (n,)")
    if not math.isfinite(zeta) or not 0.0 <= zeta < 1.0:
        raise ModelError(f"zeta = {zeta!r} is outside [0, 1)")
    w = np.asarray(omega, dtype=float)
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ModelError(f"omega must be finite and >= 0 rad/s, got {omega!r}")
    s = complex(zeta, math.sqrt(1.0 - zeta * zeta))
    phase = np.multiply.outer(w, (t - t[-1])) * s
    v = np.abs(np.exp(phase) @ a)
    return float(v) if w.ndim == 0 else v


def sensitivity(shaper: Shaper, omega_n: float, zeta: float, ratios) -> np.ndarray:
    """Residual vibration of ``shaper`` on modes ``omega = ratios * omega_n``.

    Parameters
    ----------
    shaper : Shaper
    omega_n : float
        Reference frequency in rad/s (usually the design ``shaper.omega_n``). Pass 1.0 to
        give absolute frequencies in rad/s as ``ratios``.
    zeta : float
        Damping ratio of the actual mode.
    ratios : array_like
        Frequency ratios ``omega / omega_n``.

    Returns
    -------
    ndarray
        V at each ratio (the classic sensitivity curve).
    """
    r = np.atleast_1d(np.asarray(ratios, dtype=float))
    return residual_vibration(shaper.amplitudes, shaper.times, r * float(omega_n), zeta)


@dataclass(frozen=True)
class RobustnessBand:
    """Frequency band around the design point where ``V <= tolerance``.

    Attributes
    ----------
    low, high : float
        Band edges as ratios ``omega / omega_n``.
    tolerance : float
        The vibration tolerance used.
    """

    low: float
    high: float
    tolerance: float

    @property
    def width(self) -> float:
        """``high - low`` (ratio)."""
        return self.high - self.low

    @property
    def minus_percent(self) -> float:
        """How far below the design frequency the band reaches, in %."""
        return 100.0 * (1.0 - self.low)

    @property
    def plus_percent(self) -> float:
        """How far above the design frequency the band reaches, in %."""
        return 100.0 * (self.high - 1.0)


def robustness_band(
    shaper: Shaper,
    omega_n: float | None = None,
    zeta: float | None = None,
    tolerance: float = 0.05,
    *,
    r_max: float = 3.0,
    rtol: float = 5e-3,
) -> RobustnessBand:
    """The band of frequency ratios around 1 on which the residual vibration stays low.

    The band is the connected interval containing ``omega / omega_n = 1`` on which
    ``V <= tolerance * (1 + rtol)``. The slack lets a hump that touches the tolerance count
    as inside: a damped EI design meets ``V = tolerance`` at the design point, and its hump
    peaks marginally beside it (4e-5 relative at zeta = 0.03, 2e-3 at 0.15). It moves a band
    edge by a negligible ``tolerance * rtol / |dV/dr|`` (0.02 % for ZV). Found on a grid of
    step 1e-4, then refined by root finding.

    Parameters
    ----------
    shaper : Shaper
    omega_n, zeta : float, optional
        Reference frequency (rad/s) and the mode damping; default the shaper's design mode.
    tolerance : float
        Vibration tolerance (fraction), in (0, 1).
    r_max : float
        Highest ratio searched.
    rtol : float
        Relative slack on the tolerance.

    Returns
    -------
    RobustnessBand

    Raises
    ------
    ModelError
        If the design mode is unknown, ``V`` at the design point exceeds the tolerance, or
        the band reaches ``r_max``.
    """
    omega_n = shaper.omega_n if omega_n is None else omega_n
    zeta = shaper.zeta if zeta is None else zeta
    if omega_n is None or zeta is None:
        raise ModelError(f"shaper {shaper.name!r} has no design mode: pass omega_n and zeta")
    if not 0.0 < tolerance < 1.0:
        raise ModelError(f"tolerance = {tolerance!r} is outside (0, 1)")
    limit = tolerance * (1.0 + rtol)
    v1 = float(sensitivity(shaper, omega_n, zeta, [1.0])[0])
    if v1 > limit:
        raise ModelError(
            f"shaper {shaper.name!r}: V = {v1:.4g} at the design point exceeds "
            f"tolerance = {tolerance!r}; no band"
        )

    def excess(r: float) -> float:
        return float(sensitivity(shaper, omega_n, zeta, [r])[0]) - limit

    step = 1e-4
    edges = []
    for grid in (np.arange(1.0, 1e-3, -step), np.arange(1.0, r_max, step)):
        outside = np.nonzero(sensitivity(shaper, omega_n, zeta, grid) > limit)[0]
        if outside.size == 0:
            raise ModelError(f"band reaches the search limit ({grid[-1]:.4g}); raise r_max")
        k = outside[0]
        edges.append(brentq(excess, grid[k - 1], grid[k], xtol=1e-12))
    return RobustnessBand(min(edges), max(edges), float(tolerance))


# --------------------------------------------------------------------------- discretisation

DISCRETIZE_METHODS = ("vector", "linear", "nearest")

MAX_DELAY_SAMPLES = 1 << 24
"""Largest tap delay :func:`discretize_shaper` produces (samples; 14 min at 20 kHz): far below
the range where float64 sample positions stop being exact integers and int64 casts overflow."""


def discretize_shaper(
    shaper: Shaper,
    sample_rate_hz: float,
    method: str = "vector",
    *,
    omega_n: float | None = None,
    zeta: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Integer sample delays and weights realising ``shaper`` at a sample rate.

    An impulse at ``p = t * fs`` samples with ``k <= p < k+1`` is split between samples ``k``
    and ``k+1`` (an impulse within 1e-9 of a sample is not split):

    - ``"linear"``: weights ``A (1 - tau)`` and ``A tau``, ``tau = p - k``. Keeps the sum
      exactly; leaves a residual of order ``(omega_d / fs)^2`` (0.3 % for ZV at 10 kHz).
    - ``"vector"`` (default, exact): Murphy-Watanabe split. With
      ``z = exp((zeta omega_n + j omega_d) / fs)`` the two weights solve
      ``a + b z = A z^tau``, so each impulse keeps its vibration vector on the design mode;
      that alone raises the sum by ``O((omega_d/fs)^2)``, so a minimum-norm correction on
      all taps then restores ``sum = 1`` while keeping the total vector
      ``sum_k w_k z^(d_k)`` equal to the continuous shaper's. The residual vibration of
      the result at the design mode is that of the continuous shaper (zero for ZV/ZVD/...).
    - ``"nearest"``: rounds each time to the nearest sample (for comparison only: leaves
      2.4 % with ZV at 10 kHz, 3.5 % with ZVD at 20 kHz).

    Equal delays are merged; weights sum to 1.

    Parameters
    ----------
    shaper : Shaper
    sample_rate_hz : float
        Sample rate in Hz; ``"vector"`` needs at least 4 samples per damped period.
    method : {"vector", "linear", "nearest"}
    omega_n, zeta : float, optional
        Design mode for ``"vector"`` (rad/s, damping ratio); default the shaper's.

    Returns
    -------
    delays : ndarray of int64, shape (m,)
        Strictly increasing sample delays, ``delays[0] == 0``, at most :data:`MAX_DELAY_SAMPLES` + 1.
    weights : ndarray of float64, shape (m,)
        Tap weights, summing to 1.

    Raises
    ------
    ModelError
        For an unknown method, a bad sample rate, a shaper lasting more than
        :data:`MAX_DELAY_SAMPLES` samples, or (``"vector"``) an unknown or unsampled design mode.
    """
    if method not in DISCRETIZE_METHODS:
        raise ModelError(f"method = {method!r}; valid methods: {', '.join(DISCRETIZE_METHODS)}")
    fs = sample_rate_hz
    if not isinstance(fs, (int, float, np.number)) or not math.isfinite(fs) or fs <= 0:
        raise ModelError(f"sample_rate_hz = {fs!r} Hz must be a finite value > 0")
    fs = float(fs)
    amps = np.asarray(shaper.amplitudes, dtype=float)
    pos = np.asarray(shaper.times, dtype=float) * fs
    # checked before any cast to int: a huge float casts to INT64_MIN, a negative delay
    # that would index outside any buffer
    if not (np.all(np.isfinite(pos)) and pos[-1] <= MAX_DELAY_SAMPLES):
        raise ModelError(
            f"shaper {shaper.name!r}: duration {shaper.duration!r} s is {pos[-1]!r} samples at {fs!r} Hz, "
            f"more than {MAX_DELAY_SAMPLES} samples"
        )
    if method == "nearest":
        return _merge(np.rint(pos).astype(np.int64), amps)

    k = np.floor(pos)
    tau = pos - k
    snap_up = tau > 1.0 - 1e-9
    k[snap_up] += 1.0
    tau[snap_up | (tau < 1e-9)] = 0.0
    k = k.astype(np.int64)
    split = tau > 0.0
    if method == "linear":
        lo, hi = amps * (1.0 - tau), amps * tau
        return _merge(np.concatenate((k, k[split] + 1)), np.concatenate((lo, hi[split])))

    omega_n = shaper.omega_n if omega_n is None else omega_n
    zeta = shaper.zeta if zeta is None else zeta
    if omega_n is None or zeta is None:
        raise ModelError(
            f"method 'vector' needs the design mode of shaper {shaper.name!r}: pass omega_n "
            "and zeta, or build the shaper with shaper() or zv_family()"
        )
    _check_mode(omega_n, zeta, 1.0, False, "discretize_shaper")
    s = complex(zeta * omega_n, omega_n * math.sqrt(1.0 - zeta * zeta)) / fs
    theta = s.imag
    if theta >= math.pi / 2:
        raise ModelError(
            f"sample_rate_hz = {fs!r} Hz is below the minimum {4 * s.imag * fs / (2 * math.pi):.6g}"
            " Hz (4 samples per damped period) for method 'vector'"
        )
    rho = math.exp(s.real)
    lo = amps * rho**tau * np.sin((1.0 - tau) * theta) / math.sin(theta)
    hi = amps * rho ** (tau - 1.0) * np.sin(tau * theta) / math.sin(theta)
    lo[~split], hi[~split] = amps[~split], 0.0
    delays, weights = _merge(np.concatenate((k, k[split] + 1)), np.concatenate((lo, hi[split])))
    # Restore sum 1 with the smallest change that leaves the design-mode vector untouched.
    zd = np.exp(s * delays)
    target = complex(np.sum(amps * np.exp(s * pos)))
    m = np.vstack((np.ones_like(weights), zd.real, zd.imag))
    got = complex(np.sum(weights * zd))
    rhs = np.array([1.0 - weights.sum(), target.real - got.real, target.imag - got.imag])
    weights = weights + np.linalg.lstsq(m, rhs, rcond=None)[0]
    return delays, weights / weights.sum()


def _merge(delays: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uniq, inverse = np.unique(delays, return_inverse=True)
    merged = np.zeros(uniq.shape, dtype=float)
    np.add.at(merged, inverse, weights)
    keep = merged != 0.0
    keep[0] = True
    return uniq[keep].astype(np.int64), merged[keep] / merged[keep].sum()
