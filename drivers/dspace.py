"""The ``dspace`` driver: a DAQ board with a DAC -> amplifier and an ADC <- laser sensor.

The loop speaks actuator volts ``U`` and deflection um; a board moves raw volts.
:class:`DSpaceDriver` does everything in between, from config, so a real board
module only implements the tiny :class:`Board` Protocol::

    U (V) --clamp, slew--> U / gain --clamp to DAC range--> board.write_dac(channel, volts)
    board.read_adc(channel, volts) --> error level / ADC rails / sensor range -> NaN
                                   --> offset_um + um_per_v * volts (um)

The amplifier's enable line is raised by :meth:`DSpaceDriver.open` and dropped
by :meth:`DSpaceDriver.close`. The driver's own clamp and slew limit are a second
line of protection behind the loop's limiter (the amplifier's rated range), and
they are counted in :meth:`DSpaceDriver.health`.

Boards: ``board = "sim"`` selects :class:`LoopbackBoard`, which wires the DAC
through the amplifier gain into the simulated cantilever (the ``sim`` driver)
and its deflection back through the sensor scaling into the ADC, with DAC and
ADC quantisation, so the whole dspace path runs without hardware. A real board
is ``board = "package.module:factory"``, ``factory(board_options) -> Board``.

Example options (the ``[driver.options]`` table of a daemon config)::

    board = "sim"
    [amplifier]
    gain_v_per_v = 10.0      # actuator volts per DAC volt
    v_min_v = -50.0
    v_max_v = 50.0
    slew_v_per_s = 5.0e5
    enable_line = 0
    [sensor]
    um_per_v = 10.0          # deflection = offset_um + um_per_v * volts
    error_level_v = 10.0     # the sensor's output when it loses the target
"""

from __future__ import annotations

import importlib
import math
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezo_hil.edges.driver import DriverHealth
from piezo_hil.errors import ConfigError, DriverError, validation_message

__all__ = [
    "Board",
    "AmplifierConfig",
    "DacConfig",
    "AdcConfig",
    "SensorConfig",
    "DSpaceConfig",
    "LoopbackOptions",
    "DSpaceDriver",
    "LoopbackBoard",
    "create",
    "actuator_to_dac_kernel",
    "adc_to_um_kernel",
]


