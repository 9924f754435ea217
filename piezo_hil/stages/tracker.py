"""The actuator tracker: the direct model run on the voltage sent, so the loop knows the actuator's state.

Voltage (V) -> [amplifier lag] -> PI operators ``Gamma`` -> [output polynomial ``P``] -> [creep]
-> estimated deflection (um, static: without D(s)), each bracketed stage present when the model
has it. The compensators are matched to its state on every switch (:mod:`piezo_hil.stages.compensator`),
the reference starts where it says the actuator rests, and a block the driver refused is taken
back (:meth:`Tracker.save` before the block, :meth:`Tracker.restore`). After sample ``k`` the
tracker holds the amplifier's output and the operators one sample later (the lag's output at
``k + 1``, the value the hysteresis sees next), and the creep elements' state for the sample
after that, as the compensator's stages hold theirs.

Its arrays: the PI's rows (:class:`~piezo_hil.stages.PIStage`) and one array packing the other
stages (each stage object bound to its part, :meth:`~piezo_hil.stages.lag.LagStage.bind`):
``[lag offset, poly offset, poly size, creep offset, creep size, output now, parts...]``
(an offset < 0: the stage is absent).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep import CreepModel
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages.creep import CreepStage, _creep_kernel_py, creep_kernel
from piezo_hil.stages.gpi import _poly_kernel_py, pi_fast_kernel, poly_kernel, poly_pack
from piezo_hil.stages.lag import LAG_SIZE, LagStage, _lag_kernel_py, lag_kernel
from piezo_hil.stages.pi import PIStage, _pi_kernel_py

__all__ = ["Tracker", "tracker_kernel"]

_HEADER = 6
_OUT = 5


def _tracker_kernel_py(volt, tp, rhz, out):
    """Advance the tracker over the block's voltage ``volt`` (V); ``out`` (um) may not be ``volt``."""
    o = int(tp[0])
    if o >= 0:
        _lag_kernel_py(volt, tp[o:o + LAG_SIZE], out)
        _pi_kernel_py(out, rhz[0], rhz[1], rhz[2], out)
    else:
        _pi_kernel_py(volt, rhz[0], rhz[1], rhz[2], out)
    o = int(tp[1])
    if o >= 0:
        _poly_kernel_py(out, tp[o:o + int(tp[2])], out)
    o = int(tp[3])
    if o >= 0:
        _creep_kernel_py(out, tp[o:o + int(tp[4])], out)
    n = out.shape[0]
    if n > 0:
        tp[_OUT] = out[n - 1]


@njit(cache=True)
def tracker_kernel(volt, tp, rhz, out):
    """The numba twin of :func:`_tracker_kernel_py`."""
    o = int(tp[0])
    if o >= 0:
        lag_kernel(volt, tp[o:o + LAG_SIZE], out)
        pi_fast_kernel(out, rhz[0], rhz[1], rhz[2], out)
    else:
        pi_fast_kernel(volt, rhz[0], rhz[1], rhz[2], out)
    o = int(tp[1])
    if o >= 0:
        poly_kernel(out, tp[o:o + int(tp[2])], out)
    o = int(tp[3])
    if o >= 0:
        creep_kernel(out, tp[o:o + int(tp[4])], out)
    n = out.shape[0]
    if n > 0:
        tp[_OUT] = out[n - 1]


