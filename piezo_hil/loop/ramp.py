"""The loop's state machine off the block cycle: the fault state, the ramp to 0 V, runs cut by it.

:func:`fault_now` is the one entry to the fault state (the sources are in
:mod:`piezo_hil.loop.faults`); an armed output then ramps linearly to 0 V over
``safety.ramp_ms`` (:func:`start_ramp`), through the limiter, and :func:`end_ramp` closes
the run when it is done. All run on the loop thread, between or inside blocks.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from piezo_hil.loop.runs import PreparedRun
from piezo_hil.loop.stats import shaper_info

if TYPE_CHECKING:
    from piezo_hil.loop.core import ControlLoop

__all__ = ["fault_now", "start_ramp", "end_ramp", "begin_shutdown", "run_failed", "close_run", "open_run"]


def fault_now(loop: ControlLoop, k: int, kind: str, cause: str, ramp_from: int) -> None:
    """Enter the fault state (detected at sample ``k``); the ramp covers ``ramp_from`` on."""
    loop._count.faults += 1
    if loop.state == "fault":
        return  # already ramping down or waiting: the first cause stands
    if loop._batch.blocks:  # before the state changes, so the fault reaches the sink right after it
        loop._flush()
        if loop.state == "fault":  # handing the batch on failed: that fault came first
            return
    fault = {"kind": kind, "cause": cause, "sample": k, "state": loop.state, "time": time.time(),
             "voltage_v": loop._comp.limiter.last_v}
    loop._publish_now = True
    was_armed = loop._armed
    loop.state = "fault"
    loop._fault = loop._last_fault = fault
    if was_armed:
        start_ramp(loop, ramp_from)
    loop._safe_sink(loop.sink.on_fault, fault)


def start_ramp(loop: ControlLoop, start: int) -> None:
    """Leave the chain: from sample ``start`` the output ramps from its voltage to 0 V."""
    comp = loop._comp
    loop._armed = False
    comp.active = None
    comp.hold_ref = comp.refgen.last_um
    shaped = float(loop._cur[1][-1])
    comp.hold_shaped = shaped if math.isfinite(shaped) else comp.hold_ref
    loop._ramp_v0 = comp.limiter.last_v
    loop._ramp_start = start
    loop._ramping = True


def end_ramp(loop: ControlLoop, sample: int) -> None:
    """The ramp reached 0 V at ``sample``: the run it ended closes."""
    comp = loop._comp
    loop._ramping = False
    loop._publish_now = True
    comp.hold_ref = comp.hold_shaped = comp.rest_reference()
    loop._event(sample, "ramp_end", voltage_v=comp.limiter.last_v)
    close_run(loop, "fault" if loop.state == "fault" else ("shutdown" if loop._stop_requested else "disarm"))


def begin_shutdown(loop: ControlLoop) -> None:
    """A stop was asked for: an armed output ramps to 0 V before :meth:`ControlLoop.run` returns."""
    if loop._armed:
        loop.state = "disarmed"
        start_ramp(loop, loop._sample)
        loop._event(loop._sample, "shutdown", reason=loop._stop_reason)


def run_failed(loop: ControlLoop, k: int, err: Exception, ramp_from: int) -> None:
    """Recording broke: no run goes unrecorded, so the output ramps down."""
    fault_now(loop, k, "recording", str(err), ramp_from)
    close_run(loop, "recording error")


def close_run(loop: ControlLoop, reason: str) -> None:
    """Close the current run (if any) after the samples before now."""
    loop._flush()
    loop._runs.close(loop._sample - 1, reason, loop.stats)


def open_run(loop: ControlLoop, label: str, k: int, prepared: PreparedRun | None = None) -> str:
    """Open a run at sample ``k``; its first event holds the settings in force. Returns its path."""
    loop._flush()  # the samples before the run go to no run
    path = loop._runs.open(label, k, loop._comp.model, prepared)
    # The settings in force when the run opens, so a run cut by run_start is analysable alone.
    stage = loop._comp.shaper_stage
    loop._event(k, "run_open", label=label, shaper=shaper_info(stage.shaper, stage),
                hysteresis_compensation=loop._comp.hyst, chain=loop._comp.chain)
    return path
