"""What the lag and creep stages share: one float64 array of parameters and state, run by a
direct or an inverse kernel, which a fused chain may take over (:meth:`PackedStage.bind`)."""

from __future__ import annotations

import numpy as np

from piezo_hil.errors import ModelError

__all__ = ["PackedStage"]


class PackedStage:
    """Base of a stage whose parameters and state are the one array ``_p``.

    Subclasses set ``_kernels = (direct, inverse)`` (numba kernels ``kernel(x, p, out)``) and, in
    ``__init__``, ``_p``, ``_inverse`` and ``kernel_args = (_p,)``.
    """

    _kernels: tuple
    _p: np.ndarray
    _inverse: bool

    def bind(self, view: np.ndarray) -> None:
        """Move the stage's array into ``view`` (float64, of the array's length, e.g. part of a fused chain's array)."""
        view[:] = self._p
        self._p = view
        self.kernel_args = (view,)

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """One block (``out`` may be ``x``).

        Raises
        ------
        ModelError
            If the shapes differ.
        """
        if x.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of x, {x.shape}")
        self._kernels[1 if self._inverse else 0](x, self._p, out)
