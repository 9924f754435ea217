"""The control loop's core: the block cycle and the state machine (see :mod:`piezo_hil.loop`).

Its collaborators, one a file in this package: :mod:`~piezo_hil.loop.pacing` (the clock and
lateness), :mod:`~piezo_hil.loop.inbox` (commands on their way in, the disarm flag),
:mod:`~piezo_hil.loop.handlers` (the table from command type to prepare/apply, and applying
what waits), :mod:`~piezo_hil.loop.compensation` (the chain's stages and state),
:mod:`~piezo_hil.loop.faults` (sensor supervision), :mod:`~piezo_hil.loop.ramp` (the fault
state and the ramp to 0 V), :mod:`~piezo_hil.loop.runs` (run cutting),
:mod:`~piezo_hil.loop.stats` (counters, stats and status),
:mod:`~piezo_hil.loop.models` (command bounds, shaper designs, the model folder).
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import time
from typing import Any, Callable

import numpy as np

from piezo_hil.edges import telemetry as T
from piezo_hil.loop.batch import BlockBatch
from piezo_hil.loop.batch import batch_blocks
from piezo_hil.stages.chain import compensate_block
from piezo_hil.stages.chain import output_block
from piezo_hil.stages.chain import undo_block
from piezo_hil.edges.commands import CommandLimits
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.edges.driver import Driver
from piezo_hil.errors import RecordingError
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.stages import LimiterStage
from piezo_hil.stages.idle import idle_kernel
from piezo_hil.loop import faults, handlers, ramp
from piezo_hil.loop.compensation import Compensation
from piezo_hil.loop.faults import SensorCheck
from piezo_hil.loop.inbox import CommandInbox, PendingCommand
from piezo_hil.loop.models import ModelFolder
from piezo_hil.loop.pacing import Pacing
from piezo_hil.loop.runs import Runs
from piezo_hil.loop.sink import LoopSink, NullSink
from piezo_hil.loop.stats import LoopCounters, loop_status

__all__ = ["ControlLoop", "PendingCommand", "STATES"]

log = logging.getLogger("piezo_hil.loop")

STATES = ("disarmed", "armed", "fault")
"""Loop states, as published."""


class ControlLoop:
    """The daemon's fixed-rate loop over one driver and one compensation model.

    Parameters
    ----------
    config : DaemonConfig
        Validated configuration.
    driver : Driver
        Any driver; opened by :meth:`run` and closed when it returns.
    model : CompensationModel
        The identified model: PI inverse, dynamics for the shaper, reference range.
    sink : LoopSink, optional
        Telemetry and recording (:class:`NullSink` by default).
    model_path : str, optional
        Where the model came from (shown in status; ``reload_model`` may read it again).

    Raises
    ------
    ConfigError
        If the configured shaper cannot be built for the model, or the model has no inverse.
    """

    def __init__(self, config: DaemonConfig, driver: Driver, model: CompensationModel,
                 sink: LoopSink | None = None, *, model_path: str | None = None) -> None:
        self.config = config
        self.driver = driver
        self.sink: LoopSink = sink if sink is not None else NullSink()
        n = config.block_size
        fs = config.sample_rate_hz
        self._n = n
        self._fs = fs
        self._dt = 1.0 / fs
        self._block_s = n / fs
        self._ramp_n = config.ramp_samples
        self._pacing = Pacing(config, n, fs)
        # buffers: the signals the sink sees are rows of a batch (one row per block when paced)
        self._batch = BlockBatch(n, batch_blocks(n, paced=False))
        self._set_pacing()
        self._cur = self._batch.rows[0]  # the rows of the block computed last
        self._sensor = SensorCheck(config)
        self._sample = 0
        self._written = 0
        self._publish_now = False
        self._io_error: str | None = None
        self._comp = Compensation(config, model, model_path)  # ConfigError: the shaper cannot be built
        self._sensor.set_envelope(model.output_range_um)
        self._model_folder = ModelFolder(config, model_path)  # where reload_model may read
        # state machine
        self.state = "disarmed"
        self._armed = False
        self._ramping = False
        self._ramp_v0 = 0.0
        self._ramp_start = 0
        self._fault: dict[str, Any] | None = None
        self._last_fault: dict[str, Any] | None = None
        self._external: tuple[str, str] | None = None  # (kind, cause): see external_fault
        self._stop_requested = False
        self._stop_reason = ""
        self._running = False
        # commands
        cc = config.commands
        self._inbox = CommandInbox(cc.queue_size, cc.max_per_block,
                                   stopped=lambda: not self._running and self._stop_requested)
        self.waiting = False
        """True while the loop applies commands between blocks, with time to spare (reply callbacks
        may then do their I/O on the loop thread)."""
        # timing and statistics
        self._io_timeout_s = config.watchdog.io_timeout_ms * 1e-3
        self._health_every_s = config.watchdog.health_interval_ms * 1e-3
        self._status_every_s = 1.0 / config.status.rate_hz
        self._stats_every_s = config.status.stats_interval_s
        self._count = LoopCounters()
        self._runs = Runs(self.sink, self._count)
        self._driver_health: dict[str, Any] = {"ok": True, "message": "not polled yet", "details": {}}

    # ------------------------------------------------------------------ model and shaper

    def _install_model(self, model: CompensationModel, path: str | None, state: np.ndarray | None,
                       chains) -> None:
        self._comp.install(model, path, state, self._sample, chains)
        self._sensor.set_envelope(model.output_range_um)

    @property
    def model(self) -> CompensationModel:
        """The compensation model in use."""
        return self._comp.model

    @property
    def sample(self) -> int:
        """Index of the next sample the loop will produce."""
        return self._sample

    @property
    def running(self) -> bool:
        """True while :meth:`run` is looping."""
        return self._running

    @property
    def limiter(self) -> LimiterStage:
        """The output limiter (for inspection)."""
        return self._comp.limiter

    @property
    def command_limits(self) -> CommandLimits:
        """The bounds commands are parsed against (they follow the model in use)."""
        return self._comp.command_limits

    # the chain's stages, for inspection (tests, tools/bench_shaper_switch.py)
    _shaper_stage = property(lambda self: self._comp.shaper_stage)
    _tracker = property(lambda self: self._comp.tracker)
    _refgen = property(lambda self: self._comp.refgen)
    _limiter = property(lambda self: self._comp.limiter)
    _scratch = property(lambda self: self._comp.scratch)

    # ------------------------------------------------------------------ commands (any thread)

    def submit(self, command: Any, timeout_s: float | None = None) -> dict[str, Any]:
        """Apply a parsed command at the next block boundary and return its reply.

        Thread-safe; blocks up to ``timeout_s`` (default ``commands.reply_timeout_s``).
        Never raises for a bad command: the reply says ``{"ok": false, "error": ...}``.
        """
        pending = self.submit_nowait(command)
        return pending.wait(self.config.commands.reply_timeout_s if timeout_s is None else timeout_s)

    def ticket(self) -> int:
        """An arrival ticket (thread-safe, increasing): take it when a command arrives, before
        parsing it, and pass it to :meth:`submit_nowait`. A command whose ticket is older than
        a disarm's is cancelled, whenever it reaches the loop."""
        return self._inbox.ticket()

    def submit_nowait(self, command: Any, on_done=None, ticket: int | None = None) -> PendingCommand:
        """Queue a parsed command; the returned :class:`PendingCommand` gets the reply.

        ``on_done(pending)`` is called when the reply exists (see :class:`PendingCommand`).
        ``ticket`` (from :meth:`ticket`) is when the command arrived; default: now. A
        :class:`~piezo_hil.commands.Disarm` is never shed and bypasses the queue (see the
        module's notes).
        """
        if ticket is None:
            ticket = self.ticket()
        return handlers.submit_nowait(self, command, on_done, ticket)

    def record_refused(self, command: dict[str, Any], reply: dict[str, Any]) -> None:
        """Count a command refused before reaching the loop (``invalid``), and record it at the next boundary."""
        self._inbox.record_refused(command, reply)

    def shed(self, reason: str, text: str) -> dict[str, Any]:
        """Count a command shed before it was even parsed (e.g. by a rate limit); returns its reply."""
        return self._inbox.shed(reason, text)

    def _prepare(self, command: Any) -> Any:
        """Heavy, state-independent work, on the caller's thread (see :mod:`piezo_hil.loop.handlers`)."""
        return handlers.prepare(self, command)

    def external_fault(self, cause: str | None, kind: str = "external") -> None:
        """Fault the loop for a reason found outside it (any thread); ``cause=None`` lifts it.

        While a cause is set the loop is in the fault state from its next block on (an armed
        output ramps to 0 V; the fault, with ``kind`` and ``cause``, shows in status and in the
        run) and ``arm`` is refused naming the cause. Lifting it leaves the fault state as is:
        the next ``arm`` clears it.
        """
        self._external = None if cause is None else (str(kind), str(cause))
        self._publish_now = True

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to ramp to 0 V, close the run and return from :meth:`run` (signal-safe)."""
        self._stop_reason = reason
        self._stop_requested = True

    # ------------------------------------------------------------------ the loop

    def run(self, max_samples: int | None = None, on_started=None) -> None:
        """Open the driver and loop until :meth:`request_stop` (or ``max_samples`` more samples).

        ``on_started()`` is called once the kernels are loaded and the driver is open, just
        before the first block. On return the output has ramped to 0 V, the run is closed
        and the driver closed.

        Raises
        ------
        DriverError
            If the driver cannot be opened.
        """
        self._comp.warm_up(self._ramp_n)
        self.driver.open(self._fs, self._n)
        self._set_pacing()  # a driver may learn at open whether it has its own clock
        self._running = True
        if on_started is not None:
            on_started()
        stop_at = None if max_samples is None else self._sample + int(max_samples)
        gc.collect()
        gc.freeze()  # start-up objects leave the collector's scans: shorter pauses in the loop
        switch_interval = sys.getswitchinterval()
        # another thread holding the GIL delays the loop's wake-up by up to this long
        sys.setswitchinterval(self.config.pacing.switch_interval_us * 1e-6)
        mono = time.monotonic
        now = mono()
        self._count.started_at = now
        pacing = self._pacing
        pacing.anchor(now, self._sample)
        next_status = now
        next_stats = now + self._stats_every_s
        next_health = now
        shutting_down = False
        give_up = math.inf
        try:
            while True:
                k = self._sample
                if self._stop_requested or (stop_at is not None and k >= stop_at):
                    if not shutting_down:
                        shutting_down = True
                        ramp.begin_shutdown(self)
                        # a driver that cannot output must not hold the shutdown forever
                        give_up = mono() + max(1.0, 4.0 * self._ramp_n * self._dt)
                    if not self._ramping or mono() > give_up:
                        break
                # ---- pacing and lateness
                self._inbox.new_block()  # commands applied for this block, waiting included
                if pacing.blocks == 1:  # the first block loads the driver's kernels: the clock starts after it
                    pacing.anchor(mono(), k)
                expected = pacing.due(k)
                now = mono()
                if pacing.mode == "software" and now < expected:
                    handlers.wait_until(self, expected - pacing.spin_s, k)
                    while mono() < expected:
                        pass
                    now = mono()
                late_flag = 0
                if pacing.mode != "none" and pacing.blocks > 0:
                    lateness = pacing.record(now, expected)
                    if lateness > pacing.block_s:
                        late_flag = T.FLAG_LATE
                        if lateness > pacing.buffer_s:
                            faults.overrun(self, k, lateness, now)
                # ---- one block
                try:
                    self._block(k, late_flag)
                except Exception as err:  # the loop never dies of a bug: fault and carry on
                    faults.internal_error(self, err)
                end = mono()
                pacing.block_done(end - now)
                # ---- housekeeping, a few times a second
                if end >= next_health:
                    next_health = end + self._health_every_s
                    faults.poll_health(self)
                if end >= next_status or self._publish_now:
                    next_status = end + self._status_every_s
                    self._publish_now = False
                    self._safe_sink(self.sink.on_status, self.status())
                if end >= next_stats:
                    next_stats = end + self._stats_every_s
                    if self._runs.current is not None:
                        self._safe_sink(self.sink.on_stats, self.stats())
        finally:
            self._running = False
            sys.setswitchinterval(switch_interval)
            self._flush()
            ramp.close_run(self, "shutdown")
            handlers.drain(self, "the daemon is shutting down")
            gc.unfreeze()
            self.driver.close()

    def _set_pacing(self) -> None:
        mode = self._pacing.set_mode(bool(getattr(self.driver, "self_clocked", False)))
        # a paced loop hands every block on at once; an unpaced one gathers them
        self._batch.set_limit(batch_blocks(self._n, mode != "none"))

    def _block(self, k: int, late_flag: int) -> None:
        inbox = self._inbox
        if inbox.disarm_pending or inbox.queue:
            handlers.apply_waiting(self, k)
        external = self._external
        if external is not None and self.state != "fault":
            ramp.fault_now(self, k, external[0], external[1], k)
        batch = self._batch
        slot = batch.blocks
        self._cur = rows = batch.rows[slot]
        ref, shaped, volt, defl, flags = rows
        c = self._comp
        scratch = c.scratch
        # the stages in one numba call (piezo_hil.chain); the tracker advances with the limiter,
        # and both are taken back if the driver refuses the block
        if self._armed:
            bad = compensate_block(c.refgen, c.shaper_stage, c.active, c.limiter, c.tracker, k,
                                   T.FLAG_ARMED | late_flag, ref, shaped, volt, flags, scratch)
            if bad >= 0:
                faults.non_finite(self, k, bad, rows)  # the block becomes the start of the ramp to 0 V
        if not self._armed:
            base = late_flag | (T.FLAG_FAULT if self.state == "fault" else 0)
            idle_kernel(self._ramp_v0, k - self._ramp_start, self._ramp_n, c.hold_ref, c.hold_shaped,
                         base, T.FLAG_RAMPING, ref, shaped, c.vcmd, flags)
            output_block(c.limiter, c.tracker, c.vcmd, volt, flags, scratch)
        driver = self.driver
        t_io = time.monotonic()
        try:
            driver.write_block(k, volt)
        except Exception as err:
            # nothing went out: the block is redone at the same index, its samples are lost
            undo_block(c.limiter, c.tracker, scratch)
            self._count.lost += self._n
            self._count.driver_errors += 1
            self._pacing.skip_block()
            self._io_error = f"write_block failed at sample {k}: {err}"
            ramp.fault_now(self, k, "driver", self._io_error, k)
            if self._pacing.mode == "none":
                time.sleep(self._block_s)  # no hot loop on a driver that keeps failing
            return
        self._written = k + self._n
        try:
            driver.read_block(k, defl)
        except Exception as err:
            defl.fill(np.nan)
            self._count.driver_errors += 1
            self._io_error = f"read_block failed at sample {k}: {err}"
            ramp.fault_now(self, k, "driver", self._io_error, k + self._n)
        else:
            self._io_error = None
        io = time.monotonic() - t_io
        if io > self._count.io_max_s:
            self._count.io_max_s = io
        code = self._sensor.check(defl, flags)
        if self._armed:
            if code:
                kind, cause = self._sensor.fault(code, defl, k + self._n - 1)
                ramp.fault_now(self, k, kind, cause, k + self._n)
            if io > self._io_timeout_s:
                ramp.fault_now(self, k, "watchdog", f"driver I/O took {io * 1e3:.1f} ms at sample {k}, more than "
                                f"watchdog.io_timeout_ms = {self.config.watchdog.io_timeout_ms}", k + self._n)
        if batch.blocks != slot:  # a fault above handed the batch on: this block's rows moved
            self._move_block(rows, batch.rows[batch.blocks])
            slot = batch.blocks
        if slot == 0:
            batch.first_sample = k
        batch.blocks = slot + 1
        self._sample = k + self._n
        if slot + 1 >= batch.limit:
            self._flush()
        if self._ramping and self._sample >= self._ramp_start + self._ramp_n:
            ramp.end_ramp(self, self._sample)

    def _move_block(self, src: tuple, dst: tuple) -> None:
        for a, b in zip(src, dst):
            b[:] = a
        self._cur = dst

    def _flush(self) -> None:
        """Hand the batch's samples to the sink (before anything else reaches it)."""
        batch = self._batch
        if batch.blocks == 0:
            return
        k, (ref, shaped, volt, defl, flags) = batch.take()
        try:
            self.sink.on_block(k, ref, shaped, volt, defl, flags)
        except RecordingError as err:
            self._count.sink_errors += 1
            ramp.run_failed(self, k, err, max(self._written, self._sample))
        except Exception as err:
            self._count.sink_errors += 1
            if self._count.sink_errors <= 3:
                log.error("sink error at sample %d: %r", k, err)

    # ------------------------------------------------------------------ the sink

    def _event(self, k: int, kind: str, **fields: Any) -> None:
        self._safe_sink(self.sink.on_event, {"event": kind, "sample": k, **fields})

    def _safe_sink(self, method: Callable[[dict], None], payload: dict) -> None:
        """Call the sink's ``method`` with ``payload`` after the samples before it; never raises."""
        if self._batch.blocks:  # the samples before it come first
            self._flush()
        try:
            method(payload)
        except RecordingError as err:
            self._count.sink_errors += 1
            if self._runs.current is not None:
                ramp.run_failed(self, self._sample, err, self._sample)
        except Exception as err:
            self._count.sink_errors += 1
            if self._count.sink_errors <= 3:
                log.error("sink.%s failed: %r", getattr(method, "__name__", method), err)

    # ------------------------------------------------------------------ status

    def lateness_percentiles_us(self, quantiles=(0.5, 0.99, 0.999)) -> dict[str, float | None]:
        """Block lateness percentiles (us); see :meth:`piezo_hil.loop.pacing.Pacing.percentiles_us`."""
        return self._pacing.percentiles_us(quantiles)

    def stats(self) -> dict[str, Any]:
        """Loop statistics (published in status, recorded in runs)."""
        return self._count.stats(self._sample, self._n, self._pacing, self._sensor.invalid_total, self._inbox.stats())

    def status(self) -> dict[str, Any]:
        """The daemon's state, as published on ``status`` and returned by the status command."""
        return loop_status(self)
