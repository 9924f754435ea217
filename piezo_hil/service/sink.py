"""The daemon's sink of the control loop: telemetry on Zenoh, samples and records into the run file.

While armed every sample goes into one MCAP run file (:class:`~piezo_hil.edges.recording.RunWriter`)
with every command and reply, every fault, the loop statistics, the config and the model;
each block is also published as one CDR ``SampleBlock`` (:func:`~piezo_hil.edges.telemetry.encode_block`).
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path
from typing import Any

from piezo_hil.edges.config import DaemonConfig
from piezo_hil.edges.recording import RunWriter
from piezo_hil.edges.recording import check_writable
from piezo_hil.edges.recording import run_path
from piezo_hil.edges.telemetry import encode_block
from piezo_hil.errors import RecordingError
from piezo_hil.logs import SERVICE, Throttle

__all__ = ["DaemonSink"]

log = logging.getLogger(SERVICE)


class DaemonSink:
    """The loop's sink in the daemon: telemetry on Zenoh, samples and records into the run file.

    Runs on the loop thread (see :class:`~piezo_hil.loop.LoopSink`); the costly parts (JSON of
    the status, finishing a run file) are handed to other threads.
    """

    def __init__(self, config: DaemonConfig) -> None:
        self.config = config
        self._fs = float(config.sample_rate_hz)
        self._writer: RunWriter | None = None
        self._telemetry = None
        self._io: queue.SimpleQueue | None = None
        self._closers: list[threading.Thread] = []
        self._create_lock = threading.Lock()
        self.telemetry_errors = 0
        self.last_run_error: str | None = None
        self._telemetry_throttle = Throttle()
        self._writing: set[str] = set()  # run files created and not yet closed (any thread)
        self.runs_disk = None
        """Callable giving the ``runs_disk`` status field (cached figures; never blocks), or None."""

    def attach(self, telemetry_publisher, io_queue: queue.SimpleQueue) -> None:
        """Publish telemetry on ``telemetry_publisher``; hand status publications to ``io_queue``."""
        self._telemetry = telemetry_publisher
        self._io = io_queue

    # -- per block ------------------------------------------------------------------------

    def on_block(self, first_sample, reference_um, shaped_um, voltage_v, deflection_um, flags) -> None:
        pub = self._telemetry
        if pub is not None:
            payload = encode_block(first_sample, self._fs, reference_um, shaped_um, voltage_v, deflection_um, flags)
            try:
                pub.put(payload)
            except Exception as err:
                self.telemetry_errors += 1
                self._telemetry_throttle.log(log, logging.WARNING, "telemetry publication failed: %s", err)
        writer = self._writer
        if writer is not None:
            try:
                writer.write_samples(first_sample, reference_um, shaped_um, voltage_v, deflection_um, flags)
            except RecordingError:
                self._abandon(writer)
                raise

    # -- runs -----------------------------------------------------------------------------

    def prepare_run(self, label: str, models: dict[str, Any]) -> RunWriter:
        """Create the next run file in ``runs_dir`` (checked writable first); any thread.

        Raises
        ------
        RecordingError
            If the folder cannot be written or the file cannot be created.
        """
        runs_dir = Path(self.config.runs_dir)
        check_writable(runs_dir)
        with self._create_lock:
            path = run_path(runs_dir, self.config.rig, label)
            n = 1
            while path.exists():  # two runs started within the same millisecond
                n += 1
                path = run_path(runs_dir, self.config.rig, f"{label}-{n}")
            self._writing.add(path.name)
            try:
                return RunWriter(path, rig=self.config.rig, label=label, sample_rate_hz=self._fs,
                                 config=self.config.to_dict(), models=models)
            except BaseException:
                self._writing.discard(path.name)
                raise

    def writing(self) -> frozenset[str]:
        """Names of the run files created and not yet finished (prepared, open or closing)."""
        with self._create_lock:
            return frozenset(self._writing)

    def _finished(self, writer: RunWriter) -> None:
        with self._create_lock:
            self._writing.discard(Path(writer.path).name)

    def open_run(self, label: str, first_sample: int, models: dict[str, Any], prepared: RunWriter | None = None) -> str:
        """Record from ``first_sample`` into ``prepared`` (or a file created now)."""
        writer = prepared if prepared is not None else self.prepare_run(label, models)
        self._writer = writer
        self.last_run_error = None
        return str(writer.path)

    def discard_run(self, prepared: RunWriter) -> None:
        """Close and delete a prepared run file that received no sample."""
        def discard() -> None:
            try:
                prepared.close()
            except RecordingError:
                pass
            if prepared.samples_written == 0:
                Path(prepared.path).unlink(missing_ok=True)
            self._finished(prepared)

        threading.Thread(target=discard, name="piezo-hil-run-discard", daemon=True).start()

    def close_run(self, last_sample: int, reason: str, stats: dict[str, Any]) -> None:
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.write_stats(stats, sample=last_sample)
            writer.write_event({"event": "run_end", "reason": reason}, sample=last_sample)
        except RecordingError as err:
            self.last_run_error = str(err)
        self._finish_later(writer)

    def _abandon(self, writer: RunWriter) -> None:
        if self._writer is writer:
            self._writer = None
        self._finish_later(writer)

    def _finish_later(self, writer: RunWriter) -> None:
        def finish() -> None:
            try:
                writer.close()
            except RecordingError as err:
                self.last_run_error = str(err)
                log.error("%s", err)
            else:
                log.info("run %s closed: %d samples", writer.path, writer.samples_written)
            finally:
                self._finished(writer)

        self._closers = [t for t in self._closers if t.is_alive()]
        t = threading.Thread(target=finish, name="piezo-hil-run-close", daemon=False)
        t.start()
        self._closers.append(t)

    def join(self, timeout_s: float = 30.0) -> None:
        """Wait until every run file is finished."""
        for t in self._closers:
            t.join(timeout_s)
        self._closers = []

    # -- records --------------------------------------------------------------------------

    def on_command(self, record: dict[str, Any]) -> None:
        if self._writer is not None:
            self._writer.write_command(record["command"], record["reply"], record["sample"])

    def on_fault(self, fault: dict[str, Any]) -> None:
        if self._writer is not None:
            self._writer.write_fault(fault, sample=fault.get("sample"))

    def on_event(self, event: dict[str, Any]) -> None:
        if self._writer is not None:
            self._writer.write_event(event, sample=event.get("sample"))

    def on_stats(self, stats: dict[str, Any]) -> None:
        if self._writer is not None:
            self._writer.write_stats(stats, sample=stats.get("sample"))

    def on_status(self, status: dict[str, Any]) -> None:
        if self._io is not None:
            self._io.put(("status", status))

    def status_fields(self) -> dict[str, Any]:
        """The recording's and telemetry's part of the status."""
        writer = self._writer
        return {
            "recording": writer.status() if writer is not None else None,
            "runs_dir": str(self.config.runs_dir),
            "telemetry_errors": self.telemetry_errors,
            "last_run_error": self.last_run_error,
            "runs_disk": self.runs_disk() if self.runs_disk is not None else None,
        }
