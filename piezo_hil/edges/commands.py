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

from piezo_hil.edges import strictjson
from piezo_hil.edges.learnedfile import LearnedName
from piezo_hil.errors import CommandError, validation_message
from piezo_hil.numerics.shaper_robust import MAX_BAND_ZETA
from piezo_hil.numerics.shaping import SHAPERS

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
    "ReloadModel", "Replay",
    "Command",
    "COMMAND_TYPES",
    "CommandLimits",
    "SHAPER_OMEGA_BAND",
    "SHAPER_MIN_SAMPLES_PER_PERIOD",
    "SHAPER_MAX_ZETA",
    "DEFAULT_SHAPER_PERIODS",
    "shaper_mode_error",
    "mode_gain",
    "overshoot_fraction",
    "parse_command",
    "error_reply",
]

_LABEL = r"^[A-Za-z0-9][A-Za-z0-9 _.+-]{0,63}$"


SHAPER_OMEGA_BAND = (0.25, 4.0)
"""A shaper's design ``omega_n`` lies within these multiples of the model's identified one.

Two octaves either side: wider than any identification error or drift of the mode a shaper
is meant for (a ZV shaper leaves 5 % vibration at 0.93..1.07 times its design frequency,
the 3-hump EI at 0.6..1.4), narrow enough that the shaper's delays stay a few resonance
periods (the history) and its taps resolve the mode (:data:`SHAPER_MIN_SAMPLES_PER_PERIOD`)."""

SHAPER_MIN_SAMPLES_PER_PERIOD = 8.0
"""A shaper's design mode has at least this many loop samples per undamped period (at 20 kHz:
``omega_n <= 15,708`` rad/s, 2.5 kHz). The exact discretisation needs 4 per damped period;
below 8 a one-sample tap error is more than 45 degrees of the mode's phase."""

SHAPER_MAX_ZETA = 0.5
"""Largest design damping ratio of a shaper command. Shapers are for lightly damped modes
(the identified one is about 0.03); at 0.5 the step response overshoots 16 %, the damped
period is 1.15 times the undamped one, and a ZV shaper's second impulse is 14 %."""

DEFAULT_SHAPER_PERIODS = 8.0
"""Default bound on a shaper's duration (its largest delay), in periods of the model's
identified mode: the 3-hump EI shaper, the longest (2 periods of its design mode), at the
lowest design frequency (:data:`SHAPER_OMEGA_BAND`, a quarter) lasts 8."""


@dataclass(frozen=True)
class CommandLimits:
    """Bounds a command is checked against (from the config and the model).

    Build the rig's with :meth:`for_model`; the defaults check nothing rig-dependent.

    Attributes
    ----------
    output_range_um : (float, float)
        Identified deflection range of the model: references must stay inside.
    sample_rate_hz : float
        Loop sample rate; sine frequencies must be below Nyquist, trajectory points no
        closer than one sample period.
    max_trajectory_samples : int
        Longest trajectory or sine after resampling to the loop rate.
    max_payload_bytes : int
        Larger payloads are refused before parsing.
    shaper_names : tuple of str, optional
        Accepted shaper names (empty: not checked here).
    dynamics : (float, float), optional
        The model's identified mode ``(omega_n rad/s, zeta)``: a sine's amplitude, times the
        mode's gain at its frequency, must stay inside the output range widened by the
        overshoot of a step across it (at 0.029, 0.91 of its width; None: not checked).
    shaper_omega_n_rad_s : (float, float)
        Inclusive band of a shaper command's ``omega_n_rad_s``.
    shaper_max_zeta : float
        Largest ``zeta`` of a shaper command (inclusive).
    max_shaper_delay_s : float
        Longest shaper (its largest delay, s); checked by the loop once the shaper is designed.
    """

    output_range_um: tuple[float, float] = (-math.inf, math.inf)
    sample_rate_hz: float = 20_000.0
    max_trajectory_samples: int = 1_200_000
    max_payload_bytes: int = 1 << 20
    shaper_names: tuple[str, ...] = ()
    dynamics: tuple[float, float] | None = None
    shaper_omega_n_rad_s: tuple[float, float] = (0.0, math.inf)
    shaper_max_zeta: float = 1.0
    max_shaper_delay_s: float = math.inf

    @classmethod
    def for_model(cls, output_range_um: tuple[float, float], omega_n_rad_s: float, zeta: float,
                  sample_rate_hz: float, *, max_shaper_delay_s: float | None = None,
                  **fields: Any) -> CommandLimits:
        """The bounds of a rig: every one derived from the model, the sample rate and the config.

        Parameters
        ----------
        output_range_um : (float, float)
            The model's identified output range (um).
        omega_n_rad_s, zeta : float
            The model's identified mode.
        sample_rate_hz : float
            The loop rate (Hz).
        max_shaper_delay_s : float, optional
            Longest shaper (s); default :data:`DEFAULT_SHAPER_PERIODS` periods of the mode.
        **fields
            The other attributes (``max_trajectory_samples``, ``max_payload_bytes``, ``shaper_names``).

        Returns
        -------
        CommandLimits
            With the shaper band ``[omega_n / 4, min(4 omega_n, 2 pi fs / 8)]`` rad/s
            (:data:`SHAPER_OMEGA_BAND`, :data:`SHAPER_MIN_SAMPLES_PER_PERIOD`) and ``zeta <=``
            :data:`SHAPER_MAX_ZETA`.
        """
        wn, fs = float(omega_n_rad_s), float(sample_rate_hz)
        lo = SHAPER_OMEGA_BAND[0] * wn
        hi = min(SHAPER_OMEGA_BAND[1] * wn, 2.0 * math.pi * fs / SHAPER_MIN_SAMPLES_PER_PERIOD)
        if max_shaper_delay_s is None:
            max_shaper_delay_s = DEFAULT_SHAPER_PERIODS * 2.0 * math.pi / wn
        return cls(output_range_um=(float(output_range_um[0]), float(output_range_um[1])), sample_rate_hz=fs,
                   dynamics=(wn, float(zeta)), shaper_omega_n_rad_s=(lo, hi), shaper_max_zeta=SHAPER_MAX_ZETA,
                   max_shaper_delay_s=float(max_shaper_delay_s), **fields)


