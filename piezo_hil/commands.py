"""Remote commands: pydantic models of the JSON the ``cmd`` queryable accepts.

One JSON object per query, discriminated by ``"type"``. Unknown types and extra fields
are refused, numbers must be finite, and bounds that depend on the rig (the model's
identified output range, the sample rate, the trajectory length) come from a
:class:`CommandLimits` passed to :func:`parse_command`. Every error is a
:class:`~piezo_hil.errors.CommandError` naming the field, the value and the bound.

Examples
--------
>>> cmd = parse_command(b'{"type": "step", "target_um": 5.0}')
>>> cmd.type, cmd.target_um
('step', 5.0)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    model_validator,
)

from . import strictjson
from .errors import CommandError

__all__ = [
    "Arm",
    "Disarm",
    "Step",
    "Sine",
    "Trajectory",
    "ShaperCommand",
    "HysteresisCompensation",
    "RunStart",
    "RunStop",
    "Status",
    "ReloadModel",
    "Command",
    "COMMAND_TYPES",
    "CommandLimits",
    "parse_command",
    "error_reply",
]

_LABEL = r"^[A-Za-z0-9][A-Za-z0-9 _.+-]{0,63}$"


@dataclass(frozen=True)
class CommandLimits:
    """Bounds a command is checked against (from the config and the model).

    Attributes
    ----------
    output_range_um : (float, float)
        Identified deflection range of the model: references must stay inside.
    sample_rate_hz : float
        Loop sample rate; sine frequencies must be below Nyquist.
    max_trajectory_samples : int
        Longest trajectory after resampling to the loop rate.
    max_payload_bytes : int
        Larger payloads are refused before parsing.
    shaper_names : tuple of str, optional
        Accepted shaper names (empty: not checked here).
    """

    output_range_um: tuple[float, float] = (-math.inf, math.inf)
    sample_rate_hz: float = 20_000.0
    max_trajectory_samples: int = 1_200_000
    max_payload_bytes: int = 1 << 20
    shaper_names: tuple[str, ...] = ()


_NO_LIMITS = CommandLimits()


def _limits(info: ValidationInfo) -> CommandLimits:
    ctx = info.context
    return ctx if isinstance(ctx, CommandLimits) else _NO_LIMITS


def _in_range(field: str, value: float, limits: CommandLimits) -> None:
    lo, hi = limits.output_range_um
    if not lo <= value <= hi:
        raise ValueError(
            f"{field} = {value} um is outside the model's identified output range [{lo}, {hi}] um"
        )


class _Command(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)

    def to_dict(self) -> dict[str, Any]:
        """The command as JSON-ready dict (as recorded)."""
        return self.model_dump(mode="json")


class Arm(_Command):
    """Arm the output and open a run (``label`` names the run file)."""

    type: Literal["arm"]
    label: str = Field("run", pattern=_LABEL)


class Disarm(_Command):
    """Ramp the output to 0 V and close the run."""

    type: Literal["disarm"]


class Step(_Command):
    """Hold the reference at ``target_um`` from the next block (the shaper shapes the step)."""

    type: Literal["step"]
    target_um: float

    @model_validator(mode="after")
    def _bounds(self, info: ValidationInfo) -> Step:
        _in_range("target_um", self.target_um, _limits(info))
        return self


class Sine(_Command):
    """``offset_um + amplitude_um sin(2 pi frequency_hz t)`` for ``cycles`` periods, then hold."""

    type: Literal["sine"]
    amplitude_um: float = Field(ge=0)
    frequency_hz: float = Field(gt=0)
    offset_um: float = 0.0
    cycles: float = Field(gt=0)

    @model_validator(mode="after")
    def _bounds(self, info: ValidationInfo) -> Sine:
        limits = _limits(info)
        nyquist = limits.sample_rate_hz / 2.0
        if not self.frequency_hz < nyquist:
            raise ValueError(
                f"frequency_hz = {self.frequency_hz} Hz must be below the Nyquist frequency {nyquist} Hz"
            )
        n = self.cycles * limits.sample_rate_hz / self.frequency_hz
        if n > limits.max_trajectory_samples:
            raise ValueError(
                f"cycles = {self.cycles} at {self.frequency_hz} Hz lasts {n:.0f} samples, more than "
                f"commands.max_trajectory_samples = {limits.max_trajectory_samples}"
            )
        lo, hi = limits.output_range_um
        if not (lo <= self.offset_um - self.amplitude_um and self.offset_um + self.amplitude_um <= hi):
            raise ValueError(
                f"offset_um +- amplitude_um = [{self.offset_um - self.amplitude_um}, "
                f"{self.offset_um + self.amplitude_um}] um leaves the model's identified output range "
                f"[{lo}, {hi}] um"
            )
        return self


class Trajectory(_Command):
    """A sampled path: ``points_um`` at ``sample_rate_hz`` (or every ``dt_s``), resampled
    linearly to the loop rate, starting at the next block; the last point is held."""

    type: Literal["trajectory"]
    points_um: list[float] = Field(min_length=2)
    sample_rate_hz: float | None = Field(None, gt=0)
    dt_s: float | None = Field(None, gt=0)

    @property
    def dt(self) -> float:
        """Spacing of the points (s)."""
        return self.dt_s if self.dt_s is not None else 1.0 / self.sample_rate_hz  # type: ignore[operator]

    @model_validator(mode="after")
    def _bounds(self, info: ValidationInfo) -> Trajectory:
        if (self.sample_rate_hz is None) == (self.dt_s is None):
            raise ValueError(
                "give exactly one of sample_rate_hz or dt_s, got "
                f"sample_rate_hz={self.sample_rate_hz}, dt_s={self.dt_s}"
            )
        limits = _limits(info)
        n = (len(self.points_um) - 1) * self.dt * limits.sample_rate_hz + 1
        if n > limits.max_trajectory_samples:
            raise ValueError(
                f"the path lasts {n:.0f} samples at {limits.sample_rate_hz} Hz, more than "
                f"commands.max_trajectory_samples = {limits.max_trajectory_samples}"
            )
        lo, hi = limits.output_range_um
        if not lo <= min(self.points_um) <= max(self.points_um) <= hi:
            i, p = next((i, p) for i, p in enumerate(self.points_um) if not lo <= p <= hi)
            raise ValueError(
                f"points_um[{i}] = {p} um is outside the model's identified output range [{lo}, {hi}] um"
            )
        return self


class ShaperCommand(_Command):
    """Switch the input shaper (bumpless); ``"none"`` passes the reference through.

    ``omega_n_rad_s`` / ``zeta`` override the model's dynamics for the design.
    """

    type: Literal["shaper"]
    name: str = Field(min_length=1, max_length=64)
    omega_n_rad_s: float | None = Field(
        None, gt=0, validation_alias=AliasChoices("omega_n_rad_s", "omega_n")
    )
    zeta: float | None = Field(None, ge=0, lt=1)

    @model_validator(mode="after")
    def _known(self, info: ValidationInfo) -> ShaperCommand:
        names = _limits(info).shaper_names
        if names and self.name not in names:
            raise ValueError(f"name = {self.name!r} is not a shaper; known shapers are {list(names)}")
        return self


class HysteresisCompensation(_Command):
    """Enable the PI inverse (true) or use the linear gain ``1 / gain_um_per_v`` (false)."""

    type: Literal["hysteresis_compensation"]
    enabled: bool


class RunStart(_Command):
    """Close the current run file and continue in a new one labelled ``label`` (no gap)."""

    type: Literal["run_start"]
    label: str = Field(pattern=_LABEL)


class RunStop(_Command):
    """Close the current run file and continue in a new, unlabelled one (no gap)."""

    type: Literal["run_stop"]


class Status(_Command):
    """Reply with the daemon's status."""

    type: Literal["status"]