@runtime_checkable
class Board(Protocol):
    """Raw I/O of a DAQ board: volts in, volts out, digital lines, a sample clock.

    A board with its own sample clock (``self_clocked = True``) blocks in
    :meth:`read_adc` until the block's samples were converted. :meth:`open`
    leaves every output at 0 V and every digital line low; :meth:`close` too.
    """

    self_clocked: bool

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Start the converters at this rate, moving blocks of ``block_size`` samples."""

    def close(self) -> None:
        """Stop, with outputs at 0 V and digital lines low."""

    def write_dac(self, channel: int, volts: np.ndarray) -> None:
        """Queue one block of DAC output voltages (V) on ``channel``."""

    def read_adc(self, channel: int, out: np.ndarray) -> None:
        """Fill ``out`` with the ADC input voltages (V) of ``channel`` for the same block."""

    def set_digital(self, line: int, value: bool) -> None:
        """Drive digital output ``line`` high (True) or low."""


# --------------------------------------------------------------------------- config

_STRICT = ConfigDict(extra="forbid", frozen=True)


class AmplifierConfig(BaseModel):
    """Voltage amplifier between the DAC and the piezo (its rating, not the loop's limits)."""

    model_config = _STRICT
    gain_v_per_v: float = Field(10.0, gt=0.0, le=1000.0, description="actuator volts per DAC volt")
    v_min_v: float = Field(-50.0, ge=-1000.0, le=0.0, description="lowest actuator voltage (V)")
    v_max_v: float = Field(50.0, ge=0.0, le=1000.0, description="highest actuator voltage (V)")
    slew_v_per_s: float = Field(5.0e5, gt=0.0, le=1.0e9, description="actuator slew-rate limit (V/s)")
    enable_line: int | None = Field(0, ge=0, le=63, description="digital line enabling the amplifier; None = none")
    enable_active_high: bool = Field(True, description="the line level that enables the amplifier")

    @model_validator(mode="after")
    def _range(self) -> "AmplifierConfig":
        if not self.v_min_v < self.v_max_v:
            raise ValueError(f"v_min_v={self.v_min_v} must be below v_max_v={self.v_max_v}")
        return self


class DacConfig(BaseModel):
    """The DAC channel that drives the amplifier's input."""

    model_config = _STRICT
    channel: int = Field(0, ge=0, le=63)
    min_v: float = Field(-10.0, ge=-100.0, lt=0.0, description="lowest DAC output (V)")
    max_v: float = Field(10.0, gt=0.0, le=100.0, description="highest DAC output (V)")


class AdcConfig(BaseModel):
    """The ADC channel that reads the sensor's analog output."""

    model_config = _STRICT
    channel: int = Field(0, ge=0, le=63)
    min_v: float = Field(-10.5, ge=-100.0, lt=0.0, description="lowest ADC input (V); at or below = saturated")
    max_v: float = Field(10.5, gt=0.0, le=100.0, description="highest ADC input (V); at or above = saturated")


class SensorConfig(BaseModel):
    """Laser displacement sensor: ``deflection_um = offset_um + um_per_v * volts``."""

    model_config = _STRICT
    um_per_v: float = Field(10.0, description="scale (um/V), nonzero; negative if the sensor faces the other way")
    offset_um: float = Field(0.0, ge=-1.0e4, le=1.0e4, description="deflection at 0 V (um)")
    range_min_um: float = Field(-95.0, ge=-1.0e4, le=1.0e4, description="lowest valid deflection (um)")
    range_max_um: float = Field(95.0, ge=-1.0e4, le=1.0e4, description="highest valid deflection (um)")
    error_level_v: float | None = Field(10.0, description="output voltage on target loss (V); None = none")
    error_tolerance_v: float = Field(0.1, gt=0.0, le=1.0, description="half-width of the error band (V)")

    @model_validator(mode="after")
    def _consistent(self) -> "SensorConfig":
        if not math.isfinite(self.um_per_v) or abs(self.um_per_v) < 1e-6 or abs(self.um_per_v) > 1e6:
            raise ValueError(f"um_per_v={self.um_per_v} must be finite with 1e-6 <= |um_per_v| <= 1e6")
        if not self.range_min_um < self.range_max_um:
            raise ValueError(f"range_min_um={self.range_min_um} must be below range_max_um={self.range_max_um}")
        if self.error_level_v is not None:
            lo, hi = sorted(self.volts_range())
            e, tol = self.error_level_v, self.error_tolerance_v
            if lo - tol < e < hi + tol:
                raise ValueError(
                    f"error_level_v={e} (+-{tol} V) overlaps the sensor's valid output [{lo:.4g}, {hi:.4g}] V; "
                    "the error level must lie outside the measuring range"
                )
        return self

    def volts_range(self) -> tuple[float, float]:
        """Sensor output voltages at ``range_min_um`` and ``range_max_um``."""
        return ((self.range_min_um - self.offset_um) / self.um_per_v,
                (self.range_max_um - self.offset_um) / self.um_per_v)


class DSpaceConfig(BaseModel):
    """Options of the ``dspace`` driver."""

    model_config = _STRICT
    board: str = Field("sim", description='"sim" (LoopbackBoard) or "package.module:factory"')
    board_options: dict[str, Any] = Field(default_factory=dict, description="passed to the board factory")
    amplifier: AmplifierConfig = AmplifierConfig()
    dac: DacConfig = DacConfig()
    adc: AdcConfig = AdcConfig()
    sensor: SensorConfig = SensorConfig()

    @model_validator(mode="after")
    def _fits(self) -> "DSpaceConfig":
        amp, dac = self.amplifier, self.dac
        for name, v, lim in (("v_min_v", amp.v_min_v, dac.min_v), ("v_max_v", amp.v_max_v, dac.max_v)):
            need = v / amp.gain_v_per_v
            if abs(need) > abs(lim) * (1 + 1e-12):
                raise ValueError(
                    f"amplifier.{name}={v} V needs {need:.4g} V at the DAC with gain_v_per_v={amp.gain_v_per_v}, "
                    f"beyond dac range [{dac.min_v}, {dac.max_v}] V; raise the gain or narrow the range"
                )
        lo, hi = sorted(self.sensor.volts_range())
        if lo <= self.adc.min_v or hi >= self.adc.max_v:
            raise ValueError(
                f"sensor range [{self.sensor.range_min_um}, {self.sensor.range_max_um}] um maps to "
                f"[{lo:.4g}, {hi:.4g}] V, not inside the adc range ({self.adc.min_v}, {self.adc.max_v}) V"
            )
        e = self.sensor.error_level_v
        if e is not None and not self.adc.min_v < e < self.adc.max_v:
            raise ValueError(
                f"sensor.error_level_v={e} V is outside the adc range ({self.adc.min_v}, {self.adc.max_v}) V, "
                "so target loss would read as saturation"
            )
        if self.board != "sim" and ":" not in self.board:
            raise ValueError(f'board={self.board!r} must be "sim" or an import path "package.module:factory"')
        return self


class LoopbackOptions(BaseModel):
    """``board_options`` of ``board = "sim"``: the simulated rig behind the board.

    The truth values default to the driver's nominal config; set them to model a
    miscalibrated amplifier or sensor.
    """

    model_config = _STRICT
    plant: dict[str, Any] = Field(default_factory=dict, description="options of the sim driver")
    dac_bits: int = Field(16, ge=0, le=24, description="DAC resolution; 0 = ideal")
    adc_bits: int = Field(16, ge=0, le=24, description="ADC resolution; 0 = ideal")
    amplifier_gain_v_per_v: float | None = Field(None, gt=0.0, description="true amplifier gain")
    sensor_um_per_v: float | None = Field(None, description="true sensor scale (um/V)")
    sensor_offset_um: float | None = Field(None, description="true sensor offset (um)")


# --------------------------------------------------------------------------- kernels


def _actuator_to_dac_py(u, state, v_min, v_max, dv_max, inv_gain, dac_min, dac_max, out):
    """Clamp actuator volts to the amplifier range and slew, then scale to DAC volts.

    Parameters
    ----------
    u : ndarray (n,)
        Requested actuator voltage (V), finite.
    state : ndarray (1,)
        Last actuator voltage output (V), updated in place.
    v_min, v_max : float
        Amplifier output range (V).
    dv_max : float
        Largest change per sample (V), ``slew_v_per_s / sample_rate_hz``.
    inv_gain : float
        DAC volts per actuator volt.
    dac_min, dac_max : float
        DAC range (V).
    out : ndarray (n,)
        DAC voltages (V).

    Returns
    -------
    (int, int)
        Samples clamped to the range, samples slew limited.
    """
    last = state[0]
    n_clamped = 0
    n_slew = 0
    for k in range(u.shape[0]):
        v = u[k]
        if v > v_max:
            v = v_max
            n_clamped += 1
        elif v < v_min:
            v = v_min
            n_clamped += 1
        dv = v - last
        if dv > dv_max:
            v = last + dv_max
            n_slew += 1
        elif dv < -dv_max:
            v = last - dv_max
            n_slew += 1
        last = v
        d = v * inv_gain
        if d > dac_max:
            d = dac_max
        elif d < dac_min:
            d = dac_min
        out[k] = d
    state[0] = last
    return n_clamped, n_slew


def _adc_to_um_py(volts, um_per_v, offset_um, adc_min, adc_max, err_level, err_tol, r_min, r_max, out):
    """Sensor volts to deflection (um); NaN at the error level, at the ADC rails, out of range.

    Parameters
    ----------
    volts : ndarray (n,)
        ADC input voltages (V).
    um_per_v, offset_um : float
        ``deflection_um = offset_um + um_per_v * volts``.
    adc_min, adc_max : float
        ADC rails (V); a sample at or beyond a rail is saturated.
    err_level, err_tol : float
        The sensor's target-lost voltage and the band half-width (V); ``err_tol = 0`` disables it.
    r_min, r_max : float
        Valid deflection range (um).
    out : ndarray (n,)
        Deflection (um), NaN where invalid.

    Returns
    -------
    (int, int, int)
        Samples at the error level, saturated, out of the sensor range.
    """
    n_err = 0
    n_sat = 0
    n_out = 0
    for k in range(volts.shape[0]):
        v = volts[k]
        if err_tol > 0.0 and abs(v - err_level) <= err_tol:
            out[k] = math.nan
            n_err += 1
        elif not (adc_min < v < adc_max):  # also catches NaN
            out[k] = math.nan
            n_sat += 1
        else:
            y = offset_um + um_per_v * v
            if r_min <= y <= r_max:
                out[k] = y
            else:
                out[k] = math.nan
                n_out += 1
    return n_err, n_sat, n_out


actuator_to_dac_kernel = njit(cache=True)(_actuator_to_dac_py)
adc_to_um_kernel = njit(cache=True)(_adc_to_um_py)


# --------------------------------------------------------------------------- driver


class DSpaceDriver:
    """Driver over a :class:`Board`: scaling, limits and the amplifier enable line.

    Parameters
    ----------
    board : Board
        The raw I/O board.
    config : DSpaceConfig
        Channel map and scaling.
    """

    name = "dspace"

    def __init__(self, board: Board, config: DSpaceConfig) -> None:
        if not isinstance(board, Board):
            raise ConfigError(
                f"board: {type(board).__name__} does not implement the Board protocol "
                "(self_clocked, open, close, write_dac, read_adc, set_digital)"
            )
        self._board = board
        self._config = config
        self.self_clocked = bool(board.self_clocked)
        self._state = np.zeros(1)
        self._dac = np.empty(0)
        self._adc = np.empty(0)
        self._open = False
        self._enabled = False
        self._dv_max = 0.0
        self._next_sample: int | None = None
        self._counts = dict.fromkeys(
            ("blocks", "clamped_samples", "slew_limited_samples", "sensor_error_samples",
             "adc_saturated_samples", "out_of_range_samples", "sample_discontinuities"), 0)

    @property
    def config(self) -> DSpaceConfig:
        """The validated options."""
        return self._config

    @property
    def board(self) -> Board:
        """The raw board."""
        return self._board

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Open the board at this rate and enable the amplifier (its output starts at 0 V)."""
        fs = float(sample_rate_hz)
        if not (math.isfinite(fs) and fs > 0.0):
            raise DriverError(f"dspace.open: sample_rate_hz={sample_rate_hz!r} must be finite and > 0")
        if int(block_size) < 1:
            raise DriverError(f"dspace.open: block_size={block_size!r} must be >= 1 sample")
        if self._open:
            self.close()
        self._board.open(fs, int(block_size))
        self._dac = np.zeros(int(block_size))
        self._adc = np.zeros(int(block_size))
        self._state[0] = 0.0
        self._dv_max = self._config.amplifier.slew_v_per_s / fs
        self._next_sample = None
        for k in self._counts:
            self._counts[k] = 0
        self._open = True
        self._set_enable(True)

    def close(self) -> None:
        """Disable the amplifier and close the board (which leaves its DAC at 0 V)."""
        if not self._open:
            return
        self._open = False
        try:
            self._set_enable(False)
        finally:
            self._board.close()

    def _set_enable(self, on: bool) -> None:
        amp = self._config.amplifier
        if amp.enable_line is not None:
            self._board.set_digital(amp.enable_line, on == amp.enable_active_high)
        self._enabled = on

    def _buffers(self, n: int) -> None:
        if n > self._dac.shape[0]:
            self._dac = np.zeros(n)
            self._adc = np.zeros(n)

    def write_block(self, first_sample: int, voltage_v: np.ndarray) -> None:
        """Clamp and slew-limit the actuator voltages, scale them, write the DAC block."""
        if not self._open:
            raise DriverError("dspace.write_block: driver is not open (call open() first)")
        n = voltage_v.shape[0]
        if voltage_v.ndim != 1 or n == 0:
            raise DriverError(f"dspace.write_block: voltage_v must be 1-D and non-empty, got shape {voltage_v.shape}")
        if not np.isfinite(voltage_v).all():
            bad = int(np.flatnonzero(~np.isfinite(voltage_v))[0])
            raise DriverError(f"dspace.write_block: voltage_v[{bad}]={float(voltage_v[bad])!r} at sample "
                              f"{first_sample + bad} is not finite; block not written")
        if self._next_sample is not None and first_sample != self._next_sample:
            self._counts["sample_discontinuities"] += 1
        self._next_sample = first_sample + n
        self._buffers(n)
        cfg = self._config
        amp = cfg.amplifier
        dac = self._dac[:n]
        n_clamped, n_slew = actuator_to_dac_kernel(
            np.ascontiguousarray(voltage_v, dtype=np.float64), self._state, amp.v_min_v, amp.v_max_v,
            self._dv_max, 1.0 / amp.gain_v_per_v, cfg.dac.min_v, cfg.dac.max_v, dac)
        self._counts["clamped_samples"] += n_clamped
        self._counts["slew_limited_samples"] += n_slew
        self._board.write_dac(cfg.dac.channel, dac)

    def read_block(self, first_sample: int, out: np.ndarray) -> None:
        """Read the ADC block and convert it to deflection (um), NaN where the sensor is invalid."""
        if not self._open:
            raise DriverError("dspace.read_block: driver is not open (call open() first)")
        n = out.shape[0]
        self._buffers(n)
        cfg = self._config
        se = cfg.sensor
        raw = self._adc[:n]
        self._board.read_adc(cfg.adc.channel, raw)
        err_level = se.error_level_v if se.error_level_v is not None else 0.0
        err_tol = se.error_tolerance_v if se.error_level_v is not None else 0.0
        n_err, n_sat, n_out = adc_to_um_kernel(raw, se.um_per_v, se.offset_um, cfg.adc.min_v, cfg.adc.max_v,
                                               err_level, err_tol, se.range_min_um, se.range_max_um, out)
        self._counts["blocks"] += 1
        self._counts["sensor_error_samples"] += n_err
        self._counts["adc_saturated_samples"] += n_sat
        self._counts["out_of_range_samples"] += n_out

    def health(self) -> DriverHealth:
        """Counters since open; ``ok`` is False only while the driver is closed."""
        details = dict(self._counts, enabled=self._enabled, board=type(self._board).__name__)
        if not self._open:
            return DriverHealth(ok=False, message="dspace driver is closed", details=details)
        return DriverHealth(ok=True, message="amplifier enabled" if self._enabled else "open", details=details)


# --------------------------------------------------------------------------- loopback board


def _quantize(x: np.ndarray, lo: float, hi: float, bits: int) -> None:
    """Round ``x`` in place to a ``bits``-bit converter's codes over ``[lo, hi)`` (0 bits: clip only).

    Codes are ``lo + c * lsb`` with ``lsb = (hi - lo) / 2**bits`` and ``c`` in
    ``0 .. 2**bits - 1``, so a symmetric range represents 0 V exactly and tops out
    one LSB below ``hi``, as a two's-complement converter does.
    """
    if bits == 0:
        np.clip(x, lo, hi, out=x)
        return
    lsb = (hi - lo) / 2**bits
    np.subtract(x, lo, out=x)
    np.multiply(x, 1.0 / lsb, out=x)
    np.rint(x, out=x)
    np.clip(x, 0.0, 2**bits - 1, out=x)
    np.multiply(x, lsb, out=x)
    np.add(x, lo, out=x)


class LoopbackBoard:
    """A board wired to the simulated cantilever (the ``sim`` driver).

    DAC volts (quantised) -> amplifier gain, 0 V while the enable line is inactive
    -> simulated cantilever -> deflection (um) -> sensor volts (the error level
    when the simulated sensor loses the target) -> ADC (quantised, clipped to its
    rails).

    Parameters
    ----------
    config : DSpaceConfig
        The driver's config: channel map, ranges, nominal gain and sensor scale.
    options : LoopbackOptions
        The simulated rig: sim driver options, converter resolutions, true gains.
    """

    self_clocked = False

    def __init__(self, config: DSpaceConfig, options: LoopbackOptions) -> None:
        from piezo_hil.edges.driver import load_driver

        self._config = config
        self._options = options
        self._plant = load_driver("sim", dict(options.plant))
        amp, se = config.amplifier, config.sensor
        self._gain = options.amplifier_gain_v_per_v or amp.gain_v_per_v
        self._um_per_v = options.sensor_um_per_v or se.um_per_v
        self._offset_um = se.offset_um if options.sensor_offset_um is None else options.sensor_offset_um
        self._enable_line = amp.enable_line
        self._enable_level = amp.enable_active_high
        self._lines: dict[int, bool] = {}
        self._sample = 0
        self._pending: np.ndarray | None = None
        self._u = np.empty(0)
        self._y = np.empty(0)
        self._is_open = False

    @property
    def plant(self):
        """The simulated cantilever driver behind the board."""
        return self._plant

    @property
    def amplifier_enabled(self) -> bool:
        """Whether the enable line is at its active level."""
        if self._enable_line is None:
            return True
        return self._lines.get(self._enable_line, False) == self._enable_level

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Open the simulated plant at this rate; digital lines low, DAC at 0 V."""
        self._plant.open(sample_rate_hz, block_size)
        self._lines.clear()
        self._sample = 0
        self._pending = None
        self._u = np.zeros(block_size)
        self._y = np.zeros(block_size)
        self._is_open = True

    def close(self) -> None:
        """Close the simulated plant."""
        if self._is_open:
            self._is_open = False
            self._plant.close()

    def set_digital(self, line: int, value: bool) -> None:
        """Set a digital line; only the amplifier's enable line is wired."""
        self._lines[int(line)] = bool(value)

    def write_dac(self, channel: int, volts: np.ndarray) -> None:
        """Drive the plant with one block: quantised DAC volts times the amplifier gain."""
        if not self._is_open:
            raise DriverError("loopback board: write_dac before open()")
        if channel != self._config.dac.channel:
            raise DriverError(f"loopback board: DAC channel {channel} is not wired "
                              f"(the amplifier is on channel {self._config.dac.channel})")
        n = volts.shape[0]
        if n > self._u.shape[0]:
            self._u = np.zeros(n)
            self._y = np.zeros(n)
        u = self._u[:n]
        u[:] = volts
        _quantize(u, self._config.dac.min_v, self._config.dac.max_v, self._options.dac_bits)
        if self.amplifier_enabled:
            u *= self._gain
        else:
            u[:] = 0.0
        y = self._y[:n]
        self._plant.write_block(self._sample, u)
        self._plant.read_block(self._sample, y)
        self._sample += n
        self._pending = y

    def read_adc(self, channel: int, out: np.ndarray) -> None:
        """The sensor's volts for the block last written, quantised by the ADC."""
        if channel != self._config.adc.channel:
            raise DriverError(f"loopback board: ADC channel {channel} is not wired "
                              f"(the sensor is on channel {self._config.adc.channel})")
        y = self._pending
        if y is None:
            raise DriverError("loopback board: read_adc without a preceding write_dac for the block")
        if y.shape[0] != out.shape[0]:
            raise DriverError(f"loopback board: read_adc of {out.shape[0]} samples, the block written has {y.shape[0]}")
        np.subtract(y, self._offset_um, out=out)
        np.multiply(out, 1.0 / self._um_per_v, out=out)
        err = self._config.sensor.error_level_v
        lost = np.isnan(out)
        if lost.any():
            out[lost] = err if err is not None else self._config.adc.max_v
        _quantize(out, self._config.adc.min_v, self._config.adc.max_v, self._options.adc_bits)
        self._pending = None


# --------------------------------------------------------------------------- factory


def _load_board(config: DSpaceConfig) -> Board:
    if config.board == "sim":
        try:
            opts = LoopbackOptions.model_validate(config.board_options)
        except ValidationError as exc:
            raise ConfigError(validation_message(exc, "dspace.board_options", whole_inputs=True)) from None
        return LoopbackBoard(config, opts)
    module_name, _, attr = config.board.partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"dspace.board: cannot import {config.board!r} ({exc})") from None
    try:
        board = factory(dict(config.board_options))
    except (ConfigError, DriverError):
        raise
    except Exception as exc:  # a lab's factory: report whatever it raised as a config error
        raise ConfigError(f"dspace.board: {config.board!r} failed with board_options="
                          f"{config.board_options!r}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(board, Board):
        raise ConfigError(
            f"dspace.board: {config.board!r} returned a {type(board).__name__}, which does not implement "
            "the Board protocol (self_clocked, open, close, write_dac, read_adc, set_digital)"
        )
    return board


def create(options: dict[str, Any]) -> DSpaceDriver:
    """Entry point ``dspace``: validate the options and build the driver and its board.

    Raises
    ------
    ConfigError
        On an unknown key, a value out of bounds, or an inconsistent channel map or scaling.
    """
    try:
        config = DSpaceConfig.model_validate(dict(options))
    except ValidationError as exc:
        raise ConfigError(validation_message(exc, "dspace", whole_inputs=True)) from None
    return DSpaceDriver(_load_board(config), config)
