"""The simulated cantilever's per-sample numba kernel, plain and on packed arrays.

The signal chain and its exact discretisation are described in :mod:`drivers._cantilever`;
:class:`drivers._cantilever.CantileverPlant` owns the state and the parameter vectors.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["plant_kernel", "plant_packed_kernel"]


# state vector layout (all at t_k): amplifier output v (V), hysteretic part h = d v - q (um; the
# Bouc-Wen state, or derived from the operators), static output s (um), dynamics input
# p = s + creep (um), deflection x1 (um), velocity x2 (um/s)
_V, _H, _S, _P, _X1, _X2 = range(6)
_STATE_SIZE = 6
# hyst parameter vector: law code, d, then the law's constants, then the polynomial
_LAW_CODE = {"bouc_wen": 0.0, "operators": 1.0}


def _plant_kernel_py(u, noise, state, op_state, creep_state, amp, hyst, op_r, op_w, creep_frac, creep_rate,
                     dyn_a, dyn_g0, dyn_g1, sensor, out, true_out, volt_out):
    """Advance the plant over ``u`` (one value per sample period), writing three outputs.

    Parameters
    ----------
    u : ndarray (n,)
        Commanded voltage U (V), held over each period.
    noise : ndarray (>= n,)
        Standard normal draws for the sensor noise.
    state : ndarray (6,)
        ``v, h, s, p, x1, x2`` at the first sample (updated in place).
    op_state : ndarray (N,)
        Play-operator outputs (V), updated in place (law ``operators``; unused otherwise).
    creep_state : ndarray (m,)
        Creep element outputs (um), updated in place; ``m = 0`` disables creep.
    amp : ndarray (6,)
        ``gain, enabled (1/0), v_min, v_max, max |dv| per sample, lag = 1 - exp(-dt/tau)``.
    hyst : ndarray (7,)
        ``law (0 Bouc-Wen, 1 operators), d, c1, c2, c3, quadratic, cubic`` with
        ``c1, c2, c3 = alpha d, beta, gamma`` (Bouc-Wen) or ``(1 - alpha) d, 0, 0`` (operators).
    op_r, op_w : ndarray (N,)
        Operator thresholds (V) and weights ``alpha d w_j`` (um/V).
    creep_frac, creep_rate : ndarray (m,)
        Final fraction of each element and its per-sample rate ``1 - exp(-dt/tau_j)``.
    dyn_a : ndarray (2, 2); dyn_g0, dyn_g1 : ndarray (2,)
        ``x[k+1] = A x[k] + g0 p[k] + g1 p[k+1]`` (exact with the exponential hold).
    sensor : ndarray (4,)
        ``resolution (0 = none), sigma, range_min, range_max`` (um).
    out, true_out, volt_out : ndarray (n,)
        Measured deflection (um, NaN out of range), noiseless deflection (um) and
        amplifier output (V), each at the sample instants ``t_k``.

    Returns
    -------
    (int, int)
        Samples whose command was limited (rail or slew), samples out of sensor range.
    """
    gain = amp[0]
    enabled = amp[1] != 0.0
    v_min = amp[2]
    v_max = amp[3]
    dv_max = amp[4]
    lag = amp[5]
    operators = hyst[0] != 0.0
    d = hyst[1]
    a = hyst[2]  # Bouc-Wen: alpha d; operators: the linear part (1 - alpha) d
    c_neg = hyst[3] - hyst[4]  # Bouc-Wen rate while the state opposes the motion
    c_pos = hyst[3] + hyst[4]  # and while it agrees with it
    k2 = hyst[5]
    k3 = hyst[6]
    n_op = op_state.shape[0]
    res = sensor[0]
    inv_res = 1.0 / res if res > 0.0 else 0.0
    sigma = sensor[1]
    r_min = sensor[2]
    r_max = sensor[3]
    a00 = dyn_a[0, 0]
    a01 = dyn_a[0, 1]
    a10 = dyn_a[1, 0]
    a11 = dyn_a[1, 1]
    m_creep = creep_state.shape[0]

    v = state[0]
    h = state[1]
    s = state[2]
    p = state[3]
    x1 = state[4]
    x2 = state[5]
    n_limited = 0
    n_out = 0
    for k in range(u.shape[0]):
        # --- sensor, at t_k
        true_out[k] = x1
        volt_out[k] = v
        m = x1 + sigma * noise[k]
        if res > 0.0:
            m = res * math.floor(m * inv_res + 0.5)
        if m >= r_min and m <= r_max:
            out[k] = m
        else:
            out[k] = math.nan
            n_out += 1

        # --- amplifier: rails on the target, slew on the increment, exact first-order lag
        target = gain * u[k] if enabled else 0.0
        limited = False
        if target > v_max:
            target = v_max
            limited = True
        elif target < v_min:
            target = v_min
            limited = True
        dv = lag * (target - v)
        if dv > dv_max:
            dv = dv_max
            limited = True
        elif dv < -dv_max:
            dv = -dv_max
            limited = True
        if limited:
            n_limited += 1
        v_new = v + dv
        if -1e-300 < v_new < 1e-300:
            # the lag towards 0 V ends in a subnormal it cannot leave (lag * v rounds back),
            # and subnormal arithmetic made every later sample at rest 5 times slower
            v_new = 0.0

        if operators:
            # --- play operators at the end of the (monotone) increment: exact. The loop has no
            # dependence between operators, and the kernel is compiled with reassociation
            # allowed, so the weighted sum vectorises.
            acc = 0.0
            for j in range(n_op):
                zj = min(max(op_state[j], v_new - op_r[j]), v_new + op_r[j])
                op_state[j] = zj
                acc += op_w[j] * zj
            q = a * v_new + acc
            h = d * v_new - q
        else:
            # --- Bouc-Wen, closed form over the monotone increment dv. With w = sign(dv) h and
            # xi = |dv|: dw/dxi = a - c w, c = c_neg while w < 0, c_pos once w >= 0.
            if dv != 0.0:
                sgn = 1.0 if dv > 0.0 else -1.0
                xi = abs(dv)
                w = sgn * h
                if w < 0.0:
                    if a > 0.0:
                        xi0 = math.log1p(-c_neg * w / a) / c_neg  # distance to w = 0
                    else:
                        xi0 = math.inf
                    if xi <= xi0:
                        w = w + (a / c_neg - w) * (-math.expm1(-c_neg * xi))
                        xi = 0.0
                    else:
                        xi -= xi0
                        w = 0.0
                if xi > 0.0:
                    w = w + (a / c_pos - w) * (-math.expm1(-c_pos * xi))
                h = sgn * w
            q = d * v_new - h
        s_new = q * (1.0 + q * (k2 + q * k3))

        # --- creep (ZOH on s), then the dynamics' input at t_{k+1}
        p_new = s_new
        for j in range(m_creep):
            c = creep_state[j]
            c += creep_rate[j] * (creep_frac[j] * s - c)
            creep_state[j] = c
            p_new += c

        # --- dynamics: lag + D(s) cascade, exact for an exponential p between samples
        nx1 = a00 * x1 + a01 * x2 + dyn_g0[0] * p + dyn_g1[0] * p_new
        nx2 = a10 * x1 + a11 * x2 + dyn_g0[1] * p + dyn_g1[1] * p_new
        x1 = nx1
        x2 = nx2
        v = v_new
        s = s_new
        p = p_new

    state[0] = v
    state[1] = h
    state[2] = s
    state[3] = p
    state[4] = x1
    state[5] = x2
    return n_limited, n_out


# Reassociation only (no finite-math assumption, so the sensor's NaN logic is untouched): it lets
# the operator sum vectorise (with 32 operators the kernel takes 17 instead of 32 ns/sample);
# results differ from the Python kernel by rounding only.
plant_kernel = njit(cache=True, fastmath={"reassoc"})(_plant_kernel_py)

# packed layout: the parameters amp (6), hyst (7), sensor (4), dyn_a (4, row-major), dyn_g0 (2),
# dyn_g1 (2), op_r (N), op_w (N), creep_frac (m), creep_rate (m); the states state (6),
# op_state (N), creep_state (m)
_PACKED_FIXED = 25


def _plant_packed_kernel_py(u, noise, states, params, n_op, m_creep, out, true_out, volt_out):
    """:func:`plant_kernel` on its arrays packed into two, ``states`` and ``params``.

    Each array argument of a numba call costs about 65 ns to pass: the 18 of
    :func:`plant_kernel` cost more than a 20-sample block's arithmetic. The views taken
    here cost nothing. ``n_op`` operators, ``m_creep`` creep elements; layout in
    :class:`CantileverPlant` (``_pack``).
    """
    o = _PACKED_FIXED
    return plant_kernel(u, noise, states[0:6], states[6:6 + n_op], states[6 + n_op:6 + n_op + m_creep],
                        params[0:6], params[6:13], params[o:o + n_op], params[o + n_op:o + 2 * n_op],
                        params[o + 2 * n_op:o + 2 * n_op + m_creep],
                        params[o + 2 * n_op + m_creep:o + 2 * n_op + 2 * m_creep],
                        params[17:21].reshape((2, 2)), params[21:23], params[23:25], params[13:17],
                        out, true_out, volt_out)


plant_packed_kernel = njit(cache=True)(_plant_packed_kernel_py)
