"""One MCAP file per run: the samples, commands, faults, stats and events of the loop.

:class:`RunWriter` is called from the real-time loop thread, so the work done
there is small: copying each block into a preallocated float32 buffer and,
every ``message_samples`` samples, one :func:`~piezo_hil.telemetry.encode_block`
(the same CDR bytes as the telemetry). The MCAP writer itself (record framing,
zstd compression of a chunk, the file writes) runs on a background thread fed
by a bounded queue, because a chunk flush (zstd of ~270 KB and the write)
costs 0.5 to 0.7 ms warm and several ms in a paced loop with cold caches on
this machine, against a 1 ms loop block; zstd and the file writes release the
GIL. Measured in a 20 kHz paced loop: ``write_samples`` at most 0.11 ms with
the background writer, 5 ms synchronously. ``background=False`` writes
synchronously (tools, tests). Numbers: ``docs/wire-format.md``.

File layout (readable by the mcap CLI, Foxglove, ``mcap.reader`` +
``mcap_ros2``):

- metadata records ``piezo_hil.run``, ``piezo_hil.config``,
  ``piezo_hil.models`` right after the header, and ``piezo_hil.run_end`` at
  close; every metadata value is JSON text;
- ``/config`` (json): the run description, config and models, as the first
  message of the first chunk, which is flushed to disk at once so it survives
  a crash;
- ``/samples`` (``cdr``, schema ``piezo_hil/msg/SampleBlock``, ``ros2msg``):
  one message per ``message_samples`` contiguous samples;
- ``/commands``, ``/faults``, ``/stats``, ``/events`` (json with an embedded
  ``jsonschema`` schema).

Chunks are zstd-compressed and hold at most about one second of samples, so
a crash (no footer) loses at most the unfinished chunk; ``piezo_hil.runfile``
reads every complete chunk back.
"""

from __future__ import annotations

import datetime as _dt
import errno as _errno
import json
import math
import os
import queue
import re
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from piezo_hil import __version__
from piezo_hil.edges.config import redact_secrets
from piezo_hil.errors import RecordingError
from piezo_hil.formatting import json_dumps
from piezo_hil.edges.telemetry import SAMPLE_BLOCK_MSGDEF
from piezo_hil.edges.telemetry import SAMPLE_BLOCK_SCHEMA_NAME
from piezo_hil.edges.telemetry import TelemetryError
from piezo_hil.edges.telemetry import block_size_bytes
from piezo_hil.edges.telemetry import encode_block

__all__ = [
    "RunWriter",
    "check_writable",
    "run_path",
    "FORMAT_VERSION",
    "TOPICS",
    "JSON_SCHEMAS",
    "DEFAULT_CHUNK_BYTES",
    "DEFAULT_MIN_FREE_BYTES",
    "default_message_samples",
    "default_chunk_bytes",
    "json_dumps",
]

FORMAT_VERSION = 1
"""Version of the run-file layout (the ``format_version`` of ``/config``)."""

TOPICS = ("/samples", "/commands", "/faults", "/stats", "/events", "/config")
"""Every channel of a run file."""

DEFAULT_CHUNK_BYTES = 256 * 1024
"""Upper bound of the default uncompressed chunk size (about 0.8 s at 20 kHz)."""

DEFAULT_MIN_FREE_BYTES = 100 * 1024 * 1024
"""Free space :func:`check_writable` requires by default (about 1.6 h at 20 kHz)."""

