"""The asymmetric PI model (:mod:`piezo_hil.numerics.gpi`) per sample: its output polynomial ``P``,
``P^{-1}``, and the inverse ``Gamma^{-1}[P^{-1}(y)]`` (desired y -> drive u).

``P^{-1}`` without iterating to convergence (a bracketed Newton cost 156 ns/sample): beyond
``q_range`` ``P`` is its tangent line (inverted exactly); inside, a quadratic ``P`` is inverted
analytically (``q = 2 y / (1 + sqrt(1 + 4 a_2 y))``, no cancellation) and a higher degree by a
table of ``P^{-1}`` on a uniform grid in ``y`` (exact values from
:func:`~piezo_hil.numerics.gpi.poly_inverse`), linear interpolation, then a fixed number of
Newton steps. :func:`poly_pack` chooses the fewest steps (1 to 3), then the smallest table
(64 to 8192 intervals, doubling) for which the result is within ``1e-12 max(1, |q|)`` of the exact inverse on a dense check grid (4
points per table interval and the ends), so the per-sample error is tested at build time, not
hoped for. Then the classical inverse PI from its matched state
(:func:`piezo_hil.stages.pi.pi_kernel`, reused).

The polynomial's one array (:func:`poly_pack`):
``[kind, q_lo, q_hi, P(q_lo), P(q_hi), P'(q_lo), P'(q_hi), newton_steps, m, c_0..c_{m-1},
1 / dy, n_table, table...]`` with ``kind`` 1 (``P(q) = q``), 2 (quadratic) or 3 (table) and
``c`` ascending. The direct kernel reads the part up to the coefficients.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.gpi import AsymmetricPIModel, poly_inverse
from piezo_hil.stages.pi import PIStage, _pi_kernel_py

__all__ = ["AsymmetricPIInverseStage", "poly_pack", "poly_kernel", "poly_inverse_kernel", "gpi_inverse_kernel",
           "pi_fast_kernel"]

pi_fast_kernel = njit(cache=True, fastmath={"reassoc"})(_pi_kernel_py)
""":func:`~piezo_hil.stages.pi.pi_kernel` compiled with reassociation allowed: the weighted sum over the
operators vectorises (15 operators: about half the time), results differ by rounding only (no
finite-math assumption: a nan still propagates). The fused chain's compensator and tracker use it."""

_HEAD = 9  # kind, lo, hi, p_lo, p_hi, d_lo, d_hi, newton steps, m
_TABLE_START = 64
_TABLE_MAX = 1 << 13  # 64 KiB
_MAX_STEPS = 3


def _poly_kernel_py(x, pp, out):
    """``out[k] = P(x[k])``, tangent lines beyond ``q_range``; ``pp`` from :func:`poly_pack`. ``out`` may be ``x``."""
    lo, hi, p_lo, p_hi, d_lo, d_hi = pp[1], pp[2], pp[3], pp[4], pp[5], pp[6]
    m = int(pp[8])
    top = _HEAD + m - 1
    for k in range(x.shape[0]):
        q = x[k]
        if q <= lo:
            out[k] = p_lo + d_lo * (q - lo)
        elif q >= hi:
            out[k] = p_hi + d_hi * (q - hi)
        else:
            p = pp[top]
            for j in range(top - 1, _HEAD - 1, -1):
                p = p * q + pp[j]
            out[k] = p


poly_kernel = njit(cache=True)(_poly_kernel_py)


def _poly_inverse_kernel_py(x, pp, out):
    """``out[k] = P^{-1}(x[k])``; ``pp`` from :func:`poly_pack`. ``out`` may be ``x``."""
    kind = pp[0]
    lo, hi, p_lo, p_hi, d_lo, d_hi = pp[1], pp[2], pp[3], pp[4], pp[5], pp[6]
    steps = int(pp[7])
    m = int(pp[8])
    top = _HEAD + m - 1
    a2 = pp[_HEAD + 2] if m > 2 else 0.0
    inv_dy = pp[_HEAD + m]
    n_tab = int(pp[_HEAD + m + 1])
    t0 = _HEAD + m + 2
    for k in range(x.shape[0]):
        y = x[k]
        if y <= p_lo:
            out[k] = lo + (y - p_lo) / d_lo
        elif y >= p_hi:
            out[k] = hi + (y - p_hi) / d_hi
        elif kind == 1.0:
            out[k] = y
        elif kind == 2.0:
            out[k] = 2.0 * y / (1.0 + math.sqrt(max(1.0 + 4.0 * a2 * y, 0.0)))
        else:
            t = (y - p_lo) * inv_dy
            i = int(t)
            if i > n_tab - 2:
                i = n_tab - 2
            q0 = pp[t0 + i]
            q = q0 + (t - i) * (pp[t0 + i + 1] - q0)
            for _ in range(steps):
                p = pp[top]
                d = 0.0
                for j in range(top - 1, _HEAD - 1, -1):
                    d = d * q + p
                    p = p * q + pp[j]
                q -= (p - y) / d
            out[k] = q


poly_inverse_kernel = njit(cache=True)(_poly_inverse_kernel_py)


