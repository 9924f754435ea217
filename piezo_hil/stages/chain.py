"""The loop's per-block chain in one numba call: reference -> shaper -> PI inverse (or
1/gain) -> limiter -> actuator tracker.

Called per 20-sample block, each stage's numba call costs about 0.2 us plus 65 ns per array
argument, and its Python method as much again: 4 to 5 us per block for the five stages,
against 0.4 us of arithmetic. One call taking every stage's arrays costs about 1.5 us. The
stage objects still own their state: the fused kernels take the arrays each stage exposes
as ``kernel_args`` (updated in place, never replaced) and run the stages' own kernels in
order, so the result is the stages' result, sample for sample.

Each array argument costs about 65 ns to pass, so the stages expose their arrays packed
(the shaper's in two, the PI stages' as the rows of one, the limiter's parameters with its
state) and the kernels' scratch (commanded voltage, tracker output) is one array.

The tracker (the direct PI model, following the actuator's operator state) runs before the
driver gets the block; the scratch keeps the limiter's and the tracker's state from before
the block, so a block the driver refused can be taken back (:func:`undo_block`).

Bumpless transfer (:func:`start_transfer`): when the compensator changes while armed (PI
inverse on or off), the new one would map the same shaped reference to another voltage (6.8 V
in one sample after a 15 um sine). Its input starts instead at the deflection that makes it
give the voltage on the actuator now (the tracked deflection for the PI inverse from the
matched state, ``v gain`` for the linear gain), and the offset to the shaped reference fades
out as a raised cosine, ``offset (1 + cos(pi j / n)) / 2`` at sample ``j < n``: the first
voltage is the last one plus the usual per-sample change, the slope is continuous at both
ends, and over ``n`` samples of ``N`` resonance periods the residual vibration is about
``1 / (N^2 - 1)`` of the offset. The shaped signal the loop hands on includes the offset (it
is the compensator's input), so ``P(voltage) = shaped`` holds throughout.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import reference_kernel
from piezo_hil.stages import LimiterStage, PIStage, ShaperStage
from piezo_hil.stages.limiter import limiter_kernel
from piezo_hil.stages.pi import pi_kernel
from piezo_hil.stages.shaper import shaper_kernel

__all__ = ["chain_kernel", "output_kernel", "chain_scratch", "compensate_block", "output_block", "undo_block",
           "start_transfer", "transfer_left"]

_TRANSFER = 3  # the scratch's last values: [offset (um), samples done, samples in the transfer]

_NO_PI = (np.zeros((3, 1)),)  # a typed placeholder when the compensator is 1/gain


def _output_kernel_py(vcmd, limiter_params, clamped_flag, slew_flag, tracker, volt, flags, scratch):
    """Limiter then tracker over one block, keeping their previous state.

    Parameters
    ----------
    vcmd : ndarray, float64, shape (N,)
        Commanded voltage (V).
    limiter_params, clamped_flag, slew_flag
        :class:`~piezo_hil.stages.LimiterStage` ``kernel_args``: ``[v_min, v_max, max_step,
        last output]`` (the last is updated) and the flag bits.
    tracker : ndarray, float64, shape (3, M)
        The tracker's thresholds, weights and operator state (updated), :class:`~piezo_hil.stages.PIStage`
        ``kernel_args``.
    volt : ndarray, float64, shape (N,)
        Receives the limited voltage (V).
    flags : ndarray, uint8, shape (N,)
        OR-ed with the limiter's bits.
    scratch : ndarray, float64, shape (1 + M + 2 N,)
        From :func:`chain_scratch`: receives the limiter's and the tracker's state from before
        the block (``[0]``, ``[1:1 + M]``), then room for the commanded voltage and the
        tracker's output (um).
    """
    n = volt.shape[0]
    m = tracker.shape[1]
    scratch[0] = limiter_params[3]
    for i in range(m):
        scratch[1 + i] = tracker[2, i]
    limiter_kernel(vcmd, limiter_params[0], limiter_params[1], limiter_params[2], limiter_params[3:],
                   clamped_flag, slew_flag, volt, flags)
    pi_kernel(volt, tracker[0], tracker[1], tracker[2], scratch[1 + m + n:1 + m + 2 * n])


output_kernel = njit(cache=True)(_output_kernel_py)


def _chain_kernel_py(ref_kind, ref_params, ref_table, ref_lo, ref_hi, ref_flag, j0, base_flags,
                     shaper_ints, shaper_floats, use_pi, pi_inverse, inv_gain,
                     limiter_params, clamped_flag, slew_flag, tracker,
                     ref, shaped, volt, flags, scratch):
    """The armed block: reference (um) -> shaped (um) -> commanded (V) -> limited (V) -> tracked.

    Parameters
    ----------
    ref_kind, ref_params, ref_table, ref_lo, ref_hi, ref_flag, j0, base_flags
        :func:`~piezo_hil.reference.reference_kernel`'s arguments (``j0``: program-relative
        index of the block's first sample); it writes ``ref`` and sets ``flags``.
    shaper_ints, shaper_floats : ndarray
        :class:`~piezo_hil.stages.ShaperStage` ``kernel_args``: ``[pos, delays...]`` and
        ``[weights..., ring...]`` of :func:`~piezo_hil.stages.shaper.shaper_kernel`; it writes ``shaped``.
    use_pi : bool
        Compensate with the PI inverse ``pi_inverse`` (shape (3, K): thresholds, weights,
        state), else ``vcmd = shaped * inv_gain`` (V/um).
    limiter_params, clamped_flag, slew_flag, tracker
        As in :func:`output_kernel`.
    ref, shaped, volt : ndarray, float64, shape (N,)
        Reference (um), shaped reference (um), limited voltage (V).
    flags : ndarray, uint8, shape (N,)
        Set to ``base_flags`` plus every stage's bits.
    scratch : ndarray
        From :func:`chain_scratch`, as in :func:`output_kernel`; its last three values are the
        bumpless transfer in progress (:func:`start_transfer`), added to ``shaped``.

    Returns
    -------
    int
        The index of the block's first sample whose shaped reference, commanded voltage or
        limited voltage is not finite, or -1 if every sample is finite.
    """
    n = ref.shape[0]
    taps = shaper_ints.shape[0] - 1
    v0 = 1 + tracker.shape[1]
    vcmd = scratch[v0:v0 + n]
    reference_kernel(ref_kind, j0, ref_params, ref_table, ref_lo, ref_hi, base_flags, ref_flag, ref, flags)
    shaper_kernel(ref, shaper_ints[1:], shaper_floats[:taps], shaper_floats[taps:], shaper_ints[:1], shaped)
    t = scratch.shape[0] - 3
    if scratch[t + 1] < scratch[t + 2]:  # a bumpless transfer: the offset fades out as a raised cosine
        offset, done, total = scratch[t], scratch[t + 1], scratch[t + 2]
        for i in range(n):
            j = done + i
            if j < total:
                shaped[i] += offset * 0.5 * (1.0 + math.cos(math.pi * j / total))
        scratch[t + 1] = min(done + n, total)
    if use_pi:
        pi_kernel(shaped, pi_inverse[0], pi_inverse[1], pi_inverse[2], vcmd)
    else:
        for i in range(n):
            vcmd[i] = shaped[i] * inv_gain
    output_kernel(vcmd, limiter_params, clamped_flag, slew_flag, tracker, volt, flags, scratch)
    for i in range(n):  # a stage gone wrong must not go unnoticed: the caller faults
        if not (math.isfinite(shaped[i]) and math.isfinite(vcmd[i]) and math.isfinite(volt[i])):
            return i
    return -1


chain_kernel = njit(cache=True)(_chain_kernel_py)


def chain_scratch(block_size: int, tracker: PIStage) -> np.ndarray:
    """The kernels' scratch for blocks of up to ``block_size`` samples and this tracker.

    Layout: the limiter's and the tracker's state from before the last block
    (``1 + n_operators``), the commanded voltage, the tracker's output (``block_size`` each),
    the bumpless transfer (3: offset, samples done, samples in all; none at first).
    """
    return np.zeros(1 + tracker.kernel_args[0].shape[1] + 2 * int(block_size) + _TRANSFER)


def start_transfer(scratch: np.ndarray, offset_um: float, n_samples: int) -> None:
    """Start a bumpless transfer: the next armed blocks add ``offset_um`` to the compensator's
    input, fading out as a raised cosine over ``n_samples`` (any transfer in progress ends).

    Parameters
    ----------
    scratch : ndarray
        From :func:`chain_scratch`.
    offset_um : float
        The new compensator's input that reproduces the actuator's voltage now, minus the
        last shaped reference (um); finite.
    n_samples : int
        Length of the fade (samples); 0 ends any transfer.
    """
    t = scratch.shape[0] - _TRANSFER
    scratch[t:] = (float(offset_um), 0.0, float(max(0, int(n_samples))))


def transfer_left(scratch: np.ndarray) -> int:
    """Samples of the bumpless transfer still to come (0: none in progress)."""
    t = scratch.shape[0] - _TRANSFER
    return int(scratch[t + 2] - scratch[t + 1])


def compensate_block(reference: ReferenceGenerator, shaper: ShaperStage, compensator: PIStage | None,
                     inv_gain: float, limiter: LimiterStage, tracker: PIStage, first_sample: int, base_flags: int,
                     ref: np.ndarray, shaped: np.ndarray, volt: np.ndarray, flags: np.ndarray,
                     scratch: np.ndarray) -> int:
    """One armed block through every stage (one kernel call; no checks but one: the hot path).

    Parameters
    ----------
    reference, shaper, compensator, limiter, tracker
        The stages; ``compensator`` None compensates with ``inv_gain`` (V/um) instead.
    first_sample : int
        Loop index of the block's first sample (at or after the reference program's start).
    base_flags : int
        Flag bits of every sample of the block.
    ref, shaped, volt : ndarray, float64, C-contiguous, shape (N,)
        Reference (um), shaped reference (um) and limited voltage (V); distinct arrays.
    flags : ndarray, uint8, shape (N,)
        The block's flags (overwritten).
    scratch : ndarray
        From :func:`chain_scratch` for ``tracker`` and at least ``N`` samples.

    Returns
    -------
    int
        -1 if every shaped, commanded and limited sample is finite, else the first index that
        is not (the caller faults; :func:`chain_kernel`). The commanded voltage is in
        ``scratch[1 + M:1 + M + N]`` (``M`` the tracker's operators).
    """
    pa = _NO_PI if compensator is None else compensator.kernel_args
    bad = chain_kernel(*reference.kernel_args, first_sample - reference.start_sample, base_flags,
                       *shaper.kernel_args, compensator is not None, *pa, inv_gain,
                       *limiter.kernel_args, *tracker.kernel_args, ref, shaped, volt, flags, scratch)
    reference.last_um = ref[-1]
    return bad


def output_block(limiter: LimiterStage, tracker: PIStage, vcmd: np.ndarray, volt: np.ndarray, flags: np.ndarray,
                 scratch: np.ndarray) -> None:
    """Limiter then tracker over one block of commanded voltage ``vcmd`` (V); see :func:`compensate_block`."""
    output_kernel(vcmd, *limiter.kernel_args, *tracker.kernel_args, volt, flags, scratch)


def undo_block(limiter: LimiterStage, tracker: PIStage, scratch: np.ndarray) -> None:
    """Put the limiter and the tracker back in their state from before the last block."""
    m = tracker.kernel_args[0].shape[1]
    limiter.reset(float(scratch[0]))
    tracker.reset(scratch[1:1 + m])
