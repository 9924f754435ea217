"""Input shapers: impulse sequences that cancel a lightly damped mode.

A shaper is a pure function of the mode (``omega_n`` in rad/s, damping ratio ``zeta``)
returning amplitudes and times, as in Klipper's ``shaper_defs.py``. :data:`SHAPERS` is the
registry (builder, impulse count, limits, options); :func:`shaper` checks a request against
it. :func:`residual_vibration`, :func:`sensitivity` and :func:`robustness_band` evaluate a
sequence on a mode, and :func:`discretize_shaper` turns it into integer sample delays and
weights for the per-sample kernel in :mod:`piezo_hil.stages.shaper` (the types are in
:mod:`~piezo_hil.numerics.shaper_base`, the evaluation in :mod:`~piezo_hil.numerics.shaper_response`,
the discretisation in :mod:`~piezo_hil.numerics.shaper_discrete`; all importable from here).

Residual vibration of a sequence ``(A_i, t_i)`` on a mode ``(omega, zeta)`` (NOTES.md)::

    V = exp(-zeta*omega*t_N) * |sum_i A_i exp(zeta*omega*t_i) exp(j*omega_d*t_i)|

with ``omega_d = omega*sqrt(1 - zeta**2)``: the amplitude of the vibration left after the
last impulse relative to that of a single unit impulse.

The ZV family and MZV are closed forms; the unity-magnitude UM-ZV (``1, -1, 1``, a third of a
period) is solved from its zero-vibration condition. ``robust`` and ``si`` are optimised
(:mod:`~piezo_hil.numerics.shaper_robust`). The extra-insensitive (EI) shapers are solved
numerically from their defining conditions (Singhose, Seering and Singer), starting from the
exact undamped closed forms and continued in ``zeta``; the solutions agree with the
published damped curve fits (used by Klipper) to about 1e-3.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.optimize import root

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaper_base import Shaper, ShaperSpec
from piezo_hil.numerics.shaper_base import check_mode as _check_mode
from piezo_hil.numerics.shaper_discrete import DISCRETIZE_METHODS, MAX_DELAY_SAMPLES, discretize_shaper
from piezo_hil.numerics.shaper_response import RobustnessBand, residual_vibration, robustness_band, sensitivity
from piezo_hil.numerics.shaper_robust import DesignedShaper, robust_shaper, si_shaper

__all__ = [
    "Shaper",
    "ShaperSpec",
    "DesignedShaper",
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


@functools.lru_cache(maxsize=256)
def _um_zv_normalised(zeta: float) -> tuple[float, float]:
    """UM-ZV times ``(t2, t3)`` in undamped periods: ``1 - exp(s t2) + exp(s t3) = 0``,
    ``s = 2 pi (zeta + j sqrt(1 - zeta^2))``, continued in ``zeta`` from the undamped ``(1/6, 1/3)``."""
    def residual(x: np.ndarray, z: float) -> list[float]:
        c = _vec(np.array([1.0, -1.0, 1.0]), np.array([0.0, x[0], x[1]]), 1.0, z)
        return [c.real, c.imag]

    x, z_cur, step = np.array([1.0 / 6.0, 1.0 / 3.0]), 0.0, 0.01
    while z_cur < zeta:
        z_next = min(zeta, z_cur + step)
        sol = root(residual, x, args=(z_next,), method="hybr", options={"xtol": 1e-14})
        if np.max(np.abs(residual(sol.x, z_next))) > 1e-11 or not 0.0 < sol.x[0] < sol.x[1]:
            step /= 2.0
            if step < 1e-5:
                raise ModelError(f"um_zv design did not converge at zeta = {z_next!r}; use a smaller zeta")
            continue
        x, z_cur = sol.x, z_next
    return float(x[0]), float(x[1])


def _um_zv(omega_n: float, zeta: float) -> tuple[list[float], list[float]]:
    t2, t3 = _um_zv_normalised(float(zeta))
    period = 2.0 * math.pi / omega_n
    return [1.0, -1.0, 1.0], [0.0, t2 * period, t3 * period]


def _robust(omega_n: float, zeta: float, **options: Any) -> DesignedShaper:
    return robust_shaper(omega_n, zeta, **options)


def _si(omega_n: float, zeta: float, **options: Any) -> DesignedShaper:
    return si_shaper(omega_n, zeta, **options)


_EI_ZETA_MAX = 0.15
_EI_OPTIONS = MappingProxyType({"vibration_tolerance": (0.05, 0.01, 0.10)})
_BAND_OPTIONS = {"omega_band_percent": (10.0, 0.0, 50.0), "vibration_percent": (1.0, 0.1, 20.0)}
_ROBUST_OPTIONS = MappingProxyType({**_BAND_OPTIONS, "zeta_band": ((0.5, 2.0), 0.0, 10.0),
                                    "lag_s": (0.0, 0.0, 1.0), "lag_band_percent": (10.0, 0.0, 50.0)})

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
        "um_zv": ShaperSpec("um_zv", _um_zv, 3, "unity-magnitude negative ZV (1, -1, 1) over T/3 (Singhose)",
                            0.3, True),
        "si": ShaperSpec("si", _si, None, "specified insensitivity: V <= bound over an omega_n band (LP)",
                         0.9, True, MappingProxyType(_BAND_OPTIONS)),
        "robust": ShaperSpec(
            "robust", _robust, None, "minimum-time over an omega_n, zeta and lag band, lag included (LP)",
            0.45, True, _ROBUST_OPTIONS,
        ),
    }
)


def shaper_names() -> list[str]:
    """Registry names, in registry order."""
    return list(SHAPERS)


def shaper(name: str, omega_n: float, zeta: float, **options: Any) -> Shaper:
    """Build a registry shaper for the mode ``(omega_n, zeta)``.

    Parameters
    ----------
    name : str
        One of :func:`shaper_names`: ``none, zv, zvd, zvdd, mzv, ei, 2hump_ei, 3hump_ei, um_zv,
        si, robust``.
    omega_n : float
        Design natural frequency in rad/s, > 0.
    zeta : float
        Design damping ratio, in ``[0, spec.max_zeta)`` (``[0, 0.15]`` for the EI family,
        ``[0, 0.3]`` for ``um_zv``, ``[0, 0.9]`` for ``si``, ``[0, 0.45]`` for ``robust``).
    **options
        The EI family: ``vibration_tolerance`` (fraction, default 0.05, within [0.01, 0.10]).
        ``si`` and ``robust``: ``omega_band_percent`` (default 10, [0, 50]) and
        ``vibration_percent`` (default 1, [0.1, 20]); ``robust`` also ``zeta_band`` (default
        ``(0.5, 2)``, within (0, 10]), ``lag_s`` (the amplifier's lag, s, default 0) and
        ``lag_band_percent`` (default 10, [0, 50]). Unknown options are rejected.

    Returns
    -------
    Shaper
        With ``omega_n`` and ``zeta`` recorded as the design mode; a
        :class:`~piezo_hil.numerics.shaper_robust.DesignedShaper` for ``si`` and ``robust``.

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
        default, low, high = spec.options[key]
        kwargs[key] = _option(name, key, value, isinstance(default, tuple), low, high)
    built = spec.builder(float(omega_n), float(zeta), **kwargs)
    if isinstance(built, Shaper):
        return built
    amps, times = built
    return Shaper(name, tuple(amps), tuple(times), float(omega_n), float(zeta))


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.number)) and math.isfinite(value)


def _option(name: str, key: str, value: Any, pair: bool, low: float, high: float) -> Any:
    """``value`` checked against an option's bounds (a pair: ``low < first <= second <= high``)."""
    if not pair:
        if not _is_number(value) or not low <= value <= high:
            raise ModelError(f"shaper {name!r}: {key} = {value!r} is outside [{low}, {high}]")
        return float(value)
    ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_number(v) for v in value)
    if not ok or not low < value[0] <= value[1] <= high:
        raise ModelError(f"shaper {name!r}: {key} = {value!r} must be [low, high] with "
                         f"{low} < low <= high <= {high}")
    return (float(value[0]), float(value[1]))
