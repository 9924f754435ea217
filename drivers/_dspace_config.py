"""The ``dspace`` driver's options: amplifier, converters, sensor scaling, channel map, board.

Validated once by :func:`drivers.dspace.create` (pydantic, frozen); see :mod:`drivers.dspace`
for an example table.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["AmplifierConfig", "DacConfig", "AdcConfig", "SensorConfig", "DSpaceConfig", "LoopbackOptions"]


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
