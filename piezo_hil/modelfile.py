"""Identified compensation models as data files (JSON), validated at load.

A model file holds what the identification produced: the PI hysteresis model
(thresholds, weights), the second-order dynamics (omega_n, zeta, gain), the
input range the PI model was identified over (commands are limited to it), the
matching deflection range, and provenance (tool, date, data, fit residuals).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import ConfigError, ModelError

__all__ = ["CompensationModel", "load_model", "save_model", "model_to_dict", "model_from_dict"]

FORMAT = "piezo-hil/compensation-model"
VERSION = 1


@dataclass(frozen=True)
class CompensationModel:
    """Everything the loop needs to compensate one actuator.

    Attributes
    ----------
    pi : PIModel
        Direct hysteresis model, voltage (V) -> static deflection (um).
    dynamics : SecondOrder
        Unit-gain (or identified-gain) second-order part, eq. 1.
    input_range_v : tuple of float
        Voltage range the PI model was identified over.
    output_range_um : tuple of float
        Deflection range reachable inside ``input_range_v``; references are limited to it.
    gain_um_per_v : float
        Secant gain of the major loop, used when hysteresis compensation is off.
    provenance : dict
        Free-form record of how the model was made.
    """

    pi: Any
    dynamics: Any
    input_range_v: tuple[float, float]
    output_range_um: tuple[float, float]
    gain_um_per_v: float
    provenance: dict = field(default_factory=dict)


class _PIFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    thresholds: list[float] = Field(min_length=1)
    weights: list[float] = Field(min_length=1)


class _DynamicsFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    omega_n_rad_s: float = Field(gt=0)
    zeta: float = Field(ge=0, lt=1)
    gain: float = 1.0


class _ModelFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    format: str
    version: int
    pi: _PIFile
    dynamics: _DynamicsFile
    input_range_v: tuple[float, float]
    output_range_um: tuple[float, float]
    gain_um_per_v: float = Field(gt=0)
    provenance: dict = Field(default_factory=dict)

    @field_validator("format")
    @classmethod
    def _format(cls, v: str) -> str:
        if v != FORMAT:
            raise ValueError(f"must be {FORMAT!r}, got {v!r}")
        return v

    @field_validator("version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != VERSION:
            raise ValueError(f"unsupported version {v}; this piezo-hil reads version {VERSION}")
        return v

    @field_validator("input_range_v", "output_range_um")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (np.isfinite(v[0]) and np.isfinite(v[1]) and v[0] < v[1]):
            raise ValueError(f"must be a finite (low, high) pair with low < high, got {list(v)}")
        return v


def _pydantic_message(err: ValidationError, source: str) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(root)"
        parts.append(f"{loc}: {e['msg']} (got {e.get('input')!r})")
    return f"{source}: " + "; ".join(parts)


def model_to_dict(model: CompensationModel) -> dict:
    """JSON-ready dict of a model (the file format)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "pi": {
            "thresholds": [float(x) for x in model.pi.thresholds],
            "weights": [float(x) for x in model.pi.weights],
        },
        "dynamics": {
            "omega_n_rad_s": float(model.dynamics.omega_n),
            "zeta": float(model.dynamics.zeta),
            "gain": float(model.dynamics.gain),
        },
        "input_range_v": [float(x) for x in model.input_range_v],
        "output_range_um": [float(x) for x in model.output_range_um],
        "gain_um_per_v": float(model.gain_um_per_v),
        "provenance": dict(model.provenance),
    }


def model_from_dict(data: Any, source: str = "model") -> CompensationModel:
    """Validate a decoded model file and build the model objects.

    Raises
    ------
    ConfigError
        Naming the field, the value and the bound, for a malformed file or a PI
        model with no inverse.
    """
    from .dynamics import SecondOrder
    from .hysteresis import PIModel

    try:
        f = _ModelFile.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_pydantic_message(err, source)) from None
    try:
        pi = PIModel(np.asarray(f.pi.thresholds), np.asarray(f.pi.weights))
        pi.inverse()  # a model the loop cannot invert is refused at load, not in the loop
        dyn = SecondOrder(f.dynamics.omega_n_rad_s, f.dynamics.zeta, f.dynamics.gain)
    except ModelError as err:
        raise ConfigError(f"{source}: {err}") from None
    return CompensationModel(
        pi=pi,
        dynamics=dyn,
        input_range_v=tuple(f.input_range_v),
        output_range_um=tuple(f.output_range_um),
        gain_um_per_v=f.gain_um_per_v,
        provenance=f.provenance,
    )


def load_model(path: str | Path) -> CompensationModel:
    """Read and validate a model file.

    Raises
    ------
    ConfigError
        If the file is missing, not JSON, or fails validation.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise ConfigError(f"model file {path}: cannot read ({err.strerror or err})") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"model file {path}: not valid JSON ({err})") from None
    return model_from_dict(data, source=f"model file {path}")


def save_model(model: CompensationModel, path: str | Path) -> Path:
    """Write ``model`` as JSON to ``path`` (atomically: temp file then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(model_to_dict(model), indent=2) + "\n")
    tmp.replace(path)
    return path