_OBJECT = {"type": "object"}
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/config": (
        "piezo_hil.RunConfig",
        {
            "title": "piezo-hil run description (first message of a run)",
            "type": "object",
            "properties": {
                "format": {"type": "string", "const": "piezo-hil-run"},
                "format_version": {"type": "integer"},
                "piezo_hil_version": {"type": "string"},
                "rig": {"type": "string"},
                "label": {"type": "string"},
                "sample_rate_hz": {"type": "number"},
                "message_samples": {"type": "integer"},
                "start_time_ns": {"type": "integer", "description": "wall clock, ns since the Unix epoch"},
                "config": _OBJECT,
                "models": _OBJECT,
            },
            "required": ["format", "format_version", "rig", "label", "sample_rate_hz", "config", "models"],
        },
    ),
    "/commands": (
        "piezo_hil.Command",
        {
            "title": "A command received by the daemon and its reply",
            "type": "object",
            "properties": {
                "sample": {"type": ["integer", "null"], "description": "loop sample when it was handled"},
                "command": _OBJECT,
                "reply": _OBJECT,
            },
            "required": ["sample", "command", "reply"],
        },
    ),
    "/faults": (
        "piezo_hil.Fault",
        {"title": "A loop fault", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
    "/stats": (
        "piezo_hil.Stats",
        {"title": "Loop statistics (a few per second)", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
    "/events": (
        "piezo_hil.Event",
        {"title": "A run event (arm, disarm, model or shaper change, ...)", "type": "object", "properties": {"sample": {"type": ["integer", "null"]}}},
    ),
}
"""Topic -> (schema name, JSON Schema) of the json channels."""

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_MSG, _FLUSH, _CLOSE = 0, 1, 2
_DRAIN_PAUSE_S = 0.005  # well under the time to fill the queue (2 s of samples; 13 ms at 3 M samples/s)
_MAX_MESSAGE_SAMPLES = 1 << 20


def default_message_samples(sample_rate_hz: float) -> int:
    """Samples per ``/samples`` message: 50 ms of samples, between 1 and 1000."""
    return int(min(1000, max(1, round(sample_rate_hz / 20.0))))


def default_chunk_bytes(sample_rate_hz: float, message_samples: int) -> int:
    """Chunk size bound so a chunk holds at most about one second of samples.

    ``min(DEFAULT_CHUNK_BYTES, bytes of 1 s of messages)``, and at least one message.
    """
    per_message = block_size_bytes(message_samples) + 31  # + MCAP message record framing
    one_second = per_message * max(1.0, sample_rate_hz / message_samples)
    return int(max(per_message, min(DEFAULT_CHUNK_BYTES, one_second)))


def _os_error(path: Path, action: str, exc: BaseException) -> RecordingError:
    if isinstance(exc, RecordingError):
        return exc
    if isinstance(exc, OSError):
        err = RecordingError(f"{action} run file {path} failed: {exc.strerror or exc}")
        err.errno = exc.errno
        return err
    return RecordingError(f"{action} run file {path} failed: {type(exc).__name__}: {exc}")


class _FileStream:
    """Unbuffered file for mcap's Writer: every record reaches the OS as written.

    mcap buffers a chunk in memory and writes it in one call, so no user-space
    buffer is needed, and none can hold complete chunks back at a crash.
    """

    def __init__(self, path: Path, overwrite: bool) -> None:
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        self.fd = os.open(path, flags | getattr(os, "O_CLOEXEC", 0), 0o644)
        self.position = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self.fd, view)
            view = view[written:]
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        """Nothing is buffered here; see :meth:`fsync` for durability."""

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


class RunWriter:
    """Write one run to an MCAP file.

    Parameters
    ----------
    path : str or Path
        The run file (see :func:`run_path`); its folder is created. An
        existing file is an error unless ``overwrite``.
    rig, label : str
        Rig name and run label, recorded in ``/config`` and metadata.
    sample_rate_hz : float
        Loop sample rate (Hz), > 0.
    config : dict
        The daemon's configuration (JSON-serialisable; pydantic models,
        numpy values and paths are converted). Recorded without secrets
        (:func:`piezo_hil.config.redact_secrets`).
    models : dict
        Compensation models in use, name -> JSON-serialisable model.
    message_samples : int, optional
        Samples per ``/samples`` message; default
        :func:`default_message_samples` (1000 at 20 kHz, i.e. 50 ms).
    chunk_bytes : int, optional
        Uncompressed chunk size bound (bytes); default
        :func:`default_chunk_bytes` (256 KiB at 20 kHz, about 0.8 s of
        samples; a crash loses at most this).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    background : bool
        Write chunks on a background thread (default) or synchronously.
    queue_messages : int, optional
        Bound of the background queue (messages); default about 2 s of
        samples at ``sample_rate_hz`` (at least 16 messages). When full,
        ``write_*`` waits up to ``put_timeout_s`` (back-pressure in
        ``--no-pace`` runs), then raises. Messages still queued at a crash
        are lost too, so the bound also limits that loss.
    put_timeout_s : float
        See ``queue_messages``. A paced loop that must never block should
        pass 0: a full queue then raises at once.
    overwrite : bool
        Replace an existing file.

    Raises
    ------
    RecordingError
        On an invalid parameter, an existing file, or any I/O error (disk
        full, permission); the message names the file and the cause.

    Notes
    -----
    ``write_samples`` must be called from one thread (the loop); the other
    ``write_*`` methods may be called from any thread. After a write error
    every later call raises the same :class:`RecordingError`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        rig: str,
        label: str,
        sample_rate_hz: float,
        config: Mapping[str, Any],
        models: Mapping[str, Any],
        message_samples: int | None = None,
        chunk_bytes: int | None = None,
        compression: str = "zstd",
        background: bool = True,
        queue_messages: int | None = None,
        put_timeout_s: float = 2.0,
        overwrite: bool = False,
    ) -> None:
        self._path = Path(path)
        rate = float(sample_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise RecordingError(f"sample_rate_hz={sample_rate_hz!r} must be a finite number > 0")
        if message_samples is None:
            message_samples = default_message_samples(rate)
        if not (isinstance(message_samples, (int, np.integer)) and 1 <= message_samples <= _MAX_MESSAGE_SAMPLES):
            raise RecordingError(f"message_samples={message_samples!r} must be an integer in [1, {_MAX_MESSAGE_SAMPLES}]")
        message_samples = int(message_samples)
        if chunk_bytes is None:
            chunk_bytes = default_chunk_bytes(rate, message_samples)
        if not (isinstance(chunk_bytes, (int, np.integer)) and chunk_bytes >= 1024):
            raise RecordingError(f"chunk_bytes={chunk_bytes!r} must be an integer >= 1024")
        if compression not in _COMPRESSION:
            raise RecordingError(f"compression={compression!r} must be one of {sorted(_COMPRESSION)}")
        if queue_messages is None:
            queue_messages = max(16, math.ceil(2.0 * rate / message_samples))
        if not (isinstance(queue_messages, int) and queue_messages >= 1):
            raise RecordingError(f"queue_messages={queue_messages!r} must be an integer >= 1")
        self._rig, self._label, self._rate = str(rig), str(label), rate
        self._message_samples = message_samples
        self._put_timeout_s = float(put_timeout_s)
        self._start_time_ns = time.time_ns()
        run = {
            "format": "piezo-hil-run",
            "format_version": FORMAT_VERSION,
            "piezo_hil_version": __version__,
            "rig": self._rig,
            "label": self._label,
            "sample_rate_hz": rate,
            "message_samples": message_samples,
            "start_time_ns": self._start_time_ns,
        }
        config_json = json_dumps(redact_secrets(json.loads(json_dumps(dict(config), "config"))), "config")
        models_json = {str(k): json_dumps(v, f"models[{k!r}]") for k, v in dict(models).items()}
        config_message = json_dumps(
            {**run, "config": json.loads(config_json), "models": {k: json.loads(v) for k, v in models_json.items()}},
            "/config",
        ).encode()

        # Loop-thread state: the pending /samples message.
        self._buf = np.empty((4, message_samples), dtype=np.float32)
        self._flags = np.empty(message_samples, dtype=np.uint8)
        self._fill = 0
        self._msg_first = 0
        self._msg_log_time = 0
        self._first_sample: int | None = None
        self._next_sample: int | None = None
        self._samples_written = 0

        # Writer-thread state.
        self._error: RecordingError | None = None
        self._error_reported = False
        self._closed = False
        self._sequence: dict[int, int] = {}
        self._lock = threading.Lock()
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = _FileStream(self._path, overwrite)
        except FileExistsError:
            raise RecordingError(f"run file {self._path} already exists (choose another label or remove it)") from None
        except OSError as exc:
            raise _os_error(self._path, "creating", exc) from None
        try:
            self._writer = Writer(
                self._stream,  # type: ignore[arg-type]
                chunk_size=int(chunk_bytes),
                compression=_COMPRESSION[compression],
                index_types=IndexType.ALL,
            )
            self._writer.start(profile="", library=f"piezo-hil/{__version__} {LIBRARY_IDENTIFIER}")
            self._writer.add_metadata("piezo_hil.run", {k: json.dumps(v) for k, v in run.items()})
            self._writer.add_metadata("piezo_hil.config", {str(k): json_dumps(v, f"config[{k!r}]") for k, v in json.loads(config_json).items()})
            self._writer.add_metadata("piezo_hil.models", models_json)
            schema = self._writer.register_schema(SAMPLE_BLOCK_SCHEMA_NAME, "ros2msg", SAMPLE_BLOCK_MSGDEF.encode())
            self._channels = {
                "/samples": self._writer.register_channel(
                    "/samples", "cdr", schema, {"sample_rate_hz": repr(rate), "message_samples": str(message_samples)}
                )
            }
            for topic, (name, js) in JSON_SCHEMAS.items():
                sid = self._writer.register_schema(name, "jsonschema", json.dumps(js).encode())
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
            self._handle((_MSG, self._channels["/config"], self._start_time_ns, config_message))
            self._writer.flush()  # the first chunk, with /config, is on disk now
        except BaseException as exc:
            self._stream.close()
            raise _os_error(self._path, "writing", exc) from None
        if self._error is not None:
            raise self._error
        self._ch_samples = self._channels["/samples"]
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=queue_messages)
            self._thread = threading.Thread(target=self._run, name=f"RunWriter {self._path.name}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> Path:
        """The run file."""
        return self._path

    @property
    def samples_written(self) -> int:
        """Samples accepted by :meth:`write_samples` (including the pending message)."""
        return self._samples_written

    @property
    def first_sample(self) -> int | None:
        """Loop index of the first recorded sample (None before the first block)."""
        return self._first_sample

    @property
    def next_sample(self) -> int | None:
        """The ``first_sample`` the next :meth:`write_samples` call must have."""
        return self._next_sample

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the OS so far (the file size)."""
        return self._stream.position

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def status(self) -> dict[str, Any]:
        """A small dict for the daemon's status: path, samples, bytes, queue depth, error."""
        return {
            "path": str(self._path),
            "samples_written": self._samples_written,
            "bytes_written": self._stream.position,
            "queued_messages": self._queue.qsize() if self._queue is not None else 0,
            "error": str(self._error) if self._error else None,
        }

    # ------------------------------------------------------------------ writing
    def write_samples(
        self,
        first_sample: int,
        reference_um: np.ndarray,
        shaped_um: np.ndarray,
        voltage_v: np.ndarray,
        deflection_um: np.ndarray,
        flags: np.ndarray,
        log_time_ns: int | None = None,
    ) -> None:
        """Record one block of samples (any length; copied, so buffers may be reused).

        Parameters
        ----------
        first_sample : int
            Loop index of the block's first sample; must equal
            :attr:`next_sample` (no gaps, no overlap) after the first block.
        reference_um, shaped_um, voltage_v, deflection_um : ndarray, shape (n,)
            Signals (um, um, V, um), stored as float32.
        flags : ndarray of uint8, shape (n,)
            Status bits per sample.
        log_time_ns : int, optional
            MCAP log time (ns since the Unix epoch) of this block; default
            now. A ``/samples`` message takes the log time of the block
            holding its first sample.

        Raises
        ------
        RecordingError
            On a gap or overlap, unequal lengths, an earlier write error, or
            a closed writer.
        """
        if self._error is not None or self._closed:
            self._raise_state()
        n = len(reference_um)
        if not (len(shaped_um) == n and len(voltage_v) == n and len(deflection_um) == n and len(flags) == n):
            raise RecordingError(
                f"write_samples: unequal block lengths reference_um {n}, shaped_um {len(shaped_um)}, "
                f"voltage_v {len(voltage_v)}, deflection_um {len(deflection_um)}, flags {len(flags)}"
            )
        if self._next_sample is None:
            if not (isinstance(first_sample, (int, np.integer)) and 0 <= first_sample < 2**64):
                raise RecordingError(f"write_samples: first_sample={first_sample!r} must be an integer in [0, 2**64)")
            self._first_sample = self._next_sample = self._msg_first = int(first_sample)
        elif first_sample != self._next_sample:
            if first_sample > self._next_sample:
                what = f"samples {self._next_sample}..{first_sample - 1} are missing"
            else:
                what = f"it overlaps {self._next_sample - first_sample} samples already recorded"
            raise RecordingError(
                f"write_samples: block starts at sample {first_sample}, expected {self._next_sample} ({what})"
            )
        m = self._message_samples
        i = 0
        while i < n:
            if self._fill == 0:
                self._msg_log_time = time.time_ns() if log_time_ns is None else int(log_time_ns)
            take = min(n - i, m - self._fill)
            j, f = i + take, self._fill
            buf = self._buf
            buf[0, f : f + take] = reference_um[i:j]
            buf[1, f : f + take] = shaped_um[i:j]
            buf[2, f : f + take] = voltage_v[i:j]
            buf[3, f : f + take] = deflection_um[i:j]
            self._flags[f : f + take] = flags[i:j]
            self._fill += take
            i = j
            if self._fill == m:
                self._emit()
        self._next_sample += n
        self._samples_written += n

    def write_command(self, command: Mapping[str, Any], reply: Mapping[str, Any], sample: int | None) -> None:
        """Record a command and its reply on ``/commands`` (``sample``: loop sample when handled)."""
        self._write_json("/commands", {"sample": sample, "command": command, "reply": reply}, None)

    def write_fault(self, fault: Mapping[str, Any], *, sample: int | None = None, log_time_ns: int | None = None) -> None:
        """Record a fault dict on ``/faults`` (``sample``, if given, is stored as its ``"sample"`` key)."""
        self._write_json("/faults", self._with_sample(fault, sample), log_time_ns)

    def write_stats(self, stats: Mapping[str, Any], *, sample: int | None = None, log_time_ns: int | None = None) -> None:
        """Record a statistics dict on ``/stats``."""
        self._write_json("/stats", self._with_sample(stats, sample), log_time_ns)

    def write_event(self, event: Mapping[str, Any], *, sample: int | None = None, log_time_ns: int | None = None) -> None:
        """Record an event dict (arm, disarm, model change, ...) on ``/events``."""
        self._write_json("/events", self._with_sample(event, sample), log_time_ns)

    def flush(self, *, fsync: bool = False, timeout_s: float = 10.0) -> None:
        """Write the pending samples as a (short) message and finish the current chunk.

        Blocks until the background thread has written it (``timeout_s``);
        ``fsync`` also asks the OS to put it on the disk. Not for the loop
        thread: a chunk flush takes about a millisecond.
        """
        if self._error is not None or self._closed:
            self._raise_state()
        if self._fill:
            self._emit()
        done = threading.Event()
        self._put((_FLUSH, done, fsync))
        self._wait(done, timeout_s, "flush")

    def close(self, timeout_s: float = 30.0) -> None:
        """Write the pending samples, the ``piezo_hil.run_end`` metadata, summary and footer.

        Idempotent. Raises the :class:`RecordingError` of a failed write that
        was not yet raised by a ``write_*`` call.
        """
        if self._closed:
            return
        try:
            if self._error is None and self._fill:
                self._emit()
        except RecordingError:
            pass  # stored in self._error, raised below
        self._closed = True
        end = {
            "first_sample": self._first_sample,
            "last_sample": None if self._next_sample is None else self._next_sample - 1,
            "sample_count": self._samples_written,
            "end_time_ns": time.time_ns(),
        }
        done = threading.Event()
        if self._thread is not None:
            self._queue.put((_CLOSE, done, end))
            self._wait(done, timeout_s, "close")
            self._thread.join(timeout_s)
        else:
            self._handle((_CLOSE, done, end))
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise self._error

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _with_sample(record: Mapping[str, Any], sample: int | None) -> Mapping[str, Any]:
        return record if sample is None else {**record, "sample": sample}

    def _write_json(self, topic: str, record: Any, log_time_ns: int | None) -> None:
        if self._error is not None or self._closed:
            self._raise_state()
        data = json_dumps(record, topic).encode()
        self._put((_MSG, self._channels[topic], time.time_ns() if log_time_ns is None else int(log_time_ns), data))

    def _emit(self) -> None:
        n, b = self._fill, self._buf
        try:
            payload = encode_block(self._msg_first, self._rate, b[0, :n], b[1, :n], b[2, :n], b[3, :n], self._flags[:n])
        except TelemetryError as exc:
            raise RecordingError(f"/samples: {exc}") from None
        self._msg_first += n
        self._fill = 0
        self._put((_MSG, self._ch_samples, self._msg_log_time, payload))

    def _put(self, item: tuple) -> None:
        if self._queue is None:
            with self._lock:
                self._handle(item)
            if self._error is not None:
                self._raise_state()
            return
        try:
            if self._put_timeout_s > 0:
                self._queue.put(item, timeout=self._put_timeout_s)
            else:
                self._queue.put_nowait(item)
        except queue.Full:
            self._fail(
                RecordingError(
                    f"recording to {self._path} cannot keep up: {self._queue.maxsize} messages queued "
                    f"for {self._put_timeout_s} s (disk too slow?)"
                ),
                close=False,  # the writer thread owns the file; it closes it at close()
            )
            self._raise_state()

    def _wait(self, done: threading.Event, timeout_s: float, what: str) -> None:
        if not done.wait(timeout_s):
            self._fail(RecordingError(f"{what} of run file {self._path} did not finish within {timeout_s} s"), close=self._thread is None)
        if self._error is not None and not self._closed:
            self._raise_state()

    def _raise_state(self) -> None:
        if self._error is not None:
            self._error_reported = True
            raise self._error
        raise RecordingError(f"run file {self._path} is closed")

    def _fail(self, exc: BaseException, close: bool = True) -> None:
        """Record the first error; the writer side (``close=True``) also closes the file."""
        if self._error is None:
            self._error = _os_error(self._path, "writing", exc)
        if close:
            try:
                self._stream.close()
            except OSError:
                pass

    def _run(self) -> None:
        assert self._queue is not None
        q = self._queue
        while True:
            item = q.get()
            while True:
                self._handle(item)
                if item[0] == _CLOSE:
                    return
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
            # Waking this thread costs the producer (the loop) a futex wake and a GIL hand-off
            # per message, more than the message's own work: after a drain, the messages of
            # the next few ms are left to queue up without a waiter, then taken together.
            time.sleep(_DRAIN_PAUSE_S)

    def _handle(self, item: tuple) -> None:
        """Perform one queued operation (writer thread, or caller when synchronous)."""
        kind = item[0]
        try:
            if self._error is None:
                if kind == _MSG:
                    _, channel, log_time, data = item
                    seq = self._sequence.get(channel, 0)
                    self._sequence[channel] = seq + 1
                    self._writer.add_message(channel, log_time, data, log_time, seq)
                elif kind == _FLUSH:
                    self._writer.flush()
                    if item[2]:
                        self._stream.fsync()
                elif kind == _CLOSE:
                    self._writer.add_metadata("piezo_hil.run_end", {k: json.dumps(v) for k, v in item[2].items()})
                    self._writer.finish()
                    self._stream.fsync()
                    self._stream.close()
        except BaseException as exc:  # every failure of the writer becomes a RecordingError
            self._fail(exc)
        finally:
            if kind != _MSG:
                if kind == _CLOSE:
                    self._stream.close()
                item[1].set()


def check_writable(directory: str | os.PathLike, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> int:
    """Check that runs can be recorded in ``directory`` (called before arming).

    Creates the folder, writes, syncs and removes a probe file, and checks
    the free space.

    Parameters
    ----------
    directory : str or Path
        The runs folder.
    min_free_bytes : int
        Minimum free space (bytes); default 100 MiB.

    Returns
    -------
    int
        Free bytes in the folder's file system.

    Raises
    ------
    RecordingError
        Naming the folder and the cause (cannot create, not writable, too
        little free space).
    """
    folder = Path(directory)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"runs folder {folder} cannot be created: {exc.strerror or exc}") from None
    probe = folder / f".piezo-hil-probe-{os.getpid()}-{threading.get_ident()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, b"\0" * 4096)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        try:
            probe.unlink(missing_ok=True)
        except OSError:
            pass
        raise RecordingError(f"runs folder {folder} is not writable: {exc.strerror or exc}") from None
    free = shutil.disk_usage(folder).free
    if free < min_free_bytes:
        err = RecordingError(
            f"runs folder {folder} has {free / 2**20:.1f} MiB free, below the minimum of "
            f"{min_free_bytes / 2**20:.1f} MiB (free space or record elsewhere)"
        )
        err.errno = _errno.ENOSPC
        raise err
    return free


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _sanitise(text: str, default: str) -> str:
    cleaned = _UNSAFE.sub("-", str(text)).strip(".-_")[:64].strip(".-_")
    return cleaned or default


def run_path(
    runs_dir: str | os.PathLike,
    rig: str,
    label: str,
    start_time: _dt.datetime | float | None = None,
) -> Path:
    """File name of a run: ``<runs_dir>/<UTC timestamp>_<rig>_<label>.mcap``.

    The timestamp ``YYYYmmddTHHMMSS.fffZ`` (UTC, fixed width) makes names
    sort by start time. ``rig`` and ``label`` keep only ``A-Z a-z 0-9 . _ -``
    (other runs of characters become ``-``, at most 64 characters; empty ->
    ``rig`` / ``run``).

    Parameters
    ----------
    runs_dir : str or Path
        The runs folder.
    rig, label : str
        Rig name and free-text run label.
    start_time : datetime or float, optional
        Start time (aware datetime, naive = UTC, or seconds since the Unix
        epoch); default now.

    Examples
    --------
    >>> import datetime as dt
    >>> run_path("runs", "rig1", "step 10um / zv", dt.datetime(2024, 5, 6, 7, 8, 9, 123000)).name
    '20240506T070809.123Z_rig1_step-10um-zv.mcap'
    """
    if start_time is None:
        when = _dt.datetime.now(_dt.timezone.utc)
    elif isinstance(start_time, _dt.datetime):
        when = start_time if start_time.tzinfo else start_time.replace(tzinfo=_dt.timezone.utc)
        when = when.astimezone(_dt.timezone.utc)
    else:
        when = _dt.datetime.fromtimestamp(float(start_time), _dt.timezone.utc)
    stamp = when.strftime("%Y%m%dT%H%M%S") + f".{when.microsecond // 1000:03d}Z"
    return Path(runs_dir) / f"{stamp}_{_sanitise(rig, 'rig')}_{_sanitise(label, 'run')}.mcap"
