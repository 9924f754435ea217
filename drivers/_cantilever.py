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
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.linalg import expm

from piezo_hil.errors import ConfigError, validation_message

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

MIN_SAMPLE_RATE_HZ = 1_000.0
MAX_SAMPLE_RATE_HZ = 1_000_000.0

_FROZEN = ConfigDict(extra="forbid", frozen=True)


class AmplifierParams(BaseModel):
    """Voltage amplifier between the loop's command ``U`` and the piezo layer."""

    model_config = _FROZEN
    gain_v_per_v: float = Field(1.0, ge=0.5, le=2.0, description="V/V; 1.0 nominal, otherwise a miscalibration")
    v_min_v: float = Field(-50.0, ge=-500.0, le=0.0, description="lower output rail (V)")
    v_max_v: float = Field(50.0, ge=0.0, le=500.0, description="upper output rail (V)")
    slew_v_per_s: float = Field(5.0e5, gt=0.0, le=1.0e9, description="output slew-rate limit (V/s)")
    time_constant_s: float = Field(4.3e-4, gt=0.0, le=0.1, description="first-order bandwidth lag (s)")
    enabled: bool = Field(True, description="disabled: the output is driven to 0 V")

    @model_validator(mode="after")
    def _rails(self) -> "AmplifierParams":
        if not self.v_min_v < self.v_max_v:
            raise ValueError(f"v_min_v={self.v_min_v} must be below v_max_v={self.v_max_v}")
        return self


class BoucWenParams(BaseModel):
    """Rate-independent Bouc-Wen law ``q = d v - h``, ``dh = alpha d dv - beta |dv| h - gamma dv |h|``.

    Integrated in closed form on voltage increments, so rate-independent.
    """

    model_config = _FROZEN
    d_um_per_v: float = Field(0.5, gt=0.0, le=10.0, description="linear piezo coefficient (um/V)")
    alpha: float = Field(0.3, ge=0.0, lt=1.0, description="hysteretic fraction of d (0 = no hysteresis)")
    beta_per_v: float = Field(0.03, gt=0.0, le=10.0, description="loop-shape rate (1/V)")
    gamma_per_v: float = Field(0.0, ge=-10.0, le=10.0, description="asymmetry rate (1/V), |gamma| < beta")

    @model_validator(mode="after")
    def _gamma(self) -> "BoucWenParams":
        if not abs(self.gamma_per_v) < self.beta_per_v:
            raise ValueError(
                f"gamma_per_v={self.gamma_per_v} must satisfy |gamma_per_v| < beta_per_v={self.beta_per_v} "
                "(otherwise the Bouc-Wen state is unbounded)"
            )
        return self

    def q_bound_um(self, v_abs_max: float) -> float:
        """Largest ``|q|`` (um) reachable with ``|v| <= v_abs_max`` (the state's bound included)."""
        return self.d_um_per_v * (v_abs_max + self.alpha / (self.beta_per_v - abs(self.gamma_per_v)))