def _gpi_inverse_kernel_py(x, pp, rhz, out):
    """``out = Gamma^{-1}[P^{-1}(x)]`` over a block; ``rhz`` the inverse PI's rows (state updated)."""
    _poly_inverse_kernel_py(x, pp, out)
    _pi_kernel_py(out, rhz[0], rhz[1], rhz[2], out)


@njit(cache=True)
def gpi_inverse_kernel(x, pp, rhz, out):
    """The numba twin of :func:`_gpi_inverse_kernel_py`."""
    poly_inverse_kernel(x, pp, out)
    pi_fast_kernel(out, rhz[0], rhz[1], rhz[2], out)


def poly_pack(model: AsymmetricPIModel, inverse: bool = True) -> np.ndarray:
    """The array of ``model``'s ``P`` for :func:`poly_kernel` and :func:`poly_inverse_kernel` (layout:
    module notes), with the inverse's table and Newton steps checked against the exact inverse
    (``inverse=False``: no table, for :func:`poly_kernel` only).

    Raises
    ------
    ModelError
        If no table of up to 8192 intervals with up to 3 Newton steps reaches the tolerance (a
        ``P`` nearly flat somewhere in its range).
    """
    c = np.array(model.coefficients)
    lo, hi = model.q_range
    dc = np.polynomial.polynomial.polyder(c)
    pv = np.polynomial.polynomial.polyval
    p_lo, p_hi = float(pv(lo, c)), float(pv(hi, c))
    head = [0.0, lo, hi, p_lo, p_hi, float(pv(lo, dc)), float(pv(hi, dc)), 0.0, float(c.shape[0]), *c]
    if c.shape[0] <= 3 or not inverse:
        head[0] = float(min(c.shape[0] - 1, 3))
        return np.array(head + [0.0, 0.0])
    head[0] = 3.0
    grids: dict[int, tuple] = {}
    for steps in range(1, _MAX_STEPS + 1):  # fewest Newton steps first (each costs a Horner pair and a division)
        n = _TABLE_START
        while n <= _TABLE_MAX:
            if n not in grids:
                check = np.linspace(p_lo, p_hi, 4 * n + 1)[1:-1]
                grids[n] = (poly_inverse(np.linspace(p_lo, p_hi, n + 1), c, (lo, hi)), check,
                            poly_inverse(check, c, (lo, hi)))
            table, check, exact = grids[n]
            head[7] = float(steps)
            pp = np.array(head + [n / (p_hi - p_lo), float(n + 1), *table])
            got = np.empty_like(check)
            poly_inverse_kernel(check, pp, got)
            if np.all(np.abs(got - exact) <= 1e-12 * np.maximum(1.0, np.abs(exact))):
                return pp
            n *= 2
    raise ModelError(f"AsymmetricPIModel.poly: P^-1 not within 1e-12 of exact with a {_TABLE_MAX}-point table and "
                     f"{_MAX_STEPS} Newton steps over q_range {list(model.q_range)}; P is nearly flat there")


class AsymmetricPIInverseStage:
    """The compensator for an :class:`AsymmetricPIModel`: maps desired deflection (um) to drive (V).

    Parameters
    ----------
    model : AsymmetricPIModel
        The direct model to cancel.
    direct_state : array_like, shape (n,), optional
        The direct PI's (actuator's) operator state; zeros (rest) by default.

    Raises
    ------
    ModelError
        If ``model`` is not an AsymmetricPIModel or ``direct_state`` is not reachable.
    """

    __slots__ = ("_model", "_pp", "_pi", "kernel_args")

    def __init__(self, model: AsymmetricPIModel, direct_state=None) -> None:
        if not isinstance(model, AsymmetricPIModel):
            raise ModelError(f"model: expected an AsymmetricPIModel, got {type(model).__name__}")
        self._model = model
        self._pp = poly_pack(model)
        self._pi = PIStage.inverse_of(model.pi, direct_state)
        self.kernel_args = (self._pp, self._pi.kernel_args[0])
        """``(pp, rhz)``: ``P``'s array (:func:`poly_pack`) and the inverse PI's rows (state updated)."""

    @property
    def model(self) -> AsymmetricPIModel:
        """The direct model this stage inverts."""
        return self._model

    @property
    def pi_stage(self) -> PIStage:
        """The inverse PI's stage (its state is this stage's state)."""
        return self._pi

    @property
    def state(self) -> np.ndarray:
        """A copy of the inverse PI's operator state."""
        return self._pi.state

    def reset(self, direct_state=None) -> None:
        """Match the state to the direct model's ``direct_state`` (rest by default)."""
        pi = self._model.pi
        self._pi.reset(None if direct_state is None else pi.inverse_state(direct_state))

    def bind(self, view: np.ndarray) -> None:
        """Move ``P``'s array into ``view`` (float64, its length), e.g. part of a fused chain's array."""
        view[:] = self._pp
        self._pp = view
        self.kernel_args = (view, self.kernel_args[1])

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """One block: ``out[k]`` is the drive for desired output ``x[k]`` (``out`` may be ``x``).

        Raises
        ------
        ModelError
            If the shapes differ.
        """
        if x.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of x, {x.shape}")
        gpi_inverse_kernel(x, self._pp, self._pi.kernel_args[0], out)
