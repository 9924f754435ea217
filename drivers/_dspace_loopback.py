"""The ``dspace`` driver's loopback board: the DAC and ADC wired to the simulated cantilever.

Selected by ``board = "sim"`` (see :mod:`drivers.dspace`), so the whole dspace path runs
without hardware.
"""

from __future__ import annotations

import numpy as np

from drivers._dspace_config import DSpaceConfig, LoopbackOptions
from piezo_hil.errors import DriverError

__all__ = ["LoopbackBoard"]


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