class OperatorParams(BaseModel):
    """A dense play-operator set with a non-uniform threshold grid and a smooth weight density.

    ``q = d ((1 - alpha) v + alpha sum_j w_j F_{r_j}[v])``, ``j = 1..N``. The thresholds
    are the centres ``r_j = r_max ((j - 1/2) / N)^p`` of the cells with edges
    ``r_max (j / N)^p``; ``w_j`` is the mass of the density ``exp(-r / lambda)`` over
    cell ``j``, normalised so that ``sum w_j = 1`` (so ``d`` is the slope once every
    operator moves and ``d (1 - alpha)`` the slope just after a reversal).
    """

    model_config = _FROZEN
    d_um_per_v: float = Field(0.5, gt=0.0, le=10.0, description="slope once every operator moves (um/V)")
    alpha: float = Field(0.3, ge=0.0, lt=1.0, description="hysteretic fraction of d (0 = no hysteresis)")
    n_operators: int = Field(32, ge=1, le=128, description="number of play operators N")
    threshold_max_v: float = Field(50.0, gt=0.0, le=500.0, description="upper edge r_max of the threshold grid (V)")
    threshold_exponent: float = Field(1.5, ge=0.25, le=4.0, description="grid exponent p (> 1: dense at small r)")
    weight_decay_v: float = Field(20.0, gt=0.0, le=1.0e4, description="decay length lambda of the density (V)")

    def thresholds_and_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Thresholds ``r_j`` (V) and normalised weights ``w_j`` (sum 1), each of shape (N,)."""
        n, r_max, p, lam = self.n_operators, self.threshold_max_v, self.threshold_exponent, self.weight_decay_v
        edges = r_max * (np.arange(n + 1) / n) ** p
        r = r_max * ((np.arange(n) + 0.5) / n) ** p
        # mass of exp(-r / lambda) over [edges_j, edges_j+1], normalised: differences of expm1 stay
        # accurate for any lambda (a huge lambda is the uniform density over r)
        cdf = -np.expm1(-edges / lam)
        w = np.diff(cdf) / cdf[-1]
        return r, w

    def q_bound_um(self, v_abs_max: float) -> float:
        """Largest ``|q|`` (um) reachable with ``|v| <= v_abs_max`` (a play output stays in the input's range)."""
        return self.d_um_per_v * v_abs_max


LAWS = ("operators", "bouc_wen")


class HysteresisParams(BaseModel):
    """Rate-independent hysteresis (one of two laws) followed by a static polynomial.

    ``law`` selects ``operators`` (:class:`OperatorParams`) or ``bouc_wen``
    (:class:`BoucWenParams`); both sections are kept (and validated), only the selected
    one acts. Then ``s = q + quadratic_per_um q^2 + cubic_per_um2 q^3`` (the asymmetry
    of a unimorph under large fields of either sign).
    """

    model_config = _FROZEN
    law: Literal["operators", "bouc_wen"] = Field("operators", description="which hysteresis law acts")
    operators: OperatorParams = OperatorParams()
    bouc_wen: BoucWenParams = BoucWenParams()
    quadratic_per_um: float = Field(0.0, ge=-0.05, le=0.05, description="quadratic term of the static curve (1/um)")
    cubic_per_um2: float = Field(0.0, ge=-0.01, le=0.01, description="cubic term of the static curve (1/um^2)")

    @property
    def active(self) -> OperatorParams | BoucWenParams:
        """The selected law's parameters."""
        return self.operators if self.law == "operators" else self.bouc_wen


class DynamicsParams(BaseModel):
    """Second-order dynamics D(s), unit DC gain (eq. 1 of the paper)."""

    model_config = _FROZEN
    omega_n_rad_s: float = Field(3092.0, ge=10.0, le=1.0e5, description="natural frequency (rad/s)")
    zeta: float = Field(0.029, ge=0.0, le=2.0, description="damping ratio")


class CreepParams(BaseModel):
    """Creep: parallel first-order elements ``c_j' = (f_j s - c_j) / tau_j`` added to ``s``."""

    model_config = _FROZEN
    enabled: bool = True
    fractions: tuple[float, ...] = Field((0.001, 0.001), max_length=4,
                                         description="final creep of each element / static deflection")
    time_constants_s: tuple[float, ...] = Field((1.0, 20.0), max_length=4, description="time constants (s)")

    @model_validator(mode="after")
    def _elements(self) -> "CreepParams":
        if len(self.fractions) != len(self.time_constants_s):
            raise ValueError(
                f"fractions has {len(self.fractions)} elements but time_constants_s has "
                f"{len(self.time_constants_s)}; they must match"
            )
        for i, f in enumerate(self.fractions):
            if not 0.0 <= f <= 0.05:
                raise ValueError(f"fractions[{i}]={f} is outside [0, 0.05]")
        for i, tau in enumerate(self.time_constants_s):
            if not 1.0e-3 <= tau <= 1.0e4:
                raise ValueError(f"time_constants_s[{i}]={tau} is outside [0.001, 10000] s")
        return self


class SensorParams(BaseModel):
    """Laser displacement sensor."""

    model_config = _FROZEN
    resolution_um: float = Field(0.01, ge=0.0, le=10.0, description="quantisation step (um); 0 = none")
    noise_sigma_um: float = Field(0.005, ge=0.0, le=10.0, description="Gaussian noise standard deviation (um)")
    range_min_um: float = Field(-100.0, ge=-1.0e4, le=1.0e4, description="lowest measurable deflection (um)")
    range_max_um: float = Field(100.0, ge=-1.0e4, le=1.0e4, description="highest measurable deflection (um)")

    @model_validator(mode="after")
    def _range(self) -> "SensorParams":
        if not self.range_min_um < self.range_max_um:
            raise ValueError(f"range_min_um={self.range_min_um} must be below range_max_um={self.range_max_um}")
        return self


class CantileverParams(BaseModel):
    """All truth parameters of the simulated cantilever (see ``configs/sim_cantilever.toml``)."""

    model_config = _FROZEN
    amplifier: AmplifierParams = AmplifierParams()
    hysteresis: HysteresisParams = HysteresisParams()
    dynamics: DynamicsParams = DynamicsParams()
    creep: CreepParams = CreepParams()
    sensor: SensorParams = SensorParams()

    @model_validator(mode="after")
    def _monotone_static_curve(self) -> "CantileverParams":
        # The polynomial must keep the static curve increasing over every q the rails allow.
        hy, amp = self.hysteresis, self.amplifier
        q_max = hy.active.q_bound_um(max(-amp.v_min_v, amp.v_max_v))
        for q in np.linspace(-q_max, q_max, 201):
            slope = 1.0 + 2.0 * hy.quadratic_per_um * q + 3.0 * hy.cubic_per_um2 * q * q
            if slope <= 0.0:
                raise ValueError(
                    f"hysteresis.quadratic_per_um={hy.quadratic_per_um} and cubic_per_um2={hy.cubic_per_um2} "
                    f"make the static curve decrease at q={q:.3g} um (slope {slope:.3g}, bound > 0) "
                    f"inside the reachable range +-{q_max:.3g} um"
                )
        return self

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "cantilever") -> "CantileverParams":
        """Validate a nested mapping (as read from TOML), raising :class:`ConfigError`.

        Parameters
        ----------
        data : mapping
            Sections ``amplifier``, ``hysteresis``, ``dynamics``, ``creep``, ``sensor``.
        source : str
            Prefix of the field names in error messages (e.g. the file name).
        """
        try:
            return cls.model_validate(dict(data))
        except ValidationError as exc:
            raise ConfigError(validation_message(exc, source, model=cls)) from None


def load_cantilever_config(path: str | Path) -> tuple[CantileverParams, int]:
    """Read a cantilever TOML file: the physics sections and the top-level noise ``seed``.

    Raises
    ------
    ConfigError
        If the file is missing, is not TOML, or a value is out of bounds.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the cantilever config ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    seed = data.pop("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{path.name}.seed: must be an integer >= 0 (got {seed!r})")
    return CantileverParams.from_mapping(data, path.name), seed


# --------------------------------------------------------------------------- kernel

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
