"""The compensator between the shaper and the limiter: shaped reference (um) -> commanded voltage (V).

It follows the physics backwards (the actuator: voltage -> amplifier lag -> hysteresis ->
output polynomial -> creep -> D(s)):

    shaped -> [lag model] -> [creep inverse] -> hysteresis inverse -> [lag inverse] -> command

with the hysteresis inverse ``1 / gain``, the classical PI inverse, or the asymmetric PI's
(``P^{-1}`` then the PI inverse from the matched state); each bracketed stage is present when
built with it. A non-finite value reaching the PI inverse makes the command non-finite from
that sample on (the play operators would hold their state on it and hide it; the chain faults). The lag model's output at ``k`` is the lagged reference one sample after input
``k``, so the lag inverse (``u[k] = w[k-1] + (w[k] - w[k-1]) / b``) is causal, and the whole is
exact: from the direct model's state, actuator(compensator(x)) is the lag model's output, a
linear first-order filter of the shaped reference that the shaper design may include. The
paper's chain is the same object with the PI inverse alone.

:meth:`Compensator.transfer` matches every stage's state to the tracker's
(:class:`~piezo_hil.stages.tracker.Tracker`: the operators, the amplifier's output, the creep) and
returns the input that makes the next command equal the last one, exactly: the start of a
bumpless transfer (:func:`piezo_hil.stages.chain.start_transfer`), without allocating.

Arrays: one packing the stages other than the PI's rows (each stage object bound to its part):
``[kind (0 gain, 1 PI, 2 asymmetric), 1 / gain, gain, lag offset, creep offset, creep size,
poly offset, poly size, lag-inverse offset, parts...]`` (an offset < 0: absent), and the inverse
PI's rows (a 3 x 1 placeholder for ``1 / gain``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep import CreepModel
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages.creep import CreepStage, _creep_inverse_kernel_py, creep_inverse_kernel
from piezo_hil.stages.gpi import AsymmetricPIInverseStage, _poly_inverse_kernel_py, pi_fast_kernel, poly_inverse_kernel
from piezo_hil.stages.lag import LAG_SIZE, LagStage, _lag_inverse_kernel_py, _lag_kernel_py, lag_inverse_kernel, lag_kernel
from piezo_hil.stages.pi import PIStage, _pi_kernel_py

__all__ = ["Compensator", "compensator_kernel", "transfer_kernel"]

_HEADER = 9
_KIND_GAIN, _KIND_PI, _KIND_ASYM = 0.0, 1.0, 2.0


def _compensator_kernel_py(x, cp, rhz, out):
    """``out`` = the command (V) for the shaped reference ``x`` (um); ``out`` may not be ``x``."""
    n = x.shape[0]
    o = int(cp[3])
    if o >= 0:
        _lag_kernel_py(x, cp[o:o + LAG_SIZE], out)
    else:
        for i in range(n):
            out[i] = x[i]
    o = int(cp[4])
    if o >= 0:
        _creep_inverse_kernel_py(out, cp[o:o + int(cp[5])], out)
    kind = cp[0]
    bad = n
    if kind == _KIND_GAIN:
        g = cp[1]
        for i in range(n):
            out[i] = out[i] * g
    else:
        o = int(cp[6])
        if o >= 0:
            _poly_inverse_kernel_py(out, cp[o:o + int(cp[7])], out)
        for i in range(n):  # the play operators hold on a nan input: find it before they hide it
            if not math.isfinite(out[i]):
                bad = i
                break
        _pi_kernel_py(out, rhz[0], rhz[1], rhz[2], out)
    o = int(cp[8])
    if o >= 0:
        _lag_inverse_kernel_py(out, cp[o:o + LAG_SIZE], out)
    for i in range(bad, n):
        out[i] = math.nan


@njit(cache=True)
def compensator_kernel(x, cp, rhz, out):
    """The numba twin of :func:`_compensator_kernel_py`."""
    n = x.shape[0]
    o = int(cp[3])
    if o >= 0:
        lag_kernel(x, cp[o:o + LAG_SIZE], out)
    else:
        for i in range(n):
            out[i] = x[i]
    o = int(cp[4])
    if o >= 0:
        creep_inverse_kernel(out, cp[o:o + int(cp[5])], out)
    kind = cp[0]
    bad = n
    if kind == _KIND_GAIN:
        g = cp[1]
        for i in range(n):
            out[i] = out[i] * g
    else:
        o = int(cp[6])
        if o >= 0:
            poly_inverse_kernel(out, cp[o:o + int(cp[7])], out)
        for i in range(n):  # the play operators hold on a nan input: find it before they hide it
            if not math.isfinite(out[i]):
                bad = i
                break
        pi_fast_kernel(out, rhz[0], rhz[1], rhz[2], out)
    o = int(cp[8])
    if o >= 0:
        lag_inverse_kernel(out, cp[o:o + LAG_SIZE], out)
    for i in range(bad, n):
        out[i] = math.nan


def _transfer_kernel_py(cp, rhz, tp, trhz, u_last):
    """Match ``cp``/``rhz`` to the tracker's ``tp``/``trhz`` and return the input giving ``u_last`` next.

    The amplifier's output now ``v`` (the tracker's lag state, else ``u_last``); one sample of
    ``u_last`` brings it to ``v1``. The static model from the operators ``z`` (not changed) and
    the creep ``c`` gives ``p1`` at ``v1`` and ``pu`` at ``u_last``. The input is ``pu`` and the lag
    model's state ``(p1 - b pu) / (1 - b)``, so its next output is ``p1`` (the chain's command is
    then ``u_last`` exactly) and the ones after continue the amplifier's own approach to
    ``u_last`` (without a lag: input ``p1 = pu``). The other states: the creep inverse ``c``, the
    inverse PI the state matched to ``z``, the lag inverse ``v``.
    """
    r = trhz[0]
    h = trhz[1]
    z = trhz[2]
    m = z.shape[0]
    to = int(tp[0])
    v = tp[to + 2] if to >= 0 else u_last
    lo = int(cp[3])
    b = cp[lo] if lo >= 0 else 1.0
    v1 = v + b * (u_last - v)
    kind = cp[0]
    total = 0.0
    co = int(cp[4])
    if co >= 0:
        k = int(cp[5]) // 3
        tc = int(tp[3])
        for j in range(k):
            c = tp[tc + 2 * k + j] if tc >= 0 and int(tp[4]) // 3 == k else 0.0
            cp[co + 2 * k + j] = c
            total += c
    p1 = 0.0
    pu = 0.0
    for which in range(2):
        vv = v1 if which == 0 else u_last
        if kind == _KIND_GAIN:
            sv = vv * cp[2]
        else:
            q = 0.0
            for i in range(m):
                zi = min(max(z[i], vv - r[i]), vv + r[i])
                q += h[i] * zi
            sv = q
            po = int(cp[6])
            if po >= 0:  # P, tangent lines beyond its range (pp layout: piezo_hil.stages.gpi)
                pp = cp[po:po + int(cp[7])]
                if q <= pp[1]:
                    sv = pp[3] + pp[5] * (q - pp[1])
                elif q >= pp[2]:
                    sv = pp[4] + pp[6] * (q - pp[2])
                else:
                    top = 9 + int(pp[8]) - 1
                    sv = pp[top]
                    for j in range(top - 1, 8, -1):
                        sv = sv * q + pp[j]
        if which == 0:
            p1 = sv + total
        else:
            pu = sv + total
    if kind != _KIND_GAIN:  # the inverse's state matched to z: z'_i = S_i z_i + sum_{j>i} h_j z_j
        zs = rhz[2]
        tail = 0.0
        for i in range(m - 1, -1, -1):
            zs[i] = tail
            tail += h[i] * z[i]
        part = 0.0
        for i in range(m):
            part += h[i]
            zs[i] += part * z[i]
    li = int(cp[8])
    if li >= 0:
        cp[li + 2] = v
    if lo >= 0:
        cp[lo + 2] = (p1 - b * pu) / (1.0 - b)
        return pu
    return p1


transfer_kernel = njit(cache=True)(_transfer_kernel_py)


class Compensator:
    """Shaped reference (um) -> commanded voltage (V), with every stage's state.

    Parameters
    ----------
    hysteresis : float, PIModel or AsymmetricPIModel
        What the hysteresis inverse inverts: a linear gain (um/V, > 0), a classical PI model or
        an asymmetric PI model.
    sample_rate_hz : float
        Loop rate (Hz).
    creep : CreepModel, optional
        Creep elements to invert.
    lag_s : float, optional
        The amplifier's time constant (s): the lag model and the lag inverse.

    Raises
    ------
    ModelError
        For a model part of the wrong type, a bad gain, rate or time constant.
    """

    __slots__ = ("_hyst", "_lag", "_creep", "_inv", "_lag_inv", "_cp", "_stages", "kernel_args")

    def __init__(self, hysteresis, sample_rate_hz: float, *, creep: CreepModel | None = None,
                 lag_s: float | None = None) -> None:
        self._hyst = hysteresis
        self._lag = None if lag_s is None else LagStage(lag_s, sample_rate_hz)
        self._creep = None if creep is None else CreepStage(creep, sample_rate_hz, inverse=True)
        self._lag_inv = None if lag_s is None else LagStage(lag_s, sample_rate_hz, inverse=True)
        if isinstance(hysteresis, AsymmetricPIModel):
            kind, self._inv = _KIND_ASYM, AsymmetricPIInverseStage(hysteresis)
            rhz, gain, pp = self._inv.pi_stage.kernel_args[0], 1.0, self._inv.kernel_args[0]
        elif isinstance(hysteresis, PIModel):
            kind, self._inv = _KIND_PI, PIStage.inverse_of(hysteresis)
            rhz, gain, pp = self._inv.kernel_args[0], 1.0, None
        elif isinstance(hysteresis, (int, float, np.floating)) and not isinstance(hysteresis, bool):
            if not (math.isfinite(hysteresis) and hysteresis > 0):
                raise ModelError(f"gain_um_per_v: must be finite and > 0, got {hysteresis!r}")
            kind, self._inv, rhz, gain, pp = _KIND_GAIN, None, np.zeros((3, 1)), float(hysteresis), None
        else:
            raise ModelError(f"hysteresis: expected a gain (um/V), a PIModel or an AsymmetricPIModel, "
                             f"got {type(hysteresis).__name__}")
        sizes = (LAG_SIZE if self._lag else 0, self._creep.size if self._creep else 0,
                 0 if pp is None else pp.shape[0], LAG_SIZE if self._lag_inv else 0)
        cp = np.zeros(_HEADER + sum(sizes))
        cp[:_HEADER] = (kind, 1.0 / gain, gain, -1, -1, sizes[1], -1, sizes[2], -1)
        o = _HEADER
        for slot, stage, size in ((3, self._lag, sizes[0]), (4, self._creep, sizes[1]), (6, self._inv if pp is not None
                                                                                          else None, sizes[2]),
                                  (8, self._lag_inv, sizes[3])):
            if stage is not None:
                cp[slot] = o
                stage.bind(cp[o:o + size])
                o += size
        self._cp = cp
        self._stages = tuple(name for name, part in (("lag_model", self._lag), ("creep_inverse", self._creep))
                             if part is not None) + (
            {_KIND_GAIN: "gain_inverse", _KIND_PI: "pi_inverse", _KIND_ASYM: "asymmetric_pi_inverse"}[kind],
        ) + (("lag_inverse",) if self._lag_inv is not None else ())
        self.kernel_args = (cp, rhz)
        """``(cp, rhz)``: the packed stages and the inverse PI's rows, for :func:`compensator_kernel`."""

    @property
    def stages(self) -> tuple[str, ...]:
        """The stages in order: ``lag_model``, ``creep_inverse``, ``gain_inverse`` / ``pi_inverse`` /
        ``asymmetric_pi_inverse``, ``lag_inverse`` (those present)."""
        return self._stages

    @property
    def hysteresis(self):
        """What the hysteresis inverse inverts (gain, PIModel or AsymmetricPIModel)."""
        return self._hyst

    def transfer(self, tracker, u_last: float) -> float:
        """Match every state to ``tracker``'s and return the input (um) whose command is ``u_last`` (V).

        The first sample after it, with that input, gives ``u_last`` to rounding (the voltage
        does not jump); see :func:`_transfer_kernel_py`. No allocation.
        """
        tp, trhz = tracker.kernel_args
        cp, rhz = self.kernel_args
        if self._inv is not None and trhz.shape[1] != rhz.shape[1]:
            raise ModelError(f"tracker: {trhz.shape[1]} operators, the compensator has {rhz.shape[1]}")
        return float(transfer_kernel(cp, rhz, tp, trhz, float(u_last)))

    def process(self, x: np.ndarray, out: np.ndarray) -> None:
        """One block: ``out[k]`` is the command (V) for shaped reference ``x[k]`` (um); no aliasing.

        Raises
        ------
        ModelError
            If the shapes differ.
        """
        if x.shape != out.shape:
            raise ModelError(f"out: shape {out.shape} must equal the shape of x, {x.shape}")
        compensator_kernel(x, self._cp, self.kernel_args[1], out)
