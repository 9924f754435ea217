"""Identified compensation models as data files (JSON), validated at load.

A model file holds what the identification produced: the PI hysteresis model
(thresholds, weights), the second-order dynamics (omega_n, zeta, gain), the
input range the PI model was identified over (commands are limited to it), the
matching deflection range, and provenance (tool, date, data, fit residuals); optionally the
asymmetric PI's output polynomial (section ``asymmetric``) and the creep elements (``creep``).

One source of truth for the hysteresis operators: the file's ``pi`` section is the classical PI
the paper's chain inverts and, when ``asymmetric`` is present, also the operator part ``Gamma`` of
the asymmetric model ``y = P(Gamma[u])`` (the section holds only ``P``: ``poly`` and
``q_range``). In Python, ``CompensationModel.asymmetric.pi`` must equal ``CompensationModel.pi``
(checked on construction), so the tracker's operator state means the same for both chains.
Files without the new sections are version 1 (every file written before them loads unchanged,
as a classical PI without creep); a file with either is written as version 2, so an older
piezo-hil refuses it by its version rather than by an unknown key.

A file named by a remote client (``reload_model``) is read with ``quiet=True``: the errors
never quote the file's content (a readable JSON file that is not a model may hold anything)
and every failure to open or read it is the same "cannot read", so a client learns nothing
about files it could not load. Duplicate keys are refused (:mod:`piezo_hil.strictjson`).
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from piezo_hil.edges import strictjson
from piezo_hil.errors import ConfigError, ModelError, validation_message

__all__ = ["CompensationModel", "load_model", "save_model", "model_to_dict", "model_from_dict"]

FORMAT = "piezo-hil/compensation-model"
VERSION = 2
"""The version written for a model with an asymmetric or a creep section (else 1); both are read."""
VERSIONS = (1, 2)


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
    amplifier_lag_s : float or None
        Identified time constant (s) of the amplifier's first-order lag in front of D(s); None in
        files written before it was identified (key ``dynamics.amplifier_lag_s``, optional).
    asymmetric : AsymmetricPIModel or None
        The asymmetric PI ``y = P(Gamma[u])`` with ``Gamma`` equal to ``pi`` (None: classical PI).
    creep : CreepModel or None
        Creep elements after the hysteresis (None: no creep compensated).

    Raises
    ------
    ModelError
        If ``asymmetric`` is not an AsymmetricPIModel over ``pi`` or ``creep`` not a CreepModel.
    """

    pi: Any
    dynamics: Any
    input_range_v: tuple[float, float]
    output_range_um: tuple[float, float]
    gain_um_per_v: float
    provenance: dict = field(default_factory=dict)
    amplifier_lag_s: float | None = None
    asymmetric: Any = None
    creep: Any = None

    def __post_init__(self) -> None:
        from piezo_hil.numerics.creep import CreepModel
        from piezo_hil.numerics.gpi import AsymmetricPIModel

        if self.asymmetric is not None:
            if not isinstance(self.asymmetric, AsymmetricPIModel):
                raise ModelError(f"CompensationModel.asymmetric: expected an AsymmetricPIModel or None, got "
                                 f"{type(self.asymmetric).__name__}")
            if self.asymmetric.pi != self.pi:
                raise ModelError("CompensationModel.asymmetric.pi: must equal CompensationModel.pi (one set of "
                                 "operators for both chains; build it as AsymmetricPIModel(pi, poly, q_range))")
        if self.creep is not None and not isinstance(self.creep, CreepModel):
            raise ModelError(f"CompensationModel.creep: expected a CreepModel or None, got {type(self.creep).__name__}")


class _PIFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    thresholds: list[float] = Field(min_length=1)
    weights: list[float] = Field(min_length=1)


class _DynamicsFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    omega_n_rad_s: float = Field(gt=0)
    zeta: float = Field(ge=0, lt=1)
    gain: float = 1.0
    amplifier_lag_s: float | None = Field(None, ge=0, allow_inf_nan=False)


_Finite = Annotated[float, Field(allow_inf_nan=False)]