_NO_LIMITS = CommandLimits()


def shaper_mode_error(omega_n_rad_s: float | None, zeta: float | None, limits: CommandLimits) -> str | None:
    """Why a shaper design mode is out of bounds (None if it is not, or is the model's own).

    The message names the field, the value and the bound.
    """
    lo, hi = limits.shaper_omega_n_rad_s
    if omega_n_rad_s is not None and not lo <= omega_n_rad_s <= hi:
        why = ""
        if limits.dynamics is not None:
            why = (f" ({SHAPER_OMEGA_BAND[0]:g} to {SHAPER_OMEGA_BAND[1]:g} times the model's identified "
                   f"omega_n = {limits.dynamics[0]:.6g} rad/s, at most 2 pi fs / {SHAPER_MIN_SAMPLES_PER_PERIOD:g} "
                   f"at {limits.sample_rate_hz:g} Hz)")
        return f"omega_n_rad_s = {omega_n_rad_s!r} rad/s is outside [{lo:.6g}, {hi:.6g}] rad/s{why}"
    if zeta is not None and not 0.0 <= zeta <= limits.shaper_max_zeta:
        return f"zeta = {zeta!r} is outside [0, {limits.shaper_max_zeta:g}] (shapers are for lightly damped modes)"
    return None


def overshoot_fraction(zeta: float) -> float:
    """Step overshoot of the mode, ``exp(-zeta pi / sqrt(1 - zeta^2))`` (0 if not underdamped)."""
    return math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta * zeta)) if zeta < 1.0 else 0.0


