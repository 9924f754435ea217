"""The simulated cantilever as a :class:`~piezo_hil.driver.Driver` (``name = "sim"``).

A real implementation of the driver seam: ``write_block`` advances the physics
(:mod:`drivers._cantilever`) over the block, ``read_block`` returns what the
simulated laser sensor measured at those same samples. It has no sample clock of
its own (``self_clocked = False``): the loop paces it, or runs it flat out.

The truth (:class:`~drivers._cantilever.CantileverParams`, read from
``configs/sim_cantilever.toml`` or the ``config`` option) can be overridden field by field from
the options, so a lab can rehearse its own actuator: sections merged over the file
(``{"hysteresis": {"quadratic_per_um": 0.0105}}``, in a daemon config
``[driver.options.hysteresis]``) or dotted keys (``{"creep.fractions": [0.01, 0.01]}``). The
knobs a lab usually turns:

``hysteresis.quadratic_per_um``, ``cubic_per_um2``  asymmetry of the static curve, ``s = q + a q^2 + b q^3``
``creep.fractions``, ``creep.time_constants_s``      creep elements (final fraction of ``s``, time constant)
``dynamics.omega_n_rad_s``, ``dynamics.zeta``        the second-order resonance
``amplifier.time_constant_s``, ``gain_v_per_v``      the amplifier's first-order lag and gain

The merged parameters are validated as a whole: an unknown field or a value out of bounds raises
:class:`ConfigError` naming the field, the value and the bound. No model class reads them.

Faults for reliability tests can be injected from the options
(``faults = [{kind = "sensor_dropout", probability = 0.01}]``) or at run time with
:meth:`SimDriver.inject`:

``sensor_dropout``      affected samples read NaN (counted in ``nan_samples``)
``sensor_out_of_range`` affected samples read NaN as out of range (``out_of_range_samples``)
``sensor_stuck``        affected samples repeat the last value delivered
``read_error``          ``read_block`` raises :class:`DriverError` for affected blocks
``write_error``         ``write_block`` raises before the block is output (the plant does not advance)

A fault is active over ``[start_sample, start_sample + duration_samples)``
(``start_sample`` defaults to the next sample, ``duration_samples`` to forever);
each affected sample (sensor faults) or block (errors) is hit with ``probability``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from piezo_hil.edges.driver import DriverHealth
from piezo_hil.errors import ConfigError, DriverError, validation_message
from piezo_hil.paths import config_path

from drivers._cantilever import (
    MAX_SAMPLE_RATE_HZ,
    MIN_SAMPLE_RATE_HZ,
    CantileverParams,
    CantileverPlant,
    load_cantilever_config,
)

__all__ = ["SimDriver", "SimOptions", "FaultSpec", "FAULT_KINDS", "create", "DEFAULT_CONFIG", "MAX_BLOCK_SIZE"]

DEFAULT_CONFIG = "sim_cantilever.toml"
MAX_BLOCK_SIZE = 1 << 20
FAULT_KINDS = ("sensor_dropout", "sensor_out_of_range", "sensor_stuck", "read_error", "write_error")
_SECTIONS = tuple(CantileverParams.model_fields)
_F8 = np.dtype(np.float64)


def _first_nonfinite_py(x):
    """Index of the first nan or inf sample of ``x``, or -1 if every sample is finite."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return i
    return -1


# One small numba call: about 0.2 us per 20-sample block, against 0.7 to 1 us for the
# cheapest numpy reduction (np.add.reduce), a ufunc call's overhead.
_first_nonfinite = njit(cache=True)(_first_nonfinite_py)


