"""Physics of the simulated unimorph piezocantilever (the truth the compensation never sees).

Signal chain, one sample period ``dt = 1 / sample_rate_hz`` at a time::

    U (V) -> amplifier (gain, rails, slew, first-order lag, enable)  -> v (V)
          -> rate-independent hysteresis q(v), one of two laws (below)    -> q (um)
          -> mild asymmetric static curve s = q + a q^2 + b q^3            -> s (um)
          -> optional creep (slow first-order Kelvin-Voigt elements driven by s)  -> p (um)
          -> second-order dynamics D(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)       -> y (um)
          -> laser sensor (Gaussian noise, 10 nm quantisation, range -> NaN)      -> measured (um)

Hysteresis laws (``hysteresis.law``):

``"operators"``  a dense set of play (backlash) operators, ``q = d ((1 - alpha) v +
                 alpha sum_j w_j F_{r_j}[v])``, with thresholds ``r_j = r_max ((j - 1/2) / N)^p``
                 (cell centres of a power-law grid) and weights ``w_j`` the mass of the density
                 ``exp(-r / lambda)`` over each cell, normalised to 1. It obeys Masing's rules
                 (the virgin curve and every minor loop are the scaled major loop), as measured
                 piezo loops nearly do.
``"bouc_wen"``   the rate-independent Bouc-Wen law ``q = d v - h``,
                 ``dh = alpha d dv - beta |dv| h - gamma dv |h|``; it does not obey Masing's
                 rules (its virgin curve and small loops are not the scaled major loop).

Neither is the identified model's class (15 operators on a uniform grid, no output
asymmetry, no creep): identifying a PI model on the simulated sensor leaves a
realistic small residual.

Timing: ``U[k]`` is held over ``[t_k, t_{k+1})`` (ZOH), and sample ``k`` of the
outputs is the value *at* ``t_k`` (sampled before ``U[k]`` acts), so the plant,
like ``scipy.signal.lsim``, responds to ``U[k]`` from sample ``k + 1`` on.

Exactness: the amplifier lag is discretised exactly; inside one period its
output is monotone, so the rate-independent hysteresis evaluated at the period's
end points is exact (the Bouc-Wen law is integrated in closed form over the
voltage increment; a play operator is exact at the end points of any monotone
input). Between samples the hysteresis output is assumed to follow
the amplifier's exponential shape ("exponential hold"), and the lag + D(s)
cascade is discretised exactly with it (``scipy.linalg.expm``, once): with a
linear hysteresis and no slew limiting the whole chain is the exact sampled
continuous-time response.

The parameters and their loader are in :mod:`drivers._cantilever_params`, the numba kernel in
:mod:`drivers._cantilever_kernel`; every name is importable from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from drivers._cantilever_kernel import _H, _LAW_CODE, _P, _S, _STATE_SIZE, _V, _X1, _X2
from drivers._cantilever_kernel import _PACKED_FIXED, _plant_kernel_py, _plant_packed_kernel_py  # noqa: F401 (tests)
from drivers._cantilever_kernel import plant_kernel, plant_packed_kernel
from drivers._cantilever_params import (
    LAWS,
    MAX_SAMPLE_RATE_HZ,
    MIN_SAMPLE_RATE_HZ,
    AmplifierParams,
    BoucWenParams,
    CantileverParams,
    CreepParams,
    DynamicsParams,
    HysteresisParams,
    OperatorParams,
    SensorParams,
    load_cantilever_config,
)
from piezo_hil.errors import ConfigError

__all__ = [
    "AmplifierParams",
    "BoucWenParams",
    "OperatorParams",
    "HysteresisParams",
    "LAWS",
    "DynamicsParams",
    "CreepParams",
    "SensorParams",
    "CantileverParams",
    "CantileverPlant",
    "PlantTrace",
    "load_cantilever_config",
    "plant_kernel",
    "MIN_SAMPLE_RATE_HZ",
    "MAX_SAMPLE_RATE_HZ",
]


# --------------------------------------------------------------------------- stage object


@dataclass(frozen=True)
class PlantTrace:
    """Every signal of one :meth:`CantileverPlant.trace` run, at the sample instants.

    Attributes
    ----------
    measured_um : ndarray
        What the laser sensor reports (noise, quantisation, NaN out of range).
    true_um : ndarray
        The noiseless deflection.
    voltage_v : ndarray
        The amplifier's output voltage.
    """

    measured_um: np.ndarray
    true_um: np.ndarray
    voltage_v: np.ndarray


def _discretize(params: CantileverParams, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Exact discretisation of the lag + D(s) cascade with the exponential hold.

    With ``z = [p_lag, y, y']`` and ``p_lag' = (p_t - p_lag) / tau`` under a held target
    ``p_t``, ZOH gives ``z[k+1] = Phi z[k] + Gamma p_t``. The target that makes the
    lag land on the computed ``p[k+1]`` is ``p[k] + (p[k+1] - p[k]) / lag``, so
    ``x[k+1] = A x[k] + g0 p[k] + g1 p[k+1]``.
    """
    tau = params.amplifier.time_constant_s
    wn = params.dynamics.omega_n_rad_s
    zeta = params.dynamics.zeta
    m = np.zeros((4, 4))
    m[0, 0] = -1.0 / tau
    m[0, 3] = 1.0 / tau
    m[1, 2] = 1.0
    m[2, 0] = wn * wn
    m[2, 1] = -wn * wn
    m[2, 2] = -2.0 * zeta * wn
    e = expm(m * dt)
    phi, gamma = e[:3, :3], e[:3, 3]
    lag = -math.expm1(-dt / tau)
    a = np.ascontiguousarray(phi[1:, 1:])
    g1 = gamma[1:] / lag
    g0 = phi[1:, 0] + gamma[1:] - g1
    return a, np.ascontiguousarray(g0), np.ascontiguousarray(g1), lag


