"""The loop's per-block chain in one numba call: reference -> shaper -> compensator -> limiter ->
actuator tracker.

The compensator (:mod:`piezo_hil.stages.compensator`) is the paper's (the PI inverse, or
1/gain) or the full chain that follows the physics ([lag model] -> [creep inverse] ->
hysteresis inverse -> [lag inverse]); the tracker (:mod:`piezo_hil.stages.tracker`) runs the
direct model ([lag] -> PI -> [P] -> [creep]) on the limited voltage.

Called per 20-sample block, each stage's numba call costs about 0.2 us plus 65 ns per array
argument, and its Python method as much again: 4 to 5 us per block for the five stages,
against 0.4 us of arithmetic. One call taking every stage's arrays costs about 1.5 us. The
stage objects still own their state: the fused kernels take the arrays each stage exposes
as ``kernel_args`` (updated in place, never replaced) and run the stages' own kernels in
order, so the result is the stages' result, sample for sample.

Each array argument costs about 65 ns to pass, so the stages expose their arrays packed
(the shaper's in two, the compensator's and the tracker's in two each: the PI's rows and one
array for every other stage, the limiter's parameters with its state) and the kernels' scratch
(commanded voltage, tracker output) is one array.

The tracker runs before the driver gets the block; the scratch keeps the limiter's and the
tracker's state from before the block, so a block the driver refused can be taken back
(:func:`undo_block`).

Bumpless transfer (:func:`start_transfer`): when the compensator changes while armed (PI
inverse on or off, paper or full chain), the new one would map the same shaped reference to
another voltage (6.8 V in one sample after a 15 um sine). Its input starts instead where it
gives the voltage on the actuator now (:meth:`~piezo_hil.stages.compensator.Compensator.transfer`
matches its states to the tracker's and returns that input), and the offset to the shaped reference fades
out as a raised cosine, ``offset (1 + cos(pi j / n)) / 2`` at sample ``j < n``: the first
voltage is the last one plus the usual per-sample change, the slope is continuous at both
ends, and over ``n`` samples of ``N`` resonance periods the residual vibration is about
``1 / (N^2 - 1)`` of the offset. The shaped signal the loop hands on includes the offset (it
is the compensator's input), so the model maps the voltage to the shaped signal throughout.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from piezo_hil.stages import LimiterStage, ShaperStage
from piezo_hil.stages.compensator import Compensator, compensator_kernel
from piezo_hil.stages.limiter import limiter_kernel
from piezo_hil.stages.reference import ReferenceGenerator
from piezo_hil.stages.reference import reference_kernel
from piezo_hil.stages.shaper import shaper_kernel
from piezo_hil.stages.tracker import Tracker, restore_kernel, save_kernel, tracker_kernel

__all__ = ["chain_kernel", "output_kernel", "chain_scratch", "compensate_block", "output_block", "undo_block",
           "start_transfer", "transfer_left", "vcmd_offset"]

_TRANSFER = 3  # the scratch's last values: [offset (um), samples done, samples in the transfer]


def _output_kernel_py(vcmd, limiter_params, clamped_flag, slew_flag, tp, trhz, volt, flags, scratch):
    """Limiter then tracker over one block, keeping their previous state.

    Parameters
    ----------
    vcmd : ndarray, float64, shape (N,)
        Commanded voltage (V).
    limiter_params, clamped_flag, slew_flag
        :class:`~piezo_hil.stages.LimiterStage` ``kernel_args``: ``[v_min, v_max, max_step,
        last output]`` (the last is updated) and the flag bits.
    tp, trhz : ndarray
        :class:`~piezo_hil.stages.tracker.Tracker` ``kernel_args`` (updated).
    volt : ndarray, float64, shape (N,)
        Receives the limited voltage (V).
    flags : ndarray, uint8, shape (N,)
        OR-ed with the limiter's bits.
    scratch : ndarray, float64
        From :func:`chain_scratch`: receives the limiter's and the tracker's state from before
        the block (``[0]``, ``[1:1 + S]``), then room for the commanded voltage and the
        tracker's output (um).
    """
    n = volt.shape[0]
    s = tp.shape[0] + trhz.shape[1]
    scratch[0] = limiter_params[3]
    save_kernel(tp, trhz, scratch[1:1 + s])
    limiter_kernel(vcmd, limiter_params[0], limiter_params[1], limiter_params[2], limiter_params[3:],
                   clamped_flag, slew_flag, volt, flags)
    tracker_kernel(volt, tp, trhz, scratch[1 + s + n:1 + s + 2 * n])


output_kernel = njit(cache=True)(_output_kernel_py)


def _chain_kernel_py(ref_kind, ref_params, ref_table, ref_lo, ref_hi, ref_flag, j0, base_flags,
                     shaper_ints, shaper_floats, cp, crhz, limiter_params, clamped_flag, slew_flag, tp, trhz,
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
    cp, crhz : ndarray
        :class:`~piezo_hil.stages.compensator.Compensator` ``kernel_args`` (updated): shaped -> command.
    limiter_params, clamped_flag, slew_flag, tp, trhz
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
    v0 = 1 + tp.shape[0] + trhz.shape[1]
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
    compensator_kernel(shaped, cp, crhz, vcmd)
    output_kernel(vcmd, limiter_params, clamped_flag, slew_flag, tp, trhz, volt, flags, scratch)
    for i in range(n):  # a stage gone wrong must not go unnoticed: the caller faults
        if not (math.isfinite(shaped[i]) and math.isfinite(vcmd[i]) and math.isfinite(volt[i])):
            return i
    return -1


chain_kernel = njit(cache=True)(_chain_kernel_py)


def chain_scratch(block_size: int, tracker: Tracker) -> np.ndarray:
    """The kernels' scratch for blocks of up to ``block_size`` samples and this tracker.

    Layout: the limiter's and the tracker's state from before the last block
    (``1 + tracker.save_size``), the commanded voltage, the tracker's output (``block_size``
    each), the bumpless transfer (3: offset, samples done, samples in all; none at first).
    """
    return np.zeros(1 + tracker.save_size + 2 * int(block_size) + _TRANSFER)


def vcmd_offset(tracker: Tracker) -> int:
    """Where the last block's commanded voltage starts in the scratch."""
    return 1 + tracker.save_size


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