class FaultSpec(BaseModel):
    """One injected fault (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["sensor_dropout", "sensor_out_of_range", "sensor_stuck", "read_error", "write_error"]
    start_sample: int | None = Field(None, ge=0, description="first affected sample; None = the next one")
    duration_samples: int | None = Field(None, ge=1, description="affected samples; None = until cleared")
    probability: float = Field(1.0, gt=0.0, le=1.0, description="chance per sample (sensor) or block (errors)")


class SimOptions(BaseModel):
    """Options of :func:`create` besides the parameter overrides."""

    model_config = ConfigDict(extra="forbid")
    config: Path | None = Field(None, description="cantilever TOML; default configs/sim_cantilever.toml")
    seed: int | None = Field(None, ge=0, description="sensor-noise seed; default the config's")
    faults: list[FaultSpec] = Field(default_factory=list)


class _OptionsSchema(SimOptions):
    """What the error messages list as valid: the options and the parameter sections."""

    amplifier: dict | None = None
    hysteresis: dict | None = None
    dynamics: dict | None = None
    creep: dict | None = None
    sensor: dict | None = None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _split_options(options: dict) -> tuple[dict, dict]:
    """Separate parameter overrides (sections, or dotted keys such as ``"amplifier.gain_v_per_v"``
    and ``"hysteresis.operators.alpha"``) from the rest."""
    overrides: dict[str, Any] = {}
    rest: dict[str, Any] = {}
    for key, value in options.items():
        head, _, tail = str(key).partition(".")
        if head in _SECTIONS and tail:
            parts = tail.split(".")
            if not all(parts):
                raise ConfigError(f"sim.{key}: parameters are 'section.field' or 'section.table.field' "
                                  f"(got {key!r})")
            nested: Any = value
            for part in reversed(parts):
                nested = {part: nested}
            overrides = _merge(overrides, {head: nested})
        elif key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"sim.{key}: expected a table of parameters (got {value!r})")
            overrides = _merge(overrides, {key: value})
        else:
            rest[key] = value
    return overrides, rest


def create(options: dict | None = None) -> "SimDriver":
    """Entry-point factory (``piezo_hil.drivers`` group, name ``sim``).

    Parameters
    ----------
    options : dict
        ``config`` (TOML path), ``seed`` (int >= 0), ``faults`` (list of :class:`FaultSpec`
        tables), and parameter overrides, either as sections
        (``{"amplifier": {"gain_v_per_v": 1.05}}``) or dotted keys (``{"amplifier.gain_v_per_v": 1.05}``,
        ``{"hysteresis.law": "bouc_wen"}``, ``{"hysteresis.operators.alpha": 0.6}``).

    Raises
    ------
    ConfigError
        Naming the field, the value and the bound of the first invalid option.
    """
    overrides, rest = _split_options(dict(options or {}))
    try:
        opts = SimOptions.model_validate(rest)
    except ValidationError as exc:
        raise ConfigError(validation_message(exc, "sim", model=_OptionsSchema)) from None
    path = opts.config if opts.config is not None else config_path(DEFAULT_CONFIG)
    base, seed = load_cantilever_config(path)
    params = CantileverParams.from_mapping(_merge(base.model_dump(), overrides), f"sim({path.name})")
    return SimDriver(params, seed if opts.seed is None else opts.seed, opts.faults)


class SimDriver:
    """Simulated unimorph piezocantilever behind the driver Protocol.

    Parameters
    ----------
    params : CantileverParams
        Truth parameters.
    seed : int
        Sensor-noise seed (the fault generator uses ``seed + 1``).
    faults : list of FaultSpec, optional
        Faults active from the start.
    """

    name = "sim"
    self_clocked = False

    def __init__(self, params: CantileverParams | None = None, seed: int = 0,
                 faults: list[FaultSpec] | None = None) -> None:
        self._params = params if params is not None else CantileverParams()
        self._seed = int(seed)
        self._initial_faults = list(faults or [])
        self._plant: CantileverPlant | None = None
        self._faults: list[FaultSpec] = []
        self._sample_rate_hz = 0.0
        self._block_size = 0
        self._reset_counters()

    # ------------------------------------------------------------------ protocol

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Start from rest (0 V, virgin hysteresis) at this rate; faults from the options re-armed.

        Raises
        ------
        DriverError
            If the rate is outside ``[1 kHz, 1 MHz]`` or the block size outside ``[1, 2**20]``.
        """
        fs = float(sample_rate_hz)
        if not MIN_SAMPLE_RATE_HZ <= fs <= MAX_SAMPLE_RATE_HZ:
            raise DriverError(f"sim.open: sample_rate_hz={sample_rate_hz!r} is outside "
                              f"[{MIN_SAMPLE_RATE_HZ:g}, {MAX_SAMPLE_RATE_HZ:g}] Hz")
        if isinstance(block_size, bool) or int(block_size) != block_size or not 1 <= block_size <= MAX_BLOCK_SIZE:
            raise DriverError(f"sim.open: block_size={block_size!r} must be an integer in [1, {MAX_BLOCK_SIZE}]")
        n = int(block_size)
        self._plant = CantileverPlant(self._params, fs, seed=self._seed, capacity=n)
        self._sample_rate_hz = fs
        self._block_size = n
        self._meas = np.zeros(n)
        self._true = np.zeros(n)
        self._volt = np.zeros(n)
        self._fault_rng = np.random.default_rng(self._seed + 1)
        self._faults = [f if f.start_sample is not None else f.model_copy(update={"start_sample": 0})
                        for f in self._initial_faults]
        self._reset_counters()

    def close(self) -> None:
        """Stop the simulation; the amplifier output is 0 V until the next :meth:`open`."""
        self._plant = None
        self._last_first = None
        self._last_n = 0

    def write_block(self, first_sample: int, voltage_v: np.ndarray) -> None:
        """Advance the cantilever over ``len(voltage_v)`` samples starting at ``first_sample``.

        Raises
        ------
        DriverError
            Not open; ``first_sample`` does not follow the previous block; the block is not a
            1-D float64 array of 1 to ``block_size`` samples, or holds a non-finite voltage;
            an injected ``write_error``.
        """
        plant = self._require_open("write_block")
        k = int(first_sample)
        if self._next is not None and k != self._next:
            raise DriverError(f"sim.write_block: first_sample={first_sample} does not follow the previous "
                              f"block (expected {self._next})")
        if not isinstance(voltage_v, np.ndarray) or voltage_v.ndim != 1 or (voltage_v.dtype is not _F8
                                                                              and voltage_v.dtype != _F8):
            raise DriverError("sim.write_block: voltage_v must be a 1-D float64 ndarray (got "
                              f"{type(voltage_v).__name__} {getattr(voltage_v, 'dtype', '')} "
                              f"shape {getattr(voltage_v, 'shape', '')})")
        n = voltage_v.shape[0]
        if not 1 <= n <= self._block_size:
            raise DriverError(f"sim.write_block: {n} samples, must be in [1, block_size={self._block_size}]")
        bad = _first_nonfinite(voltage_v)
        if bad >= 0:
            raise DriverError(f"sim.write_block: voltage_v[{bad}] = {float(voltage_v[bad])!r} at sample {k + bad} "
                              "is not finite")
        if self._faults:
            # windows that ended before this block are done (a read of the previous block came first)
            self._faults = [f for f in self._faults
                            if f.duration_samples is None or (f.start_sample or 0) + f.duration_samples > k]
            self._raise_if_fault("write_error", k, n)
        if n == self._block_size:  # the usual full block: no views to make
            plant.step_block(voltage_v, self._meas, self._true, self._volt)
        else:
            plant.step_block(voltage_v, self._meas[:n], self._true[:n], self._volt[:n])
        if self._faults:
            self._apply_sensor_faults(k, n)
        self._last_value = self._meas[n - 1]
        self._last_first, self._last_n = k, n
        self._next = k + n
        self._blocks += 1

    def read_block(self, first_sample: int, out: np.ndarray) -> None:
        """Copy the deflection (um) measured over the block last written at ``first_sample``.

        Raises
        ------
        DriverError
            Not open; no block was written at ``first_sample``; ``out`` has another length;
            an injected ``read_error``.
        """
        self._require_open("read_block")
        k = int(first_sample)
        if self._last_first is None or k != self._last_first:
            raise DriverError(f"sim.read_block: first_sample={first_sample} is not the last written block "
                              f"(expected {self._last_first}; write_block comes first)")
        n = self._last_n
        if out.shape != (n,):
            raise DriverError(f"sim.read_block: out has shape {out.shape}, expected ({n},)")
        if self._faults:
            self._raise_if_fault("read_error", k, n)
        out[:] = self._meas if n == self._block_size else self._meas[:n]

    def health(self) -> DriverHealth:
        """``ok`` while open; details count samples, limited commands, NaN readings, faults."""
        plant = self._plant
        details = {
            "samples": 0 if self._next is None else self._next,
            "blocks": self._blocks,
            "amplifier_limited_samples": plant.limited_samples if plant else 0,
            "out_of_range_samples": (plant.out_of_range_samples if plant else 0) + self._fault_oor,
            "nan_samples": (plant.out_of_range_samples if plant else 0) + self._fault_oor + self._dropouts,
            "faults": [f.kind for f in self._faults],
        }
        if plant is None:
            return DriverHealth(ok=False, message="closed", details=details)
        msg = f"simulated cantilever at {self._sample_rate_hz:g} Hz, hysteresis law {self._params.hysteresis.law}"
        if self._faults:
            msg += "; injected faults: " + ", ".join(f.kind for f in self._faults)
        return DriverHealth(ok=True, message=msg, details=details)

    # ------------------------------------------------------------------ faults

    def inject(self, fault: str, **params: Any) -> FaultSpec:
        """Inject a fault (``start_sample``, ``duration_samples``, ``probability``); returns it.

        Raises
        ------
        ConfigError
            Unknown fault kind or parameter, or a value out of bounds.
        """
        try:
            spec = FaultSpec(kind=fault, **params)
        except ValidationError as exc:
            raise ConfigError(validation_message(exc, f"sim.inject({fault!r})", model=FaultSpec)) from None
        except TypeError as exc:
            raise ConfigError(f"sim.inject({fault!r}): {exc}") from None
        if spec.start_sample is None:
            start = (self._next or 0) if self._plant is not None else 0
            spec = spec.model_copy(update={"start_sample": start})
        if self._plant is None:
            self._initial_faults.append(spec)
        else:
            self._faults.append(spec)
        return spec

    def clear_faults(self, fault: str | None = None) -> None:
        """Remove every injected fault, or those of one kind (also the ones from the options)."""
        keep = (lambda f: False) if fault is None else (lambda f: f.kind != fault)
        self._faults = [f for f in self._faults if keep(f)]
        self._initial_faults = [f for f in self._initial_faults if keep(f)]

    # ------------------------------------------------------------------ for tests and tools

    @property
    def params(self) -> CantileverParams:
        """Truth parameters."""
        return self._params

    @property
    def plant(self) -> CantileverPlant | None:
        """The physics stage while open (e.g. for its ``state``)."""
        return self._plant

    @property
    def last_true_deflection_um(self) -> np.ndarray:
        """Noiseless deflection (um) over the last written block (a copy)."""
        return self._true[:self._last_n].copy()

    @property
    def last_voltage_v(self) -> np.ndarray:
        """Amplifier output voltage (V) over the last written block (a copy)."""
        return self._volt[:self._last_n].copy()

    # ------------------------------------------------------------------ helpers

    def _reset_counters(self) -> None:
        self._next: int | None = None
        self._last_first: int | None = None
        self._last_n = 0
        self._last_value = float("nan")
        self._blocks = 0
        self._dropouts = 0
        self._fault_oor = 0

    def _require_open(self, what: str) -> CantileverPlant:
        if self._plant is None:
            raise DriverError(f"sim.{what}: the driver is not open (call open(sample_rate_hz, block_size))")
        return self._plant

    def _window(self, f: FaultSpec, k: int, n: int) -> tuple[int, int]:
        """Block-relative [i0, i1) the fault covers (empty if i0 >= i1)."""
        start = f.start_sample or 0
        stop = k + n if f.duration_samples is None else start + f.duration_samples
        return max(start, k) - k, min(stop, k + n) - k

    def _raise_if_fault(self, kind: str, k: int, n: int) -> None:
        for f in self._faults:
            if f.kind != kind:
                continue
            i0, i1 = self._window(f, k, n)
            if i0 < i1 and (f.probability >= 1.0 or self._fault_rng.random() < f.probability):
                raise DriverError(f"sim: injected {kind} on samples {k}..{k + n - 1}")

    def _apply_sensor_faults(self, k: int, n: int) -> None:
        out = self._meas
        for f in self._faults:
            if not f.kind.startswith("sensor_"):
                continue
            i0, i1 = self._window(f, k, n)
            if i0 >= i1:
                continue
            idx = np.arange(i0, i1)
            if f.probability < 1.0:
                idx = idx[self._fault_rng.random(idx.shape[0]) < f.probability]
            if f.kind == "sensor_stuck":
                for i in idx:
                    out[i] = out[i - 1] if i > 0 else self._last_value
            else:
                fresh = int(np.count_nonzero(~np.isnan(out[idx])))
                out[idx] = np.nan
                if f.kind == "sensor_dropout":
                    self._dropouts += fresh
                else:
                    self._fault_oor += fresh