def mode_gain(frequency_hz: float, omega_n_rad_s: float, zeta: float) -> float:
    """``|H(j 2 pi f)|`` of the unit-gain second-order mode ``omega_n^2 / (s^2 + 2 zeta omega_n s + omega_n^2)``."""
    r = 2.0 * math.pi * frequency_hz / omega_n_rad_s
    return 1.0 / math.hypot(1.0 - r * r, 2.0 * zeta * r)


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
    """``offset_um + amplitude_um sin(2 pi frequency_hz t)`` for ``cycles`` periods, then hold.

    ``preview`` (default true): the deflection follows it in time (:mod:`piezo_hil.stages.reference`).
    """

    type: Literal["sine"]
    amplitude_um: float = Field(ge=0)
    frequency_hz: float = Field(gt=0)
    offset_um: float = 0.0
    cycles: float = Field(gt=0)
    preview: bool = True

    @model_validator(mode="after")
    def _bounds(self, info: ValidationInfo) -> Sine:
        limits = _limits(info)
        nyquist = limits.sample_rate_hz / 2.0
        if not self.frequency_hz < nyquist:
            raise ValueError(
                f"frequency_hz = {self.frequency_hz} Hz must be below the Nyquist frequency {nyquist} Hz"
            )
        f_min = limits.sample_rate_hz / limits.max_trajectory_samples
        if not self.frequency_hz >= f_min:
            raise ValueError(
                f"frequency_hz = {self.frequency_hz} Hz is below {f_min:.6g} Hz: one period would last more "
                f"than commands.max_trajectory_samples = {limits.max_trajectory_samples} samples"
            )
        n = self.cycles * limits.sample_rate_hz / self.frequency_hz
        if n > limits.max_trajectory_samples:
            raise ValueError(
                f"cycles = {self.cycles} at {self.frequency_hz} Hz lasts {n:.0f} samples, more than "
                f"commands.max_trajectory_samples = {limits.max_trajectory_samples}"
            )
        if not round(n) >= 1:
            raise ValueError(f"cycles = {self.cycles} at {self.frequency_hz} Hz lasts {n:.3g} samples, "
                             "less than one sample")
        lo, hi = limits.output_range_um
        if not (lo <= self.offset_um - self.amplitude_um and self.offset_um + self.amplitude_um <= hi):
            raise ValueError(
                f"offset_um +- amplitude_um = [{self.offset_um - self.amplitude_um}, "
                f"{self.offset_um + self.amplitude_um}] um leaves the model's identified output range "
                f"[{lo}, {hi}] um"
            )
        if limits.dynamics is not None and self.amplitude_um > 0.0:
            # the deflection the model predicts: the mode amplifies the sine (the shapers do not:
            # positive impulses summing to 1 have |S(jw)| <= 1); it may reach as far as a step
            # across the whole range does unshaped, no further
            wn, zeta = limits.dynamics
            g = mode_gain(self.frequency_hz, wn, zeta)
            reach = self.amplitude_um * g
            over = overshoot_fraction(zeta) * (hi - lo)
            room = min(self.offset_um - lo, hi - self.offset_um) + over
            if not reach <= room:
                raise ValueError(
                    f"amplitude_um = {self.amplitude_um} um at {self.frequency_hz} Hz: the model's mode "
                    f"(omega_n = {wn:.6g} rad/s, zeta = {zeta:.3g}) amplifies it {g:.3g} times to {reach:.4g} um "
                    f"around offset_um = {self.offset_um}, beyond the identified output range [{lo}, {hi}] um "
                    f"widened by a full-range step's overshoot ({over:.4g} um); at most {room / g:.4g} um "
                    "at this frequency"
                )
        return self


class Trajectory(_Command):
    """A sampled path: ``points_um`` at ``sample_rate_hz`` (or every ``dt_s``), resampled
    linearly to the loop rate, starting at the next block; the last point is held.
    ``preview`` (default true): followed in time after a lead-in (:mod:`piezo_hil.stages.reference`)."""

    type: Literal["trajectory"]
    points_um: list[float] = Field(min_length=2)
    sample_rate_hz: float | None = Field(None, gt=0)
    dt_s: float | None = Field(None, gt=0)
    preview: bool = True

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
        if not self.dt * limits.sample_rate_hz >= 1.0 - 1e-9:
            field = ("dt_s", self.dt_s, "s") if self.dt_s is not None else ("sample_rate_hz", self.sample_rate_hz, "Hz")
            raise ValueError(
                f"{field[0]} = {field[1]} {field[2]}: points closer than the loop's sample period "
                f"{1.0 / limits.sample_rate_hz:.6g} s (a rate above {limits.sample_rate_hz:g} Hz) cannot be followed"
            )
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

    ``omega_n_rad_s`` / ``zeta`` override the model's dynamics for the design, within
    :attr:`CommandLimits.shaper_omega_n_rad_s` and :attr:`CommandLimits.shaper_max_zeta`;
    the loop refuses a design lasting more than :attr:`CommandLimits.max_shaper_delay_s`.
    ``robust`` and ``si`` take ``omega_band_percent`` (default 10, within [0, 50]) and
    ``vibration_percent`` (default 1, within [0.1, 20]); ``robust`` also ``zeta_band``
    (default ``[0.5, 2]`` times zeta, within (0, 10], its top times zeta at most 0.95).
    Given to another shaper, an option is refused.
    """

    type: Literal["shaper"]
    name: str = Field(min_length=1, max_length=64)
    omega_n_rad_s: float | None = Field(
        None, gt=0, validation_alias=AliasChoices("omega_n_rad_s", "omega_n")
    )
    zeta: float | None = Field(None, ge=0, lt=1)
    omega_band_percent: float | None = None
    zeta_band: list[float] | None = None
    vibration_percent: float | None = None

    @property
    def options(self) -> dict[str, Any]:
        """The design options given (``robust``, ``si``), as :func:`piezo_hil.numerics.shaping.shaper` takes them."""
        given = {"omega_band_percent": self.omega_band_percent, "vibration_percent": self.vibration_percent,
                 "zeta_band": None if self.zeta_band is None else tuple(self.zeta_band)}
        return {k: v for k, v in given.items() if v is not None}

    @model_validator(mode="after")
    def _known(self, info: ValidationInfo) -> ShaperCommand:
        limits = _limits(info)
        names = limits.shaper_names
        if names and self.name not in names:
            raise ValueError(f"name = {self.name!r} is not a shaper; known shapers are {list(names)}")
        error = shaper_mode_error(self.omega_n_rad_s, self.zeta, limits)
        if error is not None:
            raise ValueError(error)
        error = _option_error(self.name, self.options, self.zeta, limits)
        if error is not None:
            raise ValueError(error)
        return self


def _option_error(name: str, options: dict[str, Any], zeta: float | None, limits: CommandLimits) -> str | None:
    """Why a shaper command's design options are refused (None: accepted); bounds from the registry."""
    spec = SHAPERS.get(name)
    allowed = {} if spec is None else spec.options
    for key, value in options.items():
        if key not in allowed:
            takes = ", ".join(k for k in ("omega_band_percent", "zeta_band", "vibration_percent") if k in allowed)
            return f"{key}: shaper {name!r} takes no {key} (its band options: {takes or 'none'})"
        _, low, high = allowed[key]
        if key == "zeta_band":
            if len(value) != 2 or not low < value[0] <= value[1] <= high:
                return (f"zeta_band = {list(value)} must be [low, high] factors of zeta with "
                        f"{low:g} < low <= high <= {high:g}")
            design_zeta = zeta if zeta is not None else (limits.dynamics[1] if limits.dynamics else None)
            if design_zeta is not None and not value[1] * design_zeta <= MAX_BAND_ZETA:
                return (f"zeta_band = {list(value)}: its top {value[1]:g} times zeta = {design_zeta:.4g} is "
                        f"{value[1] * design_zeta:.4g}, above {MAX_BAND_ZETA:g} (the band must stay underdamped)")
        elif not low <= value <= high:
            return f"{key} = {value!r} % is outside [{low:g}, {high:g}] %"
    return None


