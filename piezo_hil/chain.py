"""The loop's per-block chain in one numba call: reference -> shaper -> PI inverse (or
1/gain) -> limiter -> actuator tracker.

Called per 20-sample block, each stage's numba call costs about 0.2 us plus 65 ns per array
argument, and its Python method as much again: 4 to 5 us per block for the five stages,
against 0.4 us of arithmetic. One call taking every stage's arrays costs about 1.5 us. The
stage objects still own their state: the fused kernels take the arrays each stage exposes
as ``kernel_args`` (updated in place, never replaced) and run the stages' own kernels in
order, so the result is the stages' result, sample for sample.

The tracker (the direct PI model, following the actuator's operator state) runs before the
driver gets the block; ``undo`` keeps the limiter's and the tracker's state from before the
block, so a block the driver refused can be taken back (:func:`undo_block`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .reference import ReferenceGenerator, reference_kernel
from .stages import LimiterStage, PIStage, ShaperStage
from .stages.limiter import limiter_kernel
from .stages.pi import pi_kernel
from .stages.shaper import shaper_kernel

__all__ = ["chain_kernel", "output_kernel", "compensate_block", "output_block", "undo_block", "undo_buffer"]

_NO_PI = (np.zeros(1), np.zeros(1), np.zeros(1))  # typed placeholders when the compensator is 1/gain


def _output_kernel_py(vcmd, v_min, v_max, max_step, limiter_state, clamped_flag, slew_flag,
                      r_act, h_act, z_act, volt, track, flags, undo):
    """Limiter then tracker over one block, keeping their previous state in ``undo``.

    ``undo[0]`` receives the limiter's previous output (V), ``undo[1:]`` the tracker's
    operator state; ``volt`` the limited voltage (V), ``track`` the tracker's output (um);
    ``flags`` are OR-ed with the limiter's bits. See :func:`~piezo_hil.stages.limiter.limiter_kernel`
    and :func:`~piezo_hil.stages.pi.pi_kernel` for the other arguments.
    """
    undo[0] = limiter_state[0]
    for i in range(z_act.shape[0]):
        undo[1 + i] = z_act[i]
    limiter_kernel(vcmd, v_min, v_max, max_step, limiter_state, clamped_flag, slew_flag, volt, flags)
    pi_kernel(volt, r_act, h_act, z_act, track)


output_kernel = njit(cache=True)(_output_kernel_py)


def _chain_kernel_py(ref_kind, ref_params, ref_table, ref_lo, ref_hi, ref_flag, j0, base_flags,
                     delays, shaper_weights, ring, pos_arr,
                     use_pi, r_inv, h_inv, z_inv, inv_gain,
                     v_min, v_max, max_step, limiter_state, clamped_flag, slew_flag,
                     r_act, h_act, z_act,
                     ref, shaped, vcmd, volt, track, flags, undo):
    """The armed block: reference (um) -> shaped (um) -> commanded (V) -> limited (V) -> tracked.

    Parameters
    ----------
    ref_kind, ref_params, ref_table, ref_lo, ref_hi, ref_flag, j0, base_flags
        :func:`~piezo_hil.reference.reference_kernel`'s arguments (``j0``: program-relative
        index of the block's first sample); it writes ``ref`` and sets ``flags``.
    delays, shaper_weights, ring, pos_arr
        :func:`~piezo_hil.stages.shaper.shaper_kernel`'s; it writes ``shaped``.
    use_pi : bool
        Compensate with the PI inverse ``(r_inv, h_inv, z_inv)`` (:func:`~piezo_hil.stages.pi.pi_kernel`),
        else ``vcmd = shaped * inv_gain`` (V/um).
    v_min, v_max, max_step, limiter_state, clamped_flag, slew_flag, r_act, h_act, z_act
        The limiter's and the tracker's, as in :func:`output_kernel`.
    ref, shaped, vcmd, volt, track : ndarray, float64, shape (N,)
        Outputs of each stage.
    flags : ndarray, uint8, shape (N,)
        Set to ``base_flags`` plus every stage's bits.
    undo : ndarray, float64, shape (1 + len(z_act),)
        Receives the limiter's and tracker's state from before the block.
    """
    reference_kernel(ref_kind, j0, ref_params, ref_table, ref_lo, ref_hi, base_flags, ref_flag, ref, flags)
    shaper_kernel(ref, delays, shaper_weights, ring, pos_arr, shaped)
    if use_pi:
        pi_kernel(shaped, r_inv, h_inv, z_inv, vcmd)
    else:
        for i in range(shaped.shape[0]):
            vcmd[i] = shaped[i] * inv_gain
    output_kernel(vcmd, v_min, v_max, max_step, limiter_state, clamped_flag, slew_flag, r_act, h_act, z_act,
                  volt, track, flags, undo)


chain_kernel = njit(cache=True)(_chain_kernel_py)


def undo_buffer(tracker: PIStage) -> np.ndarray:
    """The ``undo`` array for a tracker (``1 + n_operators`` floats)."""
    return np.zeros(1 + tracker.kernel_args[2].shape[0])


def compensate_block(reference: ReferenceGenerator, shaper: ShaperStage, compensator: PIStage | None,
                     inv_gain: float, limiter: LimiterStage, tracker: PIStage, first_sample: int, base_flags: int,
                     ref: np.ndarray, shaped: np.ndarray, vcmd: np.ndarray, volt: np.ndarray, track: np.ndarray,
                     flags: np.ndarray, undo: np.ndarray) -> None:
    """One armed block through every stage (one kernel call; no checks: the hot path).

    Parameters
    ----------
    reference, shaper, compensator, limiter, tracker
        The stages; ``compensator`` None compensates with ``inv_gain`` (V/um) instead.
    first_sample : int
        Loop index of the block's first sample (at or after the reference program's start).
    base_flags : int
        Flag bits of every sample of the block.
    ref, shaped, vcmd, volt, track : ndarray, float64, C-contiguous, shape (N,)
        Reference (um), shaped reference (um), commanded and limited voltage (V), tracker
        output (um); distinct arrays.
    flags : ndarray, uint8, shape (N,)
        The block's flags (overwritten).
    undo : ndarray
        From :func:`undo_buffer` for ``tracker``.
    """
    pa = _NO_PI if compensator is None else compensator.kernel_args
    chain_kernel(*reference.kernel_args, first_sample - reference.start_sample, base_flags,
                 *shaper.kernel_args, compensator is not None, *pa, inv_gain,
                 *limiter.kernel_args, *tracker.kernel_args, ref, shaped, vcmd, volt, track, flags, undo)
    reference.last_um = ref[-1]


def output_block(limiter: LimiterStage, tracker: PIStage, vcmd: np.ndarray, volt: np.ndarray, track: np.ndarray,
                 flags: np.ndarray, undo: np.ndarray) -> None:
    """Limiter then tracker over one block of commanded voltage ``vcmd`` (V); see :func:`compensate_block`."""
    output_kernel(vcmd, *limiter.kernel_args, *tracker.kernel_args, volt, track, flags, undo)


def undo_block(limiter: LimiterStage, tracker: PIStage, undo: np.ndarray) -> None:
    """Put the limiter and the tracker back in their state from before the last block."""
    limiter.reset(float(undo[0]))
    tracker.reset(undo[1:])
