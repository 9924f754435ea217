"""The loop's counters and the dicts it publishes: ``stats`` (in status and runs) and ``status``.

The keys and their order are the published format (status, the runs' stats records): they
change only with the docs.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.numerics.shaping import DesignedShaper, Shaper
from piezo_hil.stages import ShaperStage
from piezo_hil.loop.pacing import Pacing

if TYPE_CHECKING:
    from piezo_hil.loop.core import ControlLoop

__all__ = ["LoopCounters", "shaper_info", "model_info", "driver_health", "loop_status"]


class LoopCounters:
    """What went wrong how often, and the worst I/O time (loop thread only)."""

    __slots__ = ("lost", "io_max_s", "driver_errors", "sink_errors", "internal_errors", "faults", "started_at")

    def __init__(self) -> None:
        self.lost = 0
        self.io_max_s = 0.0
        self.driver_errors = 0
        self.sink_errors = 0
        self.internal_errors = 0
        self.faults = 0
        self.started_at = 0.0

    def stats(self, sample: int, n: int, pacing: Pacing, sensor_invalid: int, commands: dict[str, Any]) -> dict[str, Any]:
        """The loop statistics (see :meth:`piezo_hil.loop.ControlLoop.stats`)."""
        blocks = max(1, pacing.blocks)
        elapsed = time.monotonic() - self.started_at if self.started_at else 0.0
        paced = pacing.mode != "none"
        return {
            "sample": sample,
            "blocks": pacing.blocks,
            "pacing": pacing.mode,
            "elapsed_s": elapsed,
            "samples_per_s": (pacing.blocks * n / elapsed) if elapsed > 0 else None,
            "late_blocks": pacing.late_blocks,
            "worst_lateness_us": pacing.worst_late_s * 1e6 if paced else None,
            "lateness_us": pacing.percentiles_us() if paced else None,
            "lost_samples": self.lost,
            "repeated_samples": 0,
            "overruns": pacing.overruns,
            "work_us_mean": pacing.work_sum_s / blocks * 1e6,
            "work_us_max": pacing.work_max_s * 1e6,
            "io_us_max": self.io_max_s * 1e6,
            "driver_errors": self.driver_errors,
            "sink_errors": self.sink_errors,
            "internal_errors": self.internal_errors,
            "faults": self.faults,
            "sensor_invalid_samples": sensor_invalid,
            "commands": commands,
        }


def shaper_info(s: Shaper, stage: ShaperStage | None = None) -> dict[str, Any]:
    """A shaper as published (status, events, replies)."""
    info: dict[str, Any] = {"name": s.name, "impulses": s.impulses, "omega_n_rad_s": s.omega_n, "zeta": s.zeta,
                            "duration_s": s.duration}
    if stage is not None:
        info["delay_samples"] = int(stage.delays[-1])
    if isinstance(s, DesignedShaper):  # an optimised design: what it was designed for and achieves
        info["design"] = s.report()
    return info


def model_info(m: CompensationModel, path: str | None) -> dict[str, Any]:
    """A compensation model as published (status, the ``reload_model`` reply)."""
    return {
        "path": path,
        "operators": int(m.pi.n_operators),
        "input_range_v": list(m.input_range_v),
        "output_range_um": list(m.output_range_um),
        "gain_um_per_v": float(m.gain_um_per_v),
        "omega_n_rad_s": float(m.dynamics.omega_n),
        "zeta": float(m.dynamics.zeta),
        "provenance": m.provenance,
    }


def driver_health(driver) -> dict[str, Any]:
    """``driver.health()`` as published (it may raise: the caller decides what that means)."""
    h = driver.health()
    return {"ok": bool(h.ok), "message": str(h.message), "details": dict(h.details)}


def loop_status(loop: ControlLoop) -> dict[str, Any]:
    """The daemon's state (see :meth:`piezo_hil.loop.ControlLoop.status`)."""
    lim = loop.limiter
    refgen = loop._comp.refgen
    stage = loop._comp.shaper_stage
    model_dir = loop._model_folder.dir
    return {
        "rig": loop.config.rig,
        "state": loop.state,
        "ramping": loop._ramping,
        "sample": loop.sample,
        "sample_rate_hz": loop.config.sample_rate_hz,
        "block_size": loop.config.block_size,
        "time": time.time(),
        "shaper": shaper_info(stage.shaper, stage),
        "hysteresis_compensation": loop._comp.hyst,
        "chain": {"name": loop._comp.chain, "stages": list(loop._comp.compensator().stages)},
        "model": model_info(loop.model, loop._comp.model_path),
        "reference": {**refgen.program.description, "start_sample": refgen.start_sample,
                      "value_um": float(refgen.last_um)},
        "output_v": lim.last_v,
        "limits": {"v_min": lim.v_min, "v_max": lim.v_max, "slew_v_per_s": lim.slew_v_per_s,
                   "reference_range_um": list(refgen.range_um),
                   "model_dir": None if model_dir is None else str(model_dir)},
        "fault": loop._fault,
        "last_fault": loop._last_fault,
        "run": dict(loop._runs.current) if loop._runs.current else None,
        "driver": {"name": getattr(loop.driver, "name", type(loop.driver).__name__), **loop._driver_health},
        "loop": loop.stats(),
        **_sink_status(loop.sink),
    }


def _sink_status(sink) -> dict[str, Any]:
    try:
        return dict(sink.status_fields())
    except Exception as err:
        return {"sink_status_error": f"{type(err).__name__}: {err}"}