_NOISE_POOL = 4096  # sensor-noise samples drawn per generator call


class CantileverPlant:
    """The simulated cantilever as a stage: state arrays plus one kernel call per block.

    Parameters
    ----------
    params : CantileverParams
        Truth parameters.
    sample_rate_hz : float
        Sample rate (Hz), in ``[1 kHz, 1 MHz]``.
    seed : int, optional
        Seed of the sensor-noise generator (``numpy.random.default_rng``).
    capacity : int, optional
        Preallocated block length (samples); longer blocks grow the buffers once.

    Examples
    --------
    >>> plant = CantileverPlant(CantileverParams(), 20_000.0, seed=1)
    >>> y = plant.simulate(np.full(2000, 10.0), noiseless=True)   # 0.1 s of a 10 V step
    >>> bool(abs(y[-1] - y[-200]) < 0.05)
    True
    """

    def __init__(self, params: CantileverParams, sample_rate_hz: float, seed: int = 0,
                 capacity: int = 4096) -> None:
        if not isinstance(params, CantileverParams):
            raise ConfigError(f"params: expected CantileverParams, got {type(params).__name__}")
        fs = float(sample_rate_hz)
        if not MIN_SAMPLE_RATE_HZ <= fs <= MAX_SAMPLE_RATE_HZ:
            raise ConfigError(
                f"sample_rate_hz: {sample_rate_hz!r} is outside [{MIN_SAMPLE_RATE_HZ:g}, {MAX_SAMPLE_RATE_HZ:g}] Hz"
            )
        if int(capacity) < 1:
            raise ConfigError(f"capacity: {capacity!r} must be >= 1 sample")
        self._params = params
        self._fs = fs
        self._seed = int(seed)
        dt = 1.0 / fs
        amp, hy, cr, se = params.amplifier, params.hysteresis, params.creep, params.sensor
        self._a, self._g0, self._g1, lag = _discretize(params, dt)
        self._amp = np.array([amp.gain_v_per_v, 1.0 if amp.enabled else 0.0, amp.v_min_v, amp.v_max_v,
                              amp.slew_v_per_s * dt, lag])
        law = hy.active
        if hy.law == "operators":
            r, w = law.thresholds_and_weights()
            consts = ((1.0 - law.alpha) * law.d_um_per_v, 0.0, 0.0)
            self._op_r = np.ascontiguousarray(r)
            self._op_w = law.alpha * law.d_um_per_v * w
        else:
            consts = (law.alpha * law.d_um_per_v, law.beta_per_v, law.gamma_per_v)
            self._op_r = np.zeros(0)
            self._op_w = np.zeros(0)
        self._hyst = np.array([_LAW_CODE[hy.law], law.d_um_per_v, *consts,
                               hy.quadratic_per_um, hy.cubic_per_um2])
        self._op_state = np.zeros(self._op_r.shape[0])
        m = len(cr.fractions) if cr.enabled else 0
        self._creep_frac = np.array(cr.fractions[:m], dtype=float)
        self._creep_rate = -np.expm1(-dt / np.array(cr.time_constants_s[:m], dtype=float))
        self._sensor = np.array([se.resolution_um, se.noise_sigma_um, se.range_min_um, se.range_max_um])
        self._state = np.zeros(_STATE_SIZE)
        self._creep_state = np.zeros(m)
        self._pack()
        self._noisy = bool(self._sensor[1] > 0.0)
        self._pool = np.empty(_NOISE_POOL)
        self._pool_pos = _NOISE_POOL
        self._alloc(int(capacity))
        self.reset()

    def _pack(self) -> None:
        """Put the kernel's arrays into two (``plant_packed_kernel``); the attributes become views."""
        params = (self._amp, self._hyst, self._sensor, self._a.ravel(), self._g0, self._g1, self._op_r, self._op_w,
                  self._creep_frac, self._creep_rate)
        states = (self._state, self._op_state, self._creep_state)
        self._packed_params = np.concatenate(params)
        self._packed_states = np.concatenate(states)
        views = []
        for packed, parts in ((self._packed_params, params), (self._packed_states, states)):
            o = 0
            for a in parts:
                views.append(packed[o:o + a.size])
                o += a.size
        (self._amp, self._hyst, self._sensor, a, self._g0, self._g1, self._op_r, self._op_w, self._creep_frac,
         self._creep_rate, self._state, self._op_state, self._creep_state) = views
        self._a = a.reshape(2, 2)
        self._n_op, self._m_creep = int(self._op_r.shape[0]), int(self._creep_state.shape[0])

    def _draw_noise(self, buf: np.ndarray) -> np.ndarray:
        """The next ``len(buf)`` standard normals of the generator's stream (``buf`` or a view of the pool).

        Drawn 4096 at a time: one generator call per small block cost as much as the plant
        kernel itself, and released the GIL each time. The stream is the same as drawing
        block by block.
        """
        n = buf.shape[0]
        pool, pos = self._pool, self._pool_pos
        size = pool.shape[0]
        if pos + n <= size:
            self._pool_pos = pos + n
            return pool[pos:pos + n]
        rest = size - pos
        buf[:rest] = pool[pos:]
        if n - rest >= size:
            self._rng.standard_normal(out=buf[rest:])
            self._pool_pos = size
        else:
            self._rng.standard_normal(out=pool)
            buf[rest:] = pool[:n - rest]
            self._pool_pos = n - rest
        return buf

    def _alloc(self, n: int) -> None:
        self._noise = np.zeros(n)
        self._true_buf = np.empty(n)
        self._volt_buf = np.empty(n)

    @property
    def params(self) -> CantileverParams:
        """Truth parameters."""
        return self._params

    @property
    def sample_rate_hz(self) -> float:
        """Sample rate (Hz)."""
        return self._fs

    @property
    def state(self) -> dict[str, float]:
        """A copy of the state at the next sample: ``voltage_v, hysteretic_um, static_um, input_um,
        deflection_um, velocity_um_s, creep_um``.

        ``hysteretic_um`` is ``d v - q``: the Bouc-Wen state ``h``, or what the operators
        hold back from the linear response; ``operators_v`` (a tuple) are the play outputs.
        """
        st = self._state
        return {"voltage_v": st[_V], "hysteretic_um": st[_H], "static_um": st[_S], "input_um": st[_P],
                "deflection_um": st[_X1], "velocity_um_s": st[_X2],
                "creep_um": float(self._creep_state.sum()), "operators_v": tuple(self._op_state.tolist())}

    @property
    def limited_samples(self) -> int:
        """Samples since reset whose command the amplifier limited (rails or slew)."""
        return self._n_limited

    @property
    def out_of_range_samples(self) -> int:
        """Samples since reset the sensor reported as out of range (NaN)."""
        return self._n_out

    def reset(self, seed: int | None = None) -> None:
        """Back to rest (0 V, virgin hysteresis, no creep) and re-seed the noise generator.

        Parameters
        ----------
        seed : int, optional
            New noise seed; default the one given at construction.
        """
        if seed is not None:
            self._seed = int(seed)
        self._state[:] = 0.0
        self._op_state[:] = 0.0
        self._creep_state[:] = 0.0
        self._rng = np.random.default_rng(self._seed)
        self._pool_pos = self._pool.shape[0]  # drawn from the new generator from now on
        self._n_limited = 0
        self._n_out = 0

    def step_block(self, u: np.ndarray, out: np.ndarray, true_out: np.ndarray | None = None,
                   voltage_out: np.ndarray | None = None) -> None:
        """Advance over one block of commanded voltages.

        Parameters
        ----------
        u : ndarray (n,)
            Commanded voltage U (V), float64 and finite (a NaN poisons the state until
            :meth:`reset`).
        out : ndarray (n,)
            Receives the measured deflection (um) at the block's sample instants.
        true_out, voltage_out : ndarray (n,), optional
            Receive the noiseless deflection (um) and the amplifier output (V).
        """
        n = u.shape[0]
        if out.shape[0] != n:
            raise ValueError(f"out: length {out.shape[0]} must equal len(u) = {n}")
        if n > self._noise.shape[0]:
            self._alloc(n)
        if self._noisy:
            pos = self._pool_pos
            if pos + n <= _NOISE_POOL:  # the usual case of _draw_noise, without the call
                noise = self._pool[pos:pos + n]
                self._pool_pos = pos + n
            else:
                noise = self._draw_noise(self._noise[:n])
        else:
            noise = self._noise[:n]
        t_out = self._true_buf[:n] if true_out is None else true_out
        v_out = self._volt_buf[:n] if voltage_out is None else voltage_out
        if t_out.shape[0] != n or v_out.shape[0] != n:
            raise ValueError(f"true_out/voltage_out: lengths must equal len(u) = {n}")
        n_lim, n_out = plant_packed_kernel(u, noise, self._packed_states, self._packed_params, self._n_op,
                                           self._m_creep, out, t_out, v_out)
        self._n_limited += n_lim
        self._n_out += n_out

    def step_block_python(self, u: np.ndarray, out: np.ndarray, true_out: np.ndarray | None = None,
                          voltage_out: np.ndarray | None = None) -> None:
        """:meth:`step_block` run by the pure-Python kernel: the same arithmetic, about 300 times slower.

        The baseline of ``piezo-hil bench``. The state and the noise stream are this
        plant's, so it continues where :meth:`step_block` left off and vice versa; the
        results equal the numba kernel's to rounding (``fastmath`` reassociation).

        Parameters
        ----------
        u, out, true_out, voltage_out : ndarray (n,)
            As for :meth:`step_block`.
        """
        n = u.shape[0]
        if out.shape[0] != n:
            raise ValueError(f"out: length {out.shape[0]} must equal len(u) = {n}")
        noise = self._draw_noise(np.empty(n)) if self._noisy else np.zeros(n)
        t_out = np.empty(n) if true_out is None else true_out
        v_out = np.empty(n) if voltage_out is None else voltage_out
        if t_out.shape[0] != n or v_out.shape[0] != n:
            raise ValueError(f"true_out/voltage_out: lengths must equal len(u) = {n}")
        n_lim, n_out = _plant_kernel_py(u, noise, self._state, self._op_state, self._creep_state, self._amp,
                                        self._hyst, self._op_r, self._op_w, self._creep_frac, self._creep_rate,
                                        self._a, self._g0, self._g1, self._sensor, out, t_out, v_out)
        self._n_limited += n_lim
        self._n_out += n_out

    def trace(self, u: np.ndarray) -> PlantTrace:
        """Run a whole command array from the current state, returning every signal."""
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.ndim != 1:
            raise ValueError(f"u: expected a 1-D array, got shape {u.shape}")
        tr = PlantTrace(np.empty_like(u), np.empty_like(u), np.empty_like(u))
        step = self._noise.shape[0]
        for i in range(0, u.shape[0], step):
            j = min(i + step, u.shape[0])
            self.step_block(u[i:j], tr.measured_um[i:j], tr.true_um[i:j], tr.voltage_v[i:j])
        return tr

    def simulate(self, u: np.ndarray, *, noiseless: bool = False) -> np.ndarray:
        """Deflection (um) for a whole command array ``u`` (V), continuing from the current state.

        Parameters
        ----------
        u : array_like (n,)
            Commanded voltage per sample (V).
        noiseless : bool
            Return the true deflection instead of the sensor's measurement.
        """
        tr = self.trace(u)
        return tr.true_um if noiseless else tr.measured_um