def compensate_block(reference: ReferenceGenerator, shaper: ShaperStage, compensator: Compensator,
                     limiter: LimiterStage, tracker: Tracker, first_sample: int, base_flags: int,
                     ref: np.ndarray, shaped: np.ndarray, volt: np.ndarray, flags: np.ndarray,
                     scratch: np.ndarray) -> int:
    """One armed block through every stage (one kernel call; no checks but one: the hot path).

    Parameters
    ----------
    reference, shaper, compensator, limiter, tracker
        The stages.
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
        ``scratch[vcmd_offset(tracker):][:N]``.
    """
    bad = chain_kernel(*reference.kernel_args, first_sample - reference.start_sample, base_flags,
                       *shaper.kernel_args, *compensator.kernel_args, *limiter.kernel_args, *tracker.kernel_args,
                       ref, shaped, volt, flags, scratch)
    reference.last_um = ref[-1]
    return bad


def output_block(limiter: LimiterStage, tracker: Tracker, vcmd: np.ndarray, volt: np.ndarray, flags: np.ndarray,
                 scratch: np.ndarray) -> None:
    """Limiter then tracker over one block of commanded voltage ``vcmd`` (V); see :func:`compensate_block`."""
    output_kernel(vcmd, *limiter.kernel_args, *tracker.kernel_args, volt, flags, scratch)


def undo_block(limiter: LimiterStage, tracker: Tracker, scratch: np.ndarray) -> None:
    """Put the limiter and the tracker back in their state from before the last block."""
    limiter.reset(float(scratch[0]))
    tp, trhz = tracker.kernel_args
    restore_kernel(tp, trhz, scratch[1:1 + tracker.save_size])
