"""The not-armed block: the linear ramp from the last voltage to 0 V, then 0 V.

Used by the control loop whenever it is not armed (disarmed, faulted, ramping down); the
limiter still follows, so the slew limit holds on this path too.
"""

from __future__ import annotations

from numba import njit

__all__ = ["idle_kernel", "idle_kernel_py"]


def idle_kernel_py(v0, j0, n_ramp, ref_value, shaped_value, base_flags, ramp_flag, ref, shaped, vcmd, flags):
    """The not-armed block: a linear ramp from ``v0`` to 0 V over ``n_ramp`` samples, then 0 V.

    Sample ``j`` of the ramp (``j = j0 + i``) commands ``v0 (1 - (j + 1) / n_ramp)``; the
    reference and shaped signals hold ``ref_value`` / ``shaped_value``.
    """
    for i in range(vcmd.shape[0]):
        j = j0 + i
        if j < 0:
            vcmd[i] = v0
            flags[i] = base_flags | ramp_flag
        elif j < n_ramp:
            vcmd[i] = v0 * (1.0 - (j + 1.0) / n_ramp)
            flags[i] = base_flags | ramp_flag
        else:
            vcmd[i] = 0.0
            flags[i] = base_flags
        ref[i] = ref_value
        shaped[i] = shaped_value


idle_kernel = njit(cache=True)(idle_kernel_py)