class ReloadModel(_Command):
    """Load another compensation model file (only while disarmed)."""

    type: Literal["reload_model"]
    path: str = Field(min_length=1, max_length=4096)

    @model_validator(mode="after")
    def _json(self) -> ReloadModel:
        if Path(self.path).suffix != ".json":
            raise ValueError(f"path = {self.path!r} must name a .json model file")
        return self


Command = Annotated[
    Union[
        Arm, Disarm, Step, Sine, Trajectory, ShaperCommand, HysteresisCompensation,
        RunStart, RunStop, Status, ReloadModel,
    ],
    Field(discriminator="type"),
]
"""Any command (a discriminated union on ``type``)."""

COMMAND_TYPES: tuple[str, ...] = (
    "arm", "disarm", "step", "sine", "trajectory", "shaper", "hysteresis_compensation",
    "run_start", "run_stop", "status", "reload_model",
)

_ADAPTER: TypeAdapter = TypeAdapter(Command)


_MAX_ERRORS = 5
_MAX_FIELDS = 16


def _shown(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters: a reply names a bad value, it does not echo a payload."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _message(err: ValidationError) -> str:
    parts = []
    for e in err.errors(include_url=False):
        loc = [str(x) for x in e["loc"]]
        if loc and loc[0] in COMMAND_TYPES:
            loc = loc[1:]  # the union's tag is not a field the user wrote
        where = ".".join(loc)
        msg = e["msg"].removeprefix("Value error, ")
        kind = e["type"]
        if kind == "union_tag_invalid":
            got = e.get("ctx", {}).get("tag")
            parts.append(f"type: unknown command {got!r}; known types are {list(COMMAND_TYPES)}")
        elif kind == "union_tag_not_found":
            parts.append(f"type: missing; every command needs one of {list(COMMAND_TYPES)}")
        elif kind == "missing":
            parts.append(f"{where}: required field missing")
        elif kind == "extra_forbidden":
            parts.append(f"{where}: unknown field (got {_shown(e.get('input'))})")
        elif kind == "value_error":
            parts.append(msg)
        elif kind == "model_type" or kind == "model_attributes_type":
            parts.append(f"a command must be a JSON object, got {type(e.get('input')).__name__}")
        else:
            got = _shown(e.get("input"))
            parts.append(f"{where}: {msg} (got {got})" if where else f"{msg} (got {got})")
    if len(parts) > _MAX_ERRORS:  # e.g. every point of a long trajectory: name a few, count the rest
        parts = parts[:_MAX_ERRORS] + [f"and {len(parts) - _MAX_ERRORS} more errors"]
    return "; ".join(parts) or str(err)


def parse_command(payload: bytes | str, limits: CommandLimits | None = None) -> Command:
    """Validate one JSON command.

    Parameters
    ----------
    payload : bytes or str
        One JSON object (UTF-8).
    limits : CommandLimits, optional
        Rig-dependent bounds; without it only the rig-independent checks run.

    Returns
    -------
    Command
        One of the command models, immutable.

    Raises
    ------
    CommandError
        For an oversized payload, invalid UTF-8 or JSON, an unknown type, a missing or
        extra field, a key given twice, a non-finite number, or a value out of its bound
        (naming them).
    """
    limits = limits or _NO_LIMITS
    size = len(payload)
    if size > limits.max_payload_bytes:
        raise CommandError(
            f"payload: {size} bytes exceeds commands.max_payload_bytes = {limits.max_payload_bytes}"
        )
    if isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as err:
            raise CommandError(f"payload: not UTF-8 text ({err.reason} at byte {err.start})") from None
    else:
        text = payload
    try:
        data = strictjson.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as err:
        raise CommandError(f"payload: not valid JSON ({err.msg} at line {err.lineno} column {err.colno})") from None
    except ValueError as err:
        raise CommandError(f"payload: {err}") from None
    except RecursionError:
        raise CommandError("payload: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise CommandError(f"payload: a command must be a JSON object, got {type(data).__name__}")
    _refuse_large(data)
    try:
        return _ADAPTER.validate_python(data, context=limits)
    except ValidationError as err:
        kind = data.get("type")
        prefix = f"{kind}: " if isinstance(kind, str) and kind in COMMAND_TYPES else ""
        raise CommandError(prefix + _message(err)) from None


def _refuse_large(data: dict[str, Any]) -> None:
    """Fail fast on objects pydantic would report element by element.

    Validation holds the interpreter lock, which the loop shares: 120,000 bad trajectory
    points cost 0.6 s of error objects. A plain Python scan stops at the first bad
    element and lets the loop's thread in at every switch interval.
    """
    if len(data) > _MAX_FIELDS:
        raise CommandError(f"payload: {len(data)} fields; a command has at most {_MAX_FIELDS}")
    kind = data.get("type")
    prefix = f"{kind}: " if isinstance(kind, str) and kind in COMMAND_TYPES else ""
    for name, value in data.items():
        if isinstance(value, list) and len(value) > _MAX_ERRORS:
            for i, v in enumerate(value):
                if type(v) is not float and type(v) is not int or not math.isfinite(v):
                    raise CommandError(f"{prefix}{name}[{i}] = {_shown(v)}: every element must be a finite number")


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number; commands take finite numbers only")


def error_reply(error: str, **fields: Any) -> dict[str, Any]:
    """The JSON reply for a refused command: ``{"ok": false, "error": ...}``."""
    return {"ok": False, "error": error, **fields}
