"""The sensor check: invalid, stuck and out-of-envelope deflection samples, per block.

The state (``[consecutive invalid, consecutive identical, last valid value, total
invalid]``) is a 4-vector the caller owns and carries across blocks.
"""

from __future__ import annotations

from numba import njit

__all__ = ["sensor_kernel", "sensor_kernel_py"]


def sensor_kernel_py(x, lo, hi, limit, max_invalid, stuck_limit, state, invalid_flag, flags):
    """Check one block of sensor samples.

    ``state`` = ``[consecutive invalid, consecutive identical, last valid value, total
    invalid]``, carried across blocks. Invalid (nan or outside ``[lo, hi]``) samples get
    ``invalid_flag``. Returns 3 if a valid sample's magnitude exceeds ``limit`` (the rig's
    deflection envelope), else 1 if the invalid run exceeded ``max_invalid``, 2 if the
    identical run exceeded ``stuck_limit`` (when > 0), else 0.
    """
    bad = state[0]
    same = state[1]
    last = state[2]
    total = state[3]
    code = 0
    for i in range(x.shape[0]):
        v = x[i]
        if v >= lo and v <= hi:
            bad = 0.0
            if v == last:
                same += 1.0
            else:
                same = 0.0
            last = v
            if abs(v) > limit:
                code = 3
        else:
            bad += 1.0
            total += 1.0
            flags[i] |= invalid_flag
        if code == 3:
            pass
        elif bad > max_invalid:
            code = 1
        elif stuck_limit > 0 and same >= stuck_limit and code == 0:
            code = 2
    state[0] = bad
    state[1] = same
    state[2] = last
    state[3] = total
    return code


sensor_kernel = njit(cache=True)(sensor_kernel_py)
