"""The per-sample status bits (one uint8 ``flags`` a sample), defined once.

The stages set them (the limiter, the reference generator), the loop adds the rest, and
telemetry and the run files carry them (:mod:`piezo_hil.telemetry` re-exports every name).
No imports: every layer may use this module.
"""

__all__ = ["FLAG_ARMED", "FLAG_VOLTAGE_CLAMPED", "FLAG_SLEW_LIMITED", "FLAG_REFERENCE_LIMITED", "FLAG_SENSOR_INVALID",
           "FLAG_FAULT", "FLAG_RAMPING", "FLAG_LATE", "FLAG_NAMES"]

FLAG_ARMED = 1 << 0
"""The output stage is armed: the loop drives the actuator."""
FLAG_VOLTAGE_CLAMPED = 1 << 1
"""The commanded voltage hit ``v_min`` / ``v_max`` and was clamped."""
FLAG_SLEW_LIMITED = 1 << 2
"""The voltage step was limited by the slew-rate limit."""
FLAG_REFERENCE_LIMITED = 1 << 3
"""The reference left the identified range of the model and was clipped."""
FLAG_SENSOR_INVALID = 1 << 4
"""The deflection sensor gave no valid value (``deflection_um`` is nan)."""
FLAG_FAULT = 1 << 5
"""The loop is faulted: the output is held at 0 V until the fault is cleared."""
FLAG_RAMPING = 1 << 6
"""The output is ramping (arming, disarming or a bumpless transition)."""
FLAG_LATE = 1 << 7
"""The block containing this sample missed its deadline (software pacing)."""

FLAG_NAMES: dict[int, str] = {
    FLAG_ARMED: "armed",
    FLAG_VOLTAGE_CLAMPED: "voltage_clamped",
    FLAG_SLEW_LIMITED: "slew_limited",
    FLAG_REFERENCE_LIMITED: "reference_limited",
    FLAG_SENSOR_INVALID: "sensor_invalid",
    FLAG_FAULT: "fault",
    FLAG_RAMPING: "ramping",
    FLAG_LATE: "late",
}
"""Bit value -> name of every flag bit (all eight bits are assigned)."""