class HysteresisCompensation(_Command):
    """Enable the PI inverse (true) or use the linear gain ``1 / gain_um_per_v`` (false); ``chain``
    (optional) selects the paper's chain or the full one (``compensation.chain``)."""

    type: Literal["hysteresis_compensation"]
    enabled: bool
    chain: Literal["paper", "full"] | None = None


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


class Replay(_Command):
    """Play the loaded model's learned input ``name`` (``piezo-hil learn``) open-loop: a trajectory, preview off."""

    type: Literal["replay"]
    name: LearnedName


Command = Annotated[
    Union[
        Arm, Disarm, Step, Sine, Trajectory, ShaperCommand, HysteresisCompensation,
        RunStart, RunStop, Status, ReloadModel, Replay,
    ],
    Field(discriminator="type"),
]
"""Any command (a discriminated union on ``type``)."""

COMMAND_TYPES: tuple[str, ...] = (
    "arm", "disarm", "step", "sine", "trajectory", "shaper", "hysteresis_compensation",
    "run_start", "run_stop", "status", "reload_model", "replay",
)

_ADAPTER: TypeAdapter = TypeAdapter(Command)


_MAX_ERRORS = 5
_MAX_FIELDS = 16


def _shown(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters: a reply names a bad value, it does not echo a payload."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _clause(e: dict) -> str | None:
    """A command's own wording for some pydantic errors (None: :func:`validation_message`'s)."""
    kind = e["type"]
    where = ".".join(str(x) for x in e["loc"])
    if kind == "union_tag_invalid":
        return f"type: unknown command {e.get('ctx', {}).get('tag')!r}; known types are {list(COMMAND_TYPES)}"
    if kind == "union_tag_not_found":
        return f"type: missing; every command needs one of {list(COMMAND_TYPES)}"
    if kind == "missing":
        return f"{where}: required field missing"
    if kind == "extra_forbidden":
        return f"{where}: unknown field (got {_shown(e.get('input'))})"
    if kind == "value_error":
        return e["msg"].removeprefix("Value error, ")
    if kind == "model_type" or kind == "model_attributes_type":
        return f"a command must be a JSON object, got {type(e.get('input')).__name__}"
    return None


def _message(err: ValidationError) -> str:
    return validation_message(err, whole_inputs=True, shown=_shown, clause=_clause, max_errors=_MAX_ERRORS,
                              tags=COMMAND_TYPES) or str(err)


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
