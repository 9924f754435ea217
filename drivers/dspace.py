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
from pydantic import ValidationError

from drivers._dspace_config import (
    AdcConfig,
    AmplifierConfig,
    DacConfig,
    DSpaceConfig,
    LoopbackOptions,
    SensorConfig,
)
from drivers._dspace_loopback import LoopbackBoard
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