class Tracker:
    """The actuator's direct model on the voltage sent, with its state.

    Parameters
    ----------
    pi : PIModel
        The operators ``Gamma`` (V -> um).
    sample_rate_hz : float
        Loop rate (Hz).
    asymmetric : AsymmetricPIModel, optional
        ``y = P(Gamma[u])``; its ``pi`` must be ``pi``.
    creep : CreepModel, optional
    lag_s : float, optional
        The amplifier's time constant (s); None: the operators see the voltage sent.
    state : array_like, shape (n,), optional
        Operator state (rest by default).

    Raises
    ------
    ModelError
        For a model part of the wrong type or a bad state.
    """

    __slots__ = ("_pi", "_lag", "_poly", "_creep", "_tp", "_asym", "kernel_args")

    def __init__(self, pi: PIModel, sample_rate_hz: float, *, asymmetric: AsymmetricPIModel | None = None,
                 creep: CreepModel | None = None, lag_s: float | None = None, state=None) -> None:
        if asymmetric is not None and (not isinstance(asymmetric, AsymmetricPIModel) or asymmetric.pi != pi):
            raise ModelError("tracker asymmetric: expected an AsymmetricPIModel over the tracker's pi")
        self._pi = PIStage(pi, state)
        self._asym = asymmetric
        self._lag = None if lag_s is None else LagStage(lag_s, sample_rate_hz)
        self._poly = None if asymmetric is None else poly_pack(asymmetric, inverse=False)
        self._creep = None if creep is None else CreepStage(creep, sample_rate_hz)
        sizes = [LAG_SIZE if self._lag else 0, 0 if self._poly is None else self._poly.shape[0],
                 self._creep.size if self._creep else 0]
        tp = np.zeros(_HEADER + sum(sizes))
        tp[[0, 1, 3]] = -1.0
        o = _HEADER
        if self._lag is not None:
            tp[0] = o
            self._lag.bind(tp[o:o + LAG_SIZE])
            o += LAG_SIZE
        if self._poly is not None:
            tp[1], tp[2] = o, sizes[1]
            tp[o:o + sizes[1]] = self._poly
            self._poly = tp[o:o + sizes[1]]
            o += sizes[1]
        if self._creep is not None:
            tp[3], tp[4] = o, sizes[2]
            self._creep.bind(tp[o:o + sizes[2]])
        self._tp = tp
        self.kernel_args = (tp, self._pi.kernel_args[0])
        """``(tp, rhz)``: the packed stages and the PI's rows, for :func:`tracker_kernel`; updated in place."""
        self._refresh()

    @property
    def pi(self) -> PIModel:
        """The operators' model."""
        return self._pi.model

    @property
    def has_lag(self) -> bool:
        """True if the amplifier's lag is modelled."""
        return self._lag is not None

    @property
    def state(self) -> np.ndarray:
        """A copy of the operator state ``z`` (V)."""
        return self._pi.state

    @property
    def amplifier_v(self) -> float | None:
        """The amplifier's output (V) the operators see next; None without a lag."""
        return None if self._lag is None else float(self._lag.state[0])

    @property
    def creep_state(self) -> np.ndarray | None:
        """A copy of the creep elements' state (um); None without creep."""
        return None if self._creep is None else self._creep.state

    def output(self) -> float:
        """The estimated (static) deflection now (um): the last output sample, or the rest value."""
        return float(self._tp[_OUT])

    def reset(self, state=None, amplifier_v: float = 0.0, creep=None) -> None:
        """Set the operator state (rest by default), the amplifier's output and the creep (none by default).

        Raises
        ------
        ModelError
            For a state of the wrong shape or non-finite.
        """
        self._pi.reset(state)
        if self._lag is not None:
            self._lag.reset(amplifier_v)
        if self._creep is not None:
            self._creep.reset(creep)
        self._refresh()

    def _refresh(self) -> None:
        q = self._pi.output()
        if self._poly is not None:
            q = float(self._asym.output_poly(q))
        c = 0.0 if self._creep is None else float(self._creep.state.sum())
        self._tp[_OUT] = q + c
        if not math.isfinite(self._tp[_OUT]):
            raise ModelError(f"tracker state: the output is not finite ({self._tp[_OUT]})")

    @property
    def save_size(self) -> int:
        """Floats :meth:`save` writes."""
        return self._tp.shape[0] + self._pi.kernel_args[0].shape[1]

    def process(self, volt: np.ndarray, out: np.ndarray) -> None:
        """One block of voltage sent (V) -> estimated deflection (um); ``out`` must not alias ``volt``.

        Raises
        ------
        ModelError
            If the shapes differ.
        """
        if volt.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of volt, {volt.shape}")
        tracker_kernel(volt, self._tp, self._pi.kernel_args[0], out)


def _save_py(tp, rhz, buf):
    """Copy the tracker's state (``tp`` and the operator row) into ``buf``."""
    n = tp.shape[0]
    for i in range(n):
        buf[i] = tp[i]
    for i in range(rhz.shape[1]):
        buf[n + i] = rhz[2, i]


def _restore_py(tp, rhz, buf):
    """The inverse of :func:`_save_py`."""
    n = tp.shape[0]
    for i in range(n):
        tp[i] = buf[i]
    for i in range(rhz.shape[1]):
        rhz[2, i] = buf[n + i]


save_kernel = njit(cache=True)(_save_py)
restore_kernel = njit(cache=True)(_restore_py)
