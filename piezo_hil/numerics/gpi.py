"""An asymmetric (generalized) Prandtl-Ishlinskii model: a classical PI followed by a static polynomial.

The model is ``y = P(Gamma[u])`` with ``Gamma`` a classical :class:`~piezo_hil.numerics.pi_model.PIModel`
and ``P`` a static output polynomial

    P(q) = q + a_2 q^2 + ... + a_d q^d,      (``poly = (a_2, ..., a_d)``)

strictly increasing over the model's ``q_range = (q_lo, q_hi)`` (``P' > 0`` there; checked on
construction). Beyond ``q_range`` ``P`` continues as its tangent line at the nearer end, so ``P``
is strictly increasing and C1 on the whole real line and the inverse always exists:

    u = Gamma^{-1}[P^{-1}(y)],

with ``Gamma^{-1}`` the classical analytic inverse (from its matched state) and ``P^{-1}``
analytic for the quadratic case and otherwise a safeguarded Newton iteration bracketed in
``q_range``: the residual ``|P(q) - y|`` it leaves is a few ulp of the terms of ``P`` (tested
``<= 1e-12 max(1, |y|)``). A point-symmetric PI loop cannot represent an asymmetric,
saturating static curve (e.g. ``y = q + 0.0015 q^2``); ``P`` can.

:func:`identify_asymmetric_pi` fits ``Gamma`` (its partial sums bounded below, so ``h_0 > 0``
and every partial sum is positive) and ``P`` (with ``P' >= min_slope`` on a grid over the
identified range: linear constraints on ``a``) jointly by constrained least squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from piezo_hil.errors import ModelError
from piezo_hil.numerics.pi_identify import THRESHOLD_EXPONENT, fit_pi
from piezo_hil.numerics.pi_model import DEFAULT_N_OPERATORS, PIModel, _as_vector, _readonly, play_operators

__all__ = ["AsymmetricPIModel", "identify_asymmetric_pi", "poly_inverse"]

_NEWTON_MAX_ITER = 100


def _coeffs(poly) -> np.ndarray:
    """Ascending coefficients ``[0, 1, a_2, ..., a_d]`` of ``P``."""
    return np.concatenate(([0.0, 1.0], np.asarray(poly, dtype=np.float64)))


def _horner(c: np.ndarray, q):
    """``P(q)`` and ``P'(q)`` for ascending coefficients ``c`` (array or scalar ``q``)."""
    p = np.zeros_like(q, dtype=np.float64) + c[-1]
    d = np.zeros_like(p)
    for a in c[-2::-1]:
        d = d * q + p
        p = p * q + a
    return p, d


