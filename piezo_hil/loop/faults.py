"""Where the loop's faults come from: the sensor check, overruns, internal errors, driver health, nan.

The sensor check is a numba kernel (:mod:`piezo_hil.stages.sensor`); :class:`SensorCheck`
owns its state and its bounds (``sensor.*`` and the deflection envelope of the model in
use) and words a fault the way it is published and recorded. The functions below turn the
other sources into a fault (:func:`piezo_hil.loop.ramp.fault_now`, the state
machine's one entry to the fault state) or an event; all run on the loop thread.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from piezo_hil.edges import telemetry as T
from piezo_hil.stages.chain import undo_block
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.stages.sensor import sensor_kernel
from piezo_hil.loop import ramp
from piezo_hil.loop.stats import driver_health

if TYPE_CHECKING:
    from piezo_hil.loop.core import ControlLoop

__all__ = ["SensorCheck", "non_finite", "overrun", "internal_error", "poll_health"]

log = logging.getLogger("piezo_hil.loop")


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


# ---------------------------------------------------------------------------- the loop's fault sources


def non_finite(loop: ControlLoop, k: int, i: int, rows: tuple) -> None:
    """A stage produced nan or inf at sample ``k + i``: fault, the ramp to 0 V starts at ``k``.

    The block is taken back before anything is written (limiter and tracker as before
    it), so the caller recomputes it as the first block of the ramp.
    """
    ref, shaped, volt = rows[0], rows[1], rows[2]
    vcmd = loop._comp.last_vcmd(i)
    signal, value = next((name, float(x)) for name, x in (("shaped reference", shaped[i]),
                          ("commanded voltage", vcmd), ("voltage", volt[i])) if not math.isfinite(x))
    undo_block(loop._comp.limiter, loop._comp.tracker, loop._comp.scratch)
    shaped[:] = ref  # what the ramp holds (the shaper's output is not to be trusted)
    ramp.fault_now(loop, k, "non_finite", f"{signal} = {value} at sample {k + i} (reference {float(ref[i])} um, "
                    f"shaper {loop._comp.shaper_stage.shaper.name!r}); the output ramps to 0 V from sample {k}", k)


def overrun(loop: ControlLoop, k: int, lateness: float, now: float) -> None:
    """Block ``k`` started ``lateness`` s late, beyond ``overrun.buffer_ms``: resynchronise, then
    fault (``overrun.action = "fault"`` while the output is live) or record an event."""
    lost, text = loop._pacing.resync(k, lateness, now)
    loop._count.lost += lost
    if loop._pacing.overrun_faults and (loop._armed or loop._ramping):
        ramp.fault_now(loop, k, "overrun", text, k)
    else:
        loop._event(k, "overrun", detail=text, lost_samples=lost)


def internal_error(loop: ControlLoop, err: Exception) -> None:
    """A bug raised ``err`` in the loop (called while it is handled): fault, count, never die."""
    loop._count.internal_errors += 1
    if loop._count.internal_errors <= 3:
        log.exception("internal error at sample %d", loop._sample)
    if loop._written > loop._sample:  # the block went out but was not published
        loop._count.lost += loop._written - loop._sample
        loop._sample = loop._written
    try:
        ramp.fault_now(loop, loop._sample, "internal", f"{type(err).__name__}: {err}", loop._sample)
    except Exception:
        pass
    if loop._count.internal_errors > 100:
        time.sleep(loop._block_s)  # do not spin on a persistent bug


def poll_health(loop: ControlLoop) -> None:
    """Ask the driver how it is; an unhealthy driver faults the loop."""
    try:
        loop._driver_health = driver_health(loop.driver)
    except Exception as err:
        loop._driver_health = {"ok": False, "message": f"health() raised {type(err).__name__}: {err}", "details": {}}
    if not loop._driver_health["ok"] and loop.state != "fault":
        ramp.fault_now(loop, loop._sample, "driver", f"driver health: {loop._driver_health['message']}",
                        loop._sample)
