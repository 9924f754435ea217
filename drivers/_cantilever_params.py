"""The simulated cantilever's truth parameters (pydantic, frozen) and their TOML loader.

The physics they parametrise is described in :mod:`drivers._cantilever`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezo_hil.errors import ConfigError, validation_message
from piezo_hil.paths import read_toml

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
    "load_cantilever_config",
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
    data = read_toml(path, str(path), " the cantilever config")
    seed = data.pop("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{path.name}.seed: must be an integer >= 0 (got {seed!r})")
    return CantileverParams.from_mapping(data, path.name), seed