class _AsymmetricFile(BaseModel):
    """``P(q) = q + poly[0] q^2 + ...`` over ``q_range`` (the operators are the file's ``pi``)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    poly: list[_Finite] = Field(max_length=6)
    q_range: list[_Finite] = Field(min_length=2, max_length=2)

    @field_validator("q_range")
    @classmethod
    def _q_range(cls, v: list[float]) -> list[float]:
        if not v[0] < v[1]:
            raise ValueError(f"must be a (low, high) pair with low < high, got {list(v)}")
        return v


class _CreepFile(BaseModel):
    """Creep elements (bounds: :mod:`piezo_hil.numerics.creep`)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    fractions: list[Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]] = Field(min_length=1, max_length=8)
    time_constants_s: list[Annotated[float, Field(ge=1e-3, le=1e5, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=8)

    @model_validator(mode="after")
    def _elements(self) -> "_CreepFile":
        if len(self.time_constants_s) != len(self.fractions):
            raise ValueError(f"time_constants_s has {len(self.time_constants_s)} elements and fractions "
                             f"{len(self.fractions)}; they must match")
        total = float(np.sum(self.fractions))
        if not total < 1.0:
            raise ValueError(f"fractions sum to {total}, must be < 1")
        return self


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
    asymmetric: _AsymmetricFile | None = None
    creep: _CreepFile | None = None

    @field_validator("format")
    @classmethod
    def _format(cls, v: str) -> str:
        if v != FORMAT:
            raise ValueError(f"must be {FORMAT!r}")
        return v

    @field_validator("version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v not in VERSIONS:
            raise ValueError(f"unsupported version {v}; this piezo-hil reads versions {list(VERSIONS)}")
        return v

    @field_validator("input_range_v", "output_range_um")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (np.isfinite(v[0]) and np.isfinite(v[1]) and v[0] < v[1]):
            raise ValueError(f"must be a finite (low, high) pair with low < high, got {list(v)}")
        return v


_KNOWN_KEYS = frozenset().union(*(m.model_fields for m in (_ModelFile, _PIFile, _DynamicsFile, _AsymmetricFile,
                                                             _CreepFile)))


def _pydantic_message(err: ValidationError, source: str, quiet: bool = False) -> str:
    """One part per error; ``quiet``: no value and no unknown key is quoted (only the format's own names)."""
    def unknown_key(e: dict) -> str | None:
        if not (quiet and e["type"] == "extra_forbidden"):
            return None
        return f"{'.'.join(str(x) for x in e['loc'][:-1]) or '(root)'}: a field that is not part of the model format"

    return f"{source}: " + validation_message(err, root="(root)", quiet=quiet, raw_messages=True, whole_inputs=True,
                                              clause=unknown_key)


def model_to_dict(model: CompensationModel) -> dict:
    """JSON-ready dict of a model (the file format; version 1 unless it has asymmetry or creep)."""
    extra: dict[str, Any] = {}
    if model.asymmetric is not None:
        extra["asymmetric"] = {"poly": [float(a) for a in model.asymmetric.poly],
                               "q_range": [float(q) for q in model.asymmetric.q_range]}
    if model.creep is not None:
        extra["creep"] = {"fractions": [float(f) for f in model.creep.fractions],
                          "time_constants_s": [float(t) for t in model.creep.time_constants_s]}
    return {
        "format": FORMAT,
        "version": VERSION if extra else 1,
        "pi": {
            "thresholds": [float(x) for x in model.pi.thresholds],
            "weights": [float(x) for x in model.pi.weights],
        },
        "dynamics": {
            "omega_n_rad_s": float(model.dynamics.omega_n),
            "zeta": float(model.dynamics.zeta),
            "gain": float(model.dynamics.gain),
            **({} if model.amplifier_lag_s is None else {"amplifier_lag_s": float(model.amplifier_lag_s)}),
        },
        "input_range_v": [float(x) for x in model.input_range_v],
        "output_range_um": [float(x) for x in model.output_range_um],
        "gain_um_per_v": float(model.gain_um_per_v),
        "provenance": dict(model.provenance),
        **extra,
    }


def model_from_dict(data: Any, source: str = "model", quiet: bool = False) -> CompensationModel:
    """Validate a decoded model file and build the model objects.

    ``quiet``: the errors quote no value of ``data`` that fails the format (see the module notes).

    Raises
    ------
    ConfigError
        Naming the field, the value and the bound, for a malformed file or a PI
        model with no inverse.
    """
    from piezo_hil.numerics.creep import CreepModel
    from piezo_hil.numerics.dynamics import SecondOrder
    from piezo_hil.numerics.gpi import AsymmetricPIModel
    from piezo_hil.numerics.hysteresis import PIModel

    try:
        f = _ModelFile.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_pydantic_message(err, source, quiet)) from None
    try:
        pi = PIModel(np.asarray(f.pi.thresholds), np.asarray(f.pi.weights))
        pi.inverse()  # a model the loop cannot invert is refused at load, not in the loop
        dyn = SecondOrder(f.dynamics.omega_n_rad_s, f.dynamics.zeta, f.dynamics.gain)
        asym = None if f.asymmetric is None else AsymmetricPIModel(pi, tuple(f.asymmetric.poly),
                                                                   tuple(f.asymmetric.q_range))
        creep = None if f.creep is None else CreepModel(tuple(f.creep.fractions), tuple(f.creep.time_constants_s))
    except ModelError as err:
        raise ConfigError(f"{source}: {err}") from None
    return CompensationModel(
        pi=pi,
        dynamics=dyn,
        input_range_v=tuple(f.input_range_v),
        output_range_um=tuple(f.output_range_um),
        gain_um_per_v=f.gain_um_per_v,
        provenance=f.provenance,
        amplifier_lag_s=f.dynamics.amplifier_lag_s,
        asymmetric=asym,
        creep=creep,
    )


def load_model(path: str | Path, *, max_bytes: int | None = None, bound: str = "max_bytes",
               quiet: bool = False, shown: str | None = None) -> CompensationModel:
    """Read and validate a model file.

    Parameters
    ----------
    path : str or Path
        The file (a regular file; a FIFO or device is refused without blocking).
    max_bytes : int, optional
        Larger files are refused, after reading at most ``max_bytes + 1`` bytes.
    bound : str
        The name of ``max_bytes`` in the message (e.g. ``"commands.max_model_bytes"``).
    quiet : bool
        For a file named by a remote client: one message for every failure to open or read
        (missing, not readable, not a regular file), and no content quoted in any error.
    shown : str, optional
        The file's name in messages (default ``path``), e.g. as the client gave it, not where
        its symlinks lead.

    Raises
    ------
    ConfigError
        If the file cannot be read, is too large, is not UTF-8 JSON (or repeats a key), or
        fails validation.
    """
    path = Path(path)
    shown = str(path) if shown is None else shown
    source = f"model file {shown}"
    raw = _read_bounded(path, max_bytes, bound, quiet, shown)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{source}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    try:
        data = strictjson.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{source}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno})") from None
    except strictjson.DuplicateKeyError as err:
        if quiet and err.key not in _KNOWN_KEYS:
            raise ConfigError(f"{source}: a key appears twice in one JSON object; each key may appear once") from None
        raise ConfigError(f"{source}: {err}") from None
    except RecursionError:
        raise ConfigError(f"{source}: JSON nested too deeply") from None
    return model_from_dict(data, source=source, quiet=quiet)


def _read_bounded(path: Path, max_bytes: int | None, bound: str, quiet: bool, shown: str) -> bytes:
    """The file's bytes: a regular file, opened without blocking, at most ``max_bytes``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise ConfigError(_cannot_read(shown, err, quiet)) from None
    try:
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise ConfigError(_cannot_read(shown, None, quiet))
            raw = f.read() if max_bytes is None else f.read(max_bytes + 1)
    except OSError as err:
        raise ConfigError(_cannot_read(shown, err, quiet)) from None
    if max_bytes is not None and len(raw) > max_bytes:
        raise ConfigError(f"model file {shown}: larger than {bound} = {max_bytes} bytes")
    return raw


def _cannot_read(shown: str, err: OSError | None, quiet: bool) -> str:
    if quiet:
        return f"cannot read model file {shown}"
    return f"model file {shown}: cannot read ({'not a regular file' if err is None else err.strerror or err})"


def save_model(model: CompensationModel, path: str | Path) -> Path:
    """Write ``model`` as JSON to ``path`` (atomically: temp file then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(model_to_dict(model), indent=2) + "\n")
    tmp.replace(path)
    return path
