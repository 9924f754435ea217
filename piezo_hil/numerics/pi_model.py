"""The Prandtl-Ishlinskii model: play operators, the weighted sum, its analytic inverse.

See :mod:`piezo_hil.numerics.hysteresis` for the model's equations, the inverse's existence
condition and the rest state; identification is in :mod:`piezo_hil.numerics.pi_identify`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_hil.errors import ModelError

__all__ = ["PIModel", "play_operators", "DEFAULT_N_OPERATORS"]

DEFAULT_N_OPERATORS = 15
"""Operators in the paper's identified model."""


def _as_vector(name: str, value, n: int | None = None) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)  # a copy: callers keep their arrays
    except (TypeError, ValueError):
        raise ModelError(f"{name}: expected a 1-D array of numbers, got {value!r}") from None
    if a.ndim != 1:
        raise ModelError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ModelError(f"{name}: expected length {n}, got length {a.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ModelError(f"{name}[{bad[0]}]: must be finite, got {a[bad[0]]}")
    return a


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.flags.writeable = False
    return a


def play_operators(u, thresholds, state=None) -> np.ndarray:
    """Outputs of the play operators over an input sequence (numpy reference).

    Parameters
    ----------
    u : array_like, shape (N,)
        Input sequence (V for the direct model).
    thresholds : array_like, shape (n,)
        Operator thresholds ``r_i >= 0`` (same unit as ``u``).
    state : array_like, shape (n,), optional
        Operator outputs before ``u[0]``; zeros by default. Not modified.

    Returns
    -------
    ndarray, shape (N, n)
        ``Z[k, i] = z_i[k] = max(u[k] - r_i, min(u[k] + r_i, z_i[k-1]))``.
    """
    r = np.asarray(thresholds, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    z = np.zeros(r.shape[0]) if state is None else np.array(state, dtype=np.float64)
    out = np.empty((u.shape[0], r.shape[0]))
    lo = np.empty_like(z)
    hi = np.empty_like(z)
    for k in range(u.shape[0]):
        np.subtract(u[k], r, out=lo)
        np.add(u[k], r, out=hi)
        np.minimum(hi, z, out=z)
        np.maximum(lo, z, out=z)
        out[k] = z
    return out


def _run(u: np.ndarray, r: np.ndarray, h: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Outputs for ``u``; ``z`` is updated in place. O(n) memory, unlike play_operators."""
    y = np.empty(u.shape[0])
    lo = np.empty_like(z)
    hi = np.empty_like(z)
    for k in range(u.shape[0]):
        np.subtract(u[k], r, out=lo)
        np.add(u[k], r, out=hi)
        np.minimum(hi, z, out=z)
        np.maximum(lo, z, out=z)
        y[k] = h @ z
    return y


@dataclass(frozen=True, eq=False)
class PIModel:
    """A Prandtl-Ishlinskii hysteresis model (paper eq. 2).

    Parameters
    ----------
    thresholds : array_like, shape (n,)
        ``r_i``, with ``r_0 == 0``, strictly increasing, finite (unit of the input, V).
    weights : array_like, shape (n,)
        ``h_i``, finite (output unit per input unit, um/V). Individual ``h_i`` may be
        negative; the inverse needs ``h_0 > 0`` and positive partial sums.

    Both are stored as read-only float64 arrays. The state of the model is the vector of
    operator outputs ``z`` (shape (n,)); the all-zero state is the rest state at ``u = 0``.

    Examples
    --------
    >>> m = PIModel([0.0, 10.0], [0.3, 0.1])
    >>> m.run([20.0, 0.0]).round(6).tolist()
    [7.0, 1.0]
    """

    thresholds: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        r = _as_vector("PIModel.thresholds", self.thresholds)
        if r.shape[0] < 1:
            raise ModelError("PIModel.thresholds: need at least 1 operator, got 0")
        h = _as_vector("PIModel.weights", self.weights, r.shape[0])
        if r[0] != 0.0:
            raise ModelError(
                f"PIModel.thresholds[0]: must be 0 (r_0 = 0 makes h_0 the linear part), got {r[0]}"
            )
        steps = np.diff(r)
        bad = np.flatnonzero(steps <= 0)
        if bad.size:
            i = bad[0] + 1
            raise ModelError(
                f"PIModel.thresholds[{i}]: must be strictly increasing, got {r[i]} "
                f"<= thresholds[{i - 1}] = {r[i - 1]}"
            )
        object.__setattr__(self, "thresholds", _readonly(r))
        object.__setattr__(self, "weights", _readonly(h))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PIModel):
            return NotImplemented
        return bool(
            np.array_equal(self.thresholds, other.thresholds)
            and np.array_equal(self.weights, other.weights)
        )

    def __hash__(self) -> int:
        return hash((self.thresholds.tobytes(), self.weights.tobytes()))

    # -- properties ------------------------------------------------------------------------

    @property
    def n_operators(self) -> int:
        """Number of play operators ``n`` (including the linear one)."""
        return int(self.thresholds.shape[0])

    @property
    def partial_sums(self) -> np.ndarray:
        """``S_i = h_0 + ... + h_i``, shape (n,): the slope of the loop's branch segments."""
        return _readonly(np.cumsum(self.weights))

    @property
    def slope(self) -> float:
        """``sum h_i``: the initial-loading slope beyond the last threshold (um/V)."""
        return float(np.sum(self.weights))

    @property
    def invertible(self) -> bool:
        """True when :meth:`inverse` exists (``h_0 > 0`` and all partial sums > 0)."""
        return bool(np.all(self.partial_sums > 0))

    # -- evaluation ------------------------------------------------------------------------

    def _state(self, state) -> np.ndarray:
        if state is None:
            return np.zeros(self.n_operators)
        return _as_vector("state", state, self.n_operators)

    def output(self, state) -> float:
        """Model output ``y = sum_i h_i z_i`` at operator state ``z`` (shape (n,))."""
        return float(self.weights @ self._state(state))

    def run(self, u, state=None) -> np.ndarray:
        """Output sequence for input ``u`` from ``state`` (zeros, i.e. rest, by default).

        Parameters
        ----------
        u : array_like, shape (N,)
            Input (V for a direct model).
        state : array_like, shape (n,), optional
            Operator outputs before ``u[0]``. Not modified.

        Returns
        -------
        ndarray, shape (N,)
            ``y[k] = sum_i h_i z_i[k]`` (um for a direct model).
        """
        u = _as_vector("u", u)
        return _run(u, self.thresholds, self.weights, self._state(state))

    def final_state(self, u, state=None) -> np.ndarray:
        """Operator outputs ``z`` after the last sample of ``u``, starting from ``state``."""
        u = _as_vector("u", u)
        z = self._state(state)
        _run(u, self.thresholds, self.weights, z)
        return z

    # -- inverse ---------------------------------------------------------------------------

    def _check_invertible(self) -> np.ndarray:
        h = self.weights
        if h[0] <= 0:
            raise ModelError(
                f"PIModel.weights[0]: h_0 = {h[0]} must be > 0 for the inverse to exist"
            )
        s = np.cumsum(h)
        bad = np.flatnonzero(s <= 0)
        if bad.size:
            i = bad[0]
            raise ModelError(
                f"PIModel.weights: partial sum S_{i} = h_0+...+h_{i} = {s[i]} must be > 0 "
                f"for the inverse to exist"
            )
        return s

    def inverse(self) -> PIModel:
        """The analytic inverse PI model (eq. 3-4, ``h'_0 = 1/h_0``).

        Thresholds ``r'_i = sum_{j<=i} h_j (r_i - r_j)``, weights ``h'_0 = 1/h_0``,
        ``h'_i = -h_i / (S_i S_{i-1})``. Its partial sums are ``1/S_i``.

        Raises
        ------
        ModelError
            If ``h_0 <= 0`` or a partial sum ``S_i <= 0`` (naming the index and value).
        """
        s = self._check_invertible()
        r, h = self.thresholds, self.weights
        hp = np.empty_like(h)
        hp[0] = 1.0 / h[0]
        hp[1:] = -h[1:] / (s[1:] * s[:-1])
        # r'_i - r'_{i-1} = S_{i-1} (r_i - r_{i-1}) > 0: the same sum, accumulated stably
        rp = np.concatenate(([0.0], np.cumsum(s[:-1] * np.diff(r))))
        return PIModel(rp, hp)

    def inverse_state(self, state) -> np.ndarray:
        """The inverse model's state matching direct state ``z``.

        ``z'_i = S_i z_i + sum_{j>i} h_j z_j`` (so ``z'_0`` is the current output ``y``).
        Then ``inverse().run(y_desired, inverse_state(z))`` fed to this model from ``z``
        reproduces ``y_desired``.

        Parameters
        ----------
        state : array_like, shape (n,)
            A direct state reachable by the play operators: ``|z_i - z_{i-1}| <=
            r_i - r_{i-1}`` (every state produced by :meth:`final_state` is). For other
            states no matched inverse state exists.

        Raises
        ------
        ModelError
            If the model has no inverse or the state is not reachable (naming the index).
        """
        s = self._check_invertible()
        z = self._state(state)
        r = self.thresholds
        tol = 1e-9 * max(1.0, float(np.max(np.abs(z))), float(r[-1]))
        gap = np.abs(np.diff(z)) - np.diff(r)
        bad = np.flatnonzero(gap > tol)
        if bad.size:
            i = bad[0] + 1
            raise ModelError(
                f"state[{i}]: |z_{i} - z_{i - 1}| = {abs(z[i] - z[i - 1])} exceeds "
                f"r_{i} - r_{i - 1} = {r[i] - r[i - 1]}; not a state the play operators can reach"
            )
        hz = self.weights * z
        tail = np.sum(hz) - np.cumsum(hz)
        return s * z + tail
