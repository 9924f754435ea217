"""The shaper types: an impulse sequence (:class:`Shaper`) and a registry entry (:class:`ShaperSpec`).

The designs are in :mod:`piezo_hil.numerics.shaping`, their evaluation on a mode in
:mod:`piezo_hil.numerics.shaper_response`, their discretisation in
:mod:`piezo_hil.numerics.shaper_discrete`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from piezo_hil.errors import ModelError

__all__ = ["Shaper", "ShaperSpec", "check_mode"]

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
        ``builder(omega_n, zeta, **options) -> (amplitudes, times)``, or a :class:`Shaper`
        (the optimised designs, which carry figures of their own).
    impulses : int or None
        Number of impulses (None: found by the design, as for ``robust`` and ``si``).
    description : str
        One line, for listings.
    max_zeta : float
        Damping ratio limit (exclusive when ``zeta_inclusive`` is False).
    zeta_inclusive : bool
        Whether ``zeta == max_zeta`` is allowed.
    options : mapping
        ``{option: (default, low, high)}`` accepted keyword options with inclusive bounds; a
        tuple default (``zeta_band``) takes a pair ``low < first <= second <= high``.
    """

    name: str
    builder: Callable[..., tuple[Sequence[float], Sequence[float]] | Shaper]
    impulses: int | None
    description: str
    max_zeta: float = 1.0
    zeta_inclusive: bool = False
    options: Mapping[str, tuple[Any, float, float]] = field(
        default_factory=lambda: MappingProxyType({})
    )


def check_mode(omega_n: float, zeta: float, max_zeta: float, inclusive: bool, who: str) -> None:
    """Refuse a mode outside ``omega_n > 0`` (finite), ``0 <= zeta <= max_zeta`` (``< max_zeta`` unless ``inclusive``), naming ``who``."""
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