def _min_slope(c: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """``min P'`` over ``[lo, hi]`` and where: at an end or at a real root of ``P''`` inside."""
    cand = [lo, hi]
    if c.shape[0] > 3:  # P'' is not constant
        dd = np.polynomial.polynomial.polyder(c, 2)
        for root in np.polynomial.polynomial.polyroots(dd):
            if abs(root.imag) <= 1e-12 * max(1.0, abs(root.real)) and lo < root.real < hi:
                cand.append(float(root.real))
    q = np.array(cand)
    slope = _horner(c, q)[1]
    i = int(np.argmin(slope))
    return float(slope[i]), float(q[i])


def poly_inverse(y, coeffs, q_range) -> np.ndarray:
    """``q = P^{-1}(y)`` for a ``P`` increasing on ``q_range``, tangent-extended beyond it.

    Parameters
    ----------
    y : array_like, shape (N,)
        Outputs of ``P``.
    coeffs : array_like, shape (d + 1,)
        Ascending coefficients of ``P`` (``[0, 1, a_2, ..., a_d]``).
    q_range : tuple of float
        ``(q_lo, q_hi)`` with ``P' > 0`` on it (not checked here).

    Returns
    -------
    ndarray, shape (N,)
        Analytic for degree 2 (the root on ``P``'s increasing branch); otherwise Newton steps
        safeguarded by bisection inside the bracket ``[q_lo, q_hi]`` (each step shrinks the
        bracket), stopped when a step is below 2 ulp of ``q``. Linear beyond the range.
    """
    y = np.asarray(y, dtype=np.float64)
    c = np.asarray(coeffs, dtype=np.float64)
    lo, hi = float(q_range[0]), float(q_range[1])
    (p_lo, p_hi), (d_lo, d_hi) = _horner(c, np.array([lo, hi]))
    q = np.empty_like(y)
    below, above = y < p_lo, y > p_hi
    inside = ~(below | above)
    q[below] = lo + (y[below] - p_lo) / d_lo
    q[above] = hi + (y[above] - p_hi) / d_hi
    yi = y[inside]
    if c.shape[0] <= 2:
        q[inside] = yi
    elif c.shape[0] == 3:
        # q = (-1 + sqrt(1 + 4 a y)) / (2 a), written without cancellation; P' = sqrt(disc) > 0
        q[inside] = 2.0 * yi / (1.0 + np.sqrt(np.maximum(1.0 + 4.0 * c[2] * yi, 0.0)))
    else:
        q[inside] = _newton(yi, c, lo, hi)
    return q


def _newton(y: np.ndarray, c: np.ndarray, lo: float, hi: float) -> np.ndarray:
    a = np.full_like(y, lo)
    b = np.full_like(y, hi)
    q = np.clip(y, lo, hi)
    active = np.ones(y.shape, dtype=bool)
    for _ in range(_NEWTON_MAX_ITER):
        if not active.any():
            break
        p, d = _horner(c, q)
        f = p - y
        a = np.where(active & (f <= 0), q, a)
        b = np.where(active & (f >= 0), q, b)
        with np.errstate(divide="ignore", invalid="ignore"):
            qn = q - f / d
        outside = ~((qn > a) & (qn < b)) & (f != 0)
        qn = np.where(outside, 0.5 * (a + b), qn)
        qn = np.where(f == 0, q, qn)
        done = np.abs(qn - q) <= 4.0 * np.finfo(float).eps * np.maximum(np.abs(q), 1e-300)
        q = np.where(active, qn, q)
        active &= ~done & (f != 0)
    return q


@dataclass(frozen=True, eq=False)
class AsymmetricPIModel:
    """A classical PI followed by a strictly increasing static polynomial: ``y = P(Gamma[u])``.

    Parameters
    ----------
    pi : PIModel
        The hysteresis operator ``Gamma`` (must be invertible).
    poly : tuple of float
        ``(a_2, ..., a_d)`` of ``P(q) = q + a_2 q^2 + ... + a_d q^d``; empty for a classical PI.
    q_range : tuple of float
        ``(q_lo, q_hi)``, ``q_lo < q_hi``, the range of ``Gamma``'s output ``P`` was identified
        over; ``P' > 0`` is required on it. Beyond it ``P`` is its tangent line.

    Raises
    ------
    ModelError
        If ``pi`` is not an invertible PIModel, a coefficient is not finite, the range is empty,
        or ``P' <= 0`` somewhere in the range (naming the coefficient, the point and its bound).

    Examples
    --------
    >>> m = AsymmetricPIModel(PIModel([0.0], [1.0]), (0.01,), (-10.0, 10.0))
    >>> m.run([10.0]).tolist(), m.inverse_output([11.0]).tolist()
    ([11.0], [10.0])
    """

    pi: PIModel
    poly: tuple
    q_range: tuple

    def __post_init__(self) -> None:
        if not isinstance(self.pi, PIModel):
            raise ModelError(f"AsymmetricPIModel.pi: expected a PIModel, got {type(self.pi).__name__}")
        self.pi._check_invertible()
        a = _as_vector("AsymmetricPIModel.poly", list(self.poly))
        rng = _as_vector("AsymmetricPIModel.q_range", list(self.q_range), 2)
        lo, hi = float(rng[0]), float(rng[1])
        if not lo < hi:
            raise ModelError(f"AsymmetricPIModel.q_range: q_lo = {lo} must be < q_hi = {hi}")
        c = _coeffs(a)
        slope, at = _min_slope(c, lo, hi)
        if not slope > 0:
            raise ModelError(_monotone_message(c, at, slope, lo, hi))
        object.__setattr__(self, "poly", tuple(float(x) for x in a))
        object.__setattr__(self, "q_range", (lo, hi))
        object.__setattr__(self, "_c", _readonly(c))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AsymmetricPIModel):
            return NotImplemented
        return self.pi == other.pi and self.poly == other.poly and self.q_range == other.q_range

    def __hash__(self) -> int:
        return hash((self.pi, self.poly, self.q_range))

    @property
    def coefficients(self) -> np.ndarray:
        """Ascending coefficients of ``P``: ``[0, 1, a_2, ..., a_d]`` (read-only)."""
        return self._c

    @property
    def degree(self) -> int:
        """Degree ``d`` of ``P`` (1 for a classical PI)."""
        return 1 + len(self.poly)

    def output_poly(self, q) -> np.ndarray:
        """``P(q)`` (tangent-extended beyond ``q_range``), elementwise."""
        q = np.asarray(q, dtype=np.float64)
        lo, hi = self.q_range
        (p_lo, p_hi), (d_lo, d_hi) = _horner(self._c, np.array([lo, hi]))
        p = _horner(self._c, np.clip(q, lo, hi))[0]
        return np.where(q < lo, p_lo + d_lo * (q - lo), np.where(q > hi, p_hi + d_hi * (q - hi), p))

    def inverse_output(self, y) -> np.ndarray:
        """``P^{-1}(y)`` elementwise (see :func:`poly_inverse`)."""
        return poly_inverse(_as_vector("y", np.atleast_1d(y)), self._c, self.q_range)

    def run(self, u, state=None) -> np.ndarray:
        """Output ``y = P(Gamma[u])`` from the PI's operator ``state`` (rest by default)."""
        return self.output_poly(self.pi.run(u, state))

    def final_state(self, u, state=None) -> np.ndarray:
        """The PI's operator state after ``u`` (``P`` is static: it has none)."""
        return self.pi.final_state(u, state)

    def inverse_run(self, y, state=None) -> np.ndarray:
        """Drive ``u`` making this model, from direct ``state``, output ``y``: ``Gamma^{-1}[P^{-1}(y)]``.

        Raises
        ------
        ModelError
            If ``state`` is not reachable by the play operators.
        """
        z = np.zeros(self.pi.n_operators) if state is None else state
        return self.pi.inverse().run(self.inverse_output(y), self.pi.inverse_state(z))


