"""Per-sample inverse of the asymmetric PI model (:mod:`piezo_hil.numerics.gpi`): desired y -> drive u.

Each sample: ``q = P^{-1}(y)`` (tangent lines beyond ``q_range``, inside a Newton iteration
safeguarded by bisection in the bracket ``q_range``), then the classical inverse PI from its
matched state (:func:`piezo_hil.stages.pi.pi_kernel`, reused).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.stages.pi import PIStage, _pi_kernel_py, pi_kernel

__all__ = ["AsymmetricPIInverseStage", "poly_inverse_kernel", "gpi_inverse_kernel"]


def _poly_inverse_kernel_py(x, coeffs, ends, out):
    """``out[k] = P^{-1}(x[k])``; ``coeffs`` ascending, ``ends = [q_lo, q_hi, P(q_lo), P(q_hi),
    P'(q_lo), P'(q_hi)]``. ``out`` may be ``x``. Stops when a Newton step is below 4 ulp."""
    lo, hi, p_lo, p_hi, d_lo, d_hi = ends[0], ends[1], ends[2], ends[3], ends[4], ends[5]
    m = coeffs.shape[0]
    for k in range(x.shape[0]):
        y = x[k]
        if y <= p_lo:
            out[k] = lo + (y - p_lo) / d_lo
            continue
        if y >= p_hi:
            out[k] = hi + (y - p_hi) / d_hi
            continue
        a, b = lo, hi
        q = min(max(y, lo), hi)
        for _ in range(100):
            p = coeffs[m - 1]
            d = 0.0
            for j in range(m - 2, -1, -1):
                d = d * q + p
                p = p * q + coeffs[j]
            f = p - y
            if f == 0.0:
                break
            if f < 0.0:
                a = q
            else:
                b = q
            qn = q - f / d
            if not (a < qn < b):
                qn = 0.5 * (a + b)
            step = abs(qn - q)
            q = qn
            if step <= 8.9e-16 * abs(q):
                break
        out[k] = q


poly_inverse_kernel = njit(cache=True)(_poly_inverse_kernel_py)


def _gpi_inverse_kernel_py(x, coeffs, ends, thresholds, weights, state, out):
    """``out = Gamma^{-1}[P^{-1}(x)]`` over a block; ``state`` is the inverse PI's, updated."""
    _poly_inverse_kernel_py(x, coeffs, ends, out)
    _pi_kernel_py(out, thresholds, weights, state, out)


@njit(cache=True)
def gpi_inverse_kernel(x, coeffs, ends, thresholds, weights, state, out):
    """The numba twin of :func:`_gpi_inverse_kernel_py`."""
    poly_inverse_kernel(x, coeffs, ends, out)
    pi_kernel(out, thresholds, weights, state, out)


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

    __slots__ = ("_model", "_coeffs", "_ends", "_pi")

    def __init__(self, model: AsymmetricPIModel, direct_state=None) -> None:
        if not isinstance(model, AsymmetricPIModel):
            raise ModelError(f"model: expected an AsymmetricPIModel, got {type(model).__name__}")
        self._model = model
        self._coeffs = np.array(model.coefficients)  # writable: one numba specialization
        lo, hi = model.q_range
        c = self._coeffs
        dc = np.polynomial.polynomial.polyder(c)
        pv = np.polynomial.polynomial.polyval
        self._ends = np.array([lo, hi, pv(lo, c), pv(hi, c), pv(lo, dc), pv(hi, dc)])
        self._pi = PIStage.inverse_of(model.pi, direct_state)

    @property
    def model(self) -> AsymmetricPIModel:
        """The direct model this stage inverts."""
        return self._model

    @property
    def state(self) -> np.ndarray:
        """A copy of the inverse PI's operator state."""
        return self._pi.state

    def reset(self, direct_state=None) -> None:
        """Match the state to the direct model's ``direct_state`` (rest by default)."""
        pi = self._model.pi
        self._pi.reset(None if direct_state is None else pi.inverse_state(direct_state))

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """One block: ``out[k]`` is the drive for desired output ``x[k]`` (``out`` may be ``x``).

        Raises
        ------
        ModelError
            If the shapes differ.
        """
        if x.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of x, {x.shape}")
        (rhz,) = self._pi.kernel_args
        gpi_inverse_kernel(x, self._coeffs, self._ends, rhz[0], rhz[1], rhz[2], out)
