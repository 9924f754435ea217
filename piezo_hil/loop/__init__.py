"""The fixed-rate control loop: blocks of samples through the stages, paced, supervised.

Per block of ``block_size`` samples starting at sample ``k`` (all buffers preallocated,
the stages in one numba call (:mod:`piezo_hil.chain`), no pydantic, no allocation):

    commands due at k  ->  reference generator -> shaper -> PI inverse (or 1/gain)
    -> limiter (range, slew)  ->  driver.write_block(k) -> driver.read_block(k)
    -> sensor check  ->  sink.on_block(k, ...)  (telemetry, recording)

A paced loop hands every block to the sink at once; an unpaced one gathers up to
:data:`~piezo_hil.batch.BATCH_SAMPLES` samples per ``on_block`` call, handed on earlier
before anything else reaches the sink (:mod:`piezo_hil.batch`).

When not armed (disarmed, faulted, or ramping down) the chain is replaced by the ramp
to 0 V, still through the limiter, so the slew limit holds on every path. Arming starts
the chain at the voltage on the actuator; switching the compensation or the shaper while
armed does too, and fades the difference out over ``compensation.transfer_ms``
(:func:`piezo_hil.chain.start_transfer`).

States: ``disarmed`` (0 V), ``armed``, ``fault`` (0 V, waits for ``arm`` or ``disarm``).
A fault (driver error, sensor invalid or stuck beyond the configured count, an overrun
past the buffer, the I/O watchdog, a recording failure, an internal error) ramps the
output linearly to 0 V in ``safety.ramp_ms``, starting at the next block; the fault is
handed to the sink (published and recorded) with its cause.

Commands come from other threads through :meth:`ControlLoop.submit`, which prepares them
off the loop thread (programs, shaper designs, model files), queues them (bounded; the
excess is shed with a counted reason), and blocks until the loop applies them at a block
boundary; the reply's ``sample`` is the first sample they affect. A bad command changes
nothing. Commands apply in the order they arrived (their :meth:`~ControlLoop.ticket`);
``arm`` while the output ramps to 0 V is refused.

``disarm`` is the emergency stop: never shed, never queued behind other commands. It
bypasses the queue (a flag the loop checks at every block boundary and while it sleeps),
is applied at the next boundary whatever waits, and is final: every command that arrived
before it and is not applied yet (queued, or still being prepared) is cancelled with
``{"ok": false, "error": "cancelled by disarm: ...", "cancelled": "disarm"}``.

Timing: a driver with ``self_clocked = True`` paces the loop; otherwise a software clock
releases block ``k`` when its last sample is due, ``t0 + (k + n) / fs`` (sleep, then a
short spin), or nothing waits (``pacing.enabled = false``). Lateness is measured per
block; a block more than one block period late is counted late (flag ``late``); beyond
``overrun.buffer_ms`` the samples not covered in time are counted lost, the clock is
resynchronised, and ``overrun.action`` decides whether that is a fault. Sample indices
stay contiguous: a block the driver refused (a failed write) is redone at the same index
and its samples are counted lost.
"""

from piezo_hil.stages.idle import idle_kernel as _idle_kernel  # noqa: F401
from piezo_hil.stages.idle import idle_kernel_py as _idle_kernel_py  # noqa: F401
from piezo_hil.stages.pi import carry_play_state as _carry_play_state  # noqa: F401
from piezo_hil.stages.sensor import sensor_kernel as _sensor_kernel  # noqa: F401
from piezo_hil.stages.sensor import sensor_kernel_py as _sensor_kernel_py  # noqa: F401
from piezo_hil.loop.core import STATES, ControlLoop, PendingCommand
from piezo_hil.loop.pacing import LATENESS_BIN_US
from piezo_hil.loop.sink import LoopSink, NullSink

__all__ = ["ControlLoop", "LoopSink", "NullSink", "PendingCommand", "STATES", "LATENESS_BIN_US"]