def _monotone_message(c: np.ndarray, at: float, slope: float, lo: float, hi: float) -> str:
    """Name the coefficient most to blame for ``P'(at) <= 0`` and the bound it must satisfy."""
    j = np.arange(2, c.shape[0])
    terms = j * c[2:] * at ** (j - 1)  # contributions of a_j to P'(at)
    k = int(np.argmin(terms))
    jj = int(j[k])
    rest = slope - terms[k]
    bound = -rest / (jj * at ** (jj - 1))  # a_j where P'(at) = 0, the others fixed
    side = ">" if jj * at ** (jj - 1) > 0 else "<"
    return (
        f"AsymmetricPIModel.poly[{jj - 2}]: a_{jj} = {c[jj]} makes P'(q) = {slope:.6g} <= 0 at "
        f"q = {at:.6g} in q_range [{lo}, {hi}]; P is not monotone and has no inverse there "
        f"(with the other coefficients fixed a_{jj} must be {side} {bound:.6g})"
    )


def identify_asymmetric_pi(
    u,
    y,
    n_operators: int = DEFAULT_N_OPERATORS,
    degree: int = 3,
    *,
    min_slope: float = 0.1,
    range_margin: float = 0.1,
    threshold_exponent: float = THRESHOLD_EXPONENT,
) -> AsymmetricPIModel:
    """Identify ``y = P(Gamma[u])`` from a sweep by constrained least squares.

    Parametrised by ``Gamma``'s partial sums ``S_i`` (as :func:`~piezo_hil.numerics.pi_identify.fit_pi`,
    whose classical fit is the starting point, thresholds ``r_i = A (i / n)^p``) and ``a_2..a_d``;
    ``sum (P(Gamma[u]) - y)^2`` is minimised (SLSQP, analytic gradient) subject to the bounds
    ``S_i >= eps`` (``h_0 > 0`` and positive partial sums: ``Gamma^{-1}`` exists) and the linear
    constraints ``P'(q_g) >= min_slope`` on 64 points ``q_g`` spanning the classical fit's output
    range widened by ``range_margin`` of its span on each side (``P^{-1}`` exists). The model's
    ``q_range`` is that grid's span, widened to the fitted ``Gamma[u]``'s range if that is wider.

    Parameters
    ----------
    u, y : array_like, shape (N,)
        Drive (V) from the rest state and measured static deflection (um).
    n_operators : int
        Operators of ``Gamma`` (paper: 15).
    degree : int
        Degree ``d >= 1`` of ``P`` (1: a classical PI, refitted).
    min_slope : float
        Lower bound on ``P'`` over the range, in ``(0, 1]``.
    range_margin : float
        Widening of the constrained range, fraction of its span, ``>= 0``.
    threshold_exponent : float
        ``p`` of the thresholds (:func:`~piezo_hil.numerics.pi_identify.pi_thresholds`).

    Returns
    -------
    AsymmetricPIModel

    Raises
    ------
    ModelError
        For the data errors of ``fit_pi``, a bad ``degree`` / ``min_slope`` / ``range_margin``,
        an optimiser that fails, or a result whose ``P`` is not monotone over ``q_range``.
    """
    if not (isinstance(degree, (int, np.integer)) and not isinstance(degree, bool) and 1 <= degree <= 7):
        raise ModelError(f"degree: must be an integer in [1, 7], got {degree!r}")
    if not (np.isfinite(min_slope) and 0 < min_slope <= 1):
        raise ModelError(f"min_slope: must be in (0, 1], got {min_slope!r}")
    if not (np.isfinite(range_margin) and range_margin >= 0):
        raise ModelError(f"range_margin: must be finite and >= 0, got {range_margin!r}")
    base = fit_pi(u, y, n_operators, threshold_exponent=threshold_exponent)
    u = _as_vector("u", u)
    y = _as_vector("y", y)
    r = np.array(base.model.thresholds)
    z = play_operators(u, r)
    a_mat = z - np.concatenate((z[:, 1:], np.zeros((z.shape[0], 1))), axis=1)
    s0 = np.array(base.model.partial_sums)
    eps = 1e-3 * float(np.ptp(y)) / float(np.ptp(u))
    q0 = a_mat @ s0
    span = float(np.ptp(q0))
    lo, hi = float(q0.min()) - range_margin * span, float(q0.max()) + range_margin * span
    n, m = r.shape[0], degree - 1
    if m == 0:
        return AsymmetricPIModel(base.model, (), (lo, hi))
    scale = max(float(np.max(np.abs(y))), 1e-12)
    ys = y / scale
    powers = np.arange(2, degree + 1)
    grid = np.linspace(lo, hi, 64)
    # P'(q_g) = 1 + sum_j j a_j q_g^(j-1) >= min_slope: rows of G @ a >= min_slope - 1
    g_mat = powers * grid[:, None] ** (powers - 1)

    def objective(x):
        s, a = x[:n], x[n:]
        q = a_mat @ s
        qp = q[:, None] ** powers
        p = q + qp @ a
        res = p / scale - ys
        dp = 1.0 + (powers * q[:, None] ** (powers - 1)) @ a
        f = 0.5 * float(res @ res) / res.shape[0]
        grad_s = a_mat.T @ (res * dp) / res.shape[0] / scale
        grad_a = qp.T @ res / res.shape[0] / scale
        return f, np.concatenate((grad_s, grad_a))

    cons = {"type": "ineq", "fun": lambda x: g_mat @ x[n:] + 1.0 - min_slope,
            "jac": lambda x: np.concatenate((np.zeros((grid.shape[0], n)), g_mat), axis=1)}
    bounds = [(eps, None)] * n + [(None, None)] * m
    x0 = np.concatenate((s0, np.zeros(m)))
    sol = minimize(objective, x0, jac=True, method="SLSQP", bounds=bounds, constraints=[cons],
                   options={"maxiter": 500, "ftol": 1e-16})
    if not np.all(np.isfinite(sol.x)):
        raise ModelError(f"identify_asymmetric_pi: the optimiser failed ({sol.message})")
    s = np.maximum(sol.x[:n], eps)
    pi = PIModel(r, np.diff(s, prepend=0.0))
    q = a_mat @ s
    q_range = (min(lo, float(q.min())), max(hi, float(q.max())))
    return AsymmetricPIModel(pi, tuple(sol.x[n:]), q_range)  # raises if P' <= 0 on q_range
