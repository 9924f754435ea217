"""The loop's sensor supervision: the per-block check and the texts of the faults it raises.

The check itself is a numba kernel (:mod:`piezo_hil.stages.sensor`); this class owns its
state and its bounds (``sensor.*`` and the deflection envelope of the model in use), and
words a fault the way it is published and recorded.
"""

from __future__ import annotations

import math

import numpy as np

from .. import telemetry as T
from ..config import DaemonConfig
from ..stages.sensor import sensor_kernel

__all__ = ["SensorCheck"]


class SensorCheck:
    """Invalid, stuck and out-of-envelope deflection samples over the blocks (loop thread).

    Parameters
    ----------
    config : DaemonConfig
        ``sensor`` is read.
    """

    def __init__(self, config: DaemonConfig) -> None:
        sc = config.sensor
        self._config = sc
        self.state = np.array([0.0, 0.0, math.nan, 0.0])
        """``[consecutive invalid, consecutive identical, last valid value, total invalid]``."""
        self._lo, self._hi = float(sc.range_um[0]), float(sc.range_um[1])
        self._max_invalid = float(sc.max_invalid_samples)
        self._stuck = float(sc.stuck_samples)
        self.limit_um = math.inf

    def set_envelope(self, output_range_um) -> None:
        """The deflection limit for a model of this output range (``sensor.limit_um`` if set)."""
        lo, hi = float(output_range_um[0]), float(output_range_um[1])
        limit = self._config.limit_um
        self.limit_um = float(2.0 * max(abs(lo), abs(hi)) if limit is None else limit)

    def check(self, deflection: np.ndarray, flags: np.ndarray) -> int:
        """Check one block (invalid samples are flagged); the kernel's code (0: fine)."""
        return sensor_kernel(deflection, self._lo, self._hi, self.limit_um, self._max_invalid, self._stuck,
                             self.state, T.FLAG_SENSOR_INVALID, flags)

    def fault(self, code: int, deflection: np.ndarray, last_sample: int) -> tuple[str, str] | None:
        """``(kind, cause)`` of the fault for the check's ``code`` on a block ending at ``last_sample``."""
        sc = self._config
        if code == 3:
            worst = float(np.max(np.abs(np.where(np.isfinite(deflection), deflection, 0.0))))
            return "deflection_limit", (f"deflection {worst:.4g} um at sample {last_sample} is beyond "
                                        f"sensor.limit_um = {self.limit_um:.4g} um")
        if code == 1:
            return "sensor", (f"{int(self.state[0])} consecutive invalid sensor samples "
                              f"(nan or outside {list(sc.range_um)} um) at sample {last_sample}, "
                              f"more than sensor.max_invalid_samples = {sc.max_invalid_samples}")
        if code == 2:
            return "sensor", (f"sensor stuck: {int(self.state[1]) + 1} identical samples at "
                              f"sample {last_sample} (sensor.stuck_samples = {sc.stuck_samples})")
        return None

    def arm_refusal(self) -> str | None:
        """Why ``arm`` is refused now (the last samples are invalid), or None."""
        if self.state[0] > 0:
            return (f"refused: the sensor's last {int(self.state[0])} samples are invalid "
                    f"(nan or outside {list(self._config.range_um)} um)")
        return None

    def restart(self) -> None:
        """The loop arms: the stuck count starts again."""
        self.state[1] = 0.0

    @property
    def invalid_total(self) -> int:
        """Invalid samples since the start."""
        return int(self.state[3])
