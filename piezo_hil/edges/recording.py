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

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from piezo_hil import __version__
from piezo_hil.edges.config import redact_secrets
from piezo_hil.edges.mcapfile import COMPRESSION, FLUSH, MSG, McapFile
from piezo_hil.edges.runfolder import DEFAULT_MIN_FREE_BYTES, check_writable, run_path  # noqa: F401 (re-exported)
from piezo_hil.edges.runformat import DEFAULT_CHUNK_BYTES, FORMAT_VERSION, JSON_SCHEMAS, MAX_MESSAGE_SAMPLES, TOPICS  # noqa: F401
from piezo_hil.edges.runformat import default_chunk_bytes, default_message_samples
from piezo_hil.edges.telemetry import TelemetryError
from piezo_hil.edges.telemetry import encode_block
from piezo_hil.errors import RecordingError
from piezo_hil.formatting import json_dumps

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
        if not (isinstance(message_samples, (int, np.integer)) and 1 <= message_samples <= MAX_MESSAGE_SAMPLES):
            raise RecordingError(f"message_samples={message_samples!r} must be an integer in [1, {MAX_MESSAGE_SAMPLES}]")
        message_samples = int(message_samples)
        if chunk_bytes is None:
            chunk_bytes = default_chunk_bytes(rate, message_samples)
        if not (isinstance(chunk_bytes, (int, np.integer)) and chunk_bytes >= 1024):
            raise RecordingError(f"chunk_bytes={chunk_bytes!r} must be an integer >= 1024")
        if compression not in COMPRESSION:
            raise RecordingError(f"compression={compression!r} must be one of {sorted(COMPRESSION)}")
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

        # The file side: the writer thread (or this one, synchronously).
        self._file = McapFile(
            self._path, overwrite=overwrite, chunk_bytes=int(chunk_bytes), compression=compression, run=run,
            config_json=config_json, models_json=models_json, config_message=config_message,
            samples_metadata={"sample_rate_hz": repr(rate), "message_samples": str(message_samples)},
            queue_messages=queue_messages if background else None, put_timeout_s=self._put_timeout_s,
        )
        self._channels = self._file.channels
        self._ch_samples = self._channels["/samples"]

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
        return self._file.stream.position

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._file.closed

    def status(self) -> dict[str, Any]:
        """A small dict for the daemon's status: path, samples, bytes, queue depth, error."""
        return {
            "path": str(self._path),
            "samples_written": self._samples_written,
            "bytes_written": self._file.stream.position,
            "queued_messages": self._file.queue.qsize() if self._file.queue is not None else 0,
            "error": str(self._file.error) if self._file.error else None,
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
        f = self._file
        if f.error is not None or f.closed:
            f.raise_state()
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
        f = self._file
        if f.error is not None or f.closed:
            f.raise_state()
        if self._fill:
            self._emit()
        done = threading.Event()
        self._file.put((FLUSH, done, fsync))
        self._file.wait(done, timeout_s, "flush")

    def close(self, timeout_s: float = 30.0) -> None:
        """Write the pending samples, the ``piezo_hil.run_end`` metadata, summary and footer.

        Idempotent. Raises the :class:`RecordingError` of a failed write that
        was not yet raised by a ``write_*`` call.
        """
        f = self._file
        if f.closed:
            return
        try:
            if f.error is None and self._fill:
                self._emit()
        except RecordingError:
            pass  # stored in the file's error, raised below
        f.closed = True
        end = {
            "first_sample": self._first_sample,
            "last_sample": None if self._next_sample is None else self._next_sample - 1,
            "sample_count": self._samples_written,
            "end_time_ns": time.time_ns(),
        }
        f.close(end, timeout_s)
        if f.error is not None and not f.error_reported:
            f.error_reported = True
            raise f.error

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _with_sample(record: Mapping[str, Any], sample: int | None) -> Mapping[str, Any]:
        return record if sample is None else {**record, "sample": sample}

    def _write_json(self, topic: str, record: Any, log_time_ns: int | None) -> None:
        f = self._file
        if f.error is not None or f.closed:
            f.raise_state()
        data = json_dumps(record, topic).encode()
        self._file.put((MSG, self._channels[topic], time.time_ns() if log_time_ns is None else int(log_time_ns), data))

    def _emit(self) -> None:
        n, b = self._fill, self._buf
        try:
            payload = encode_block(self._msg_first, self._rate, b[0, :n], b[1, :n], b[2, :n], b[3, :n], self._flags[:n])
        except TelemetryError as exc:
            raise RecordingError(f"/samples: {exc}") from None
        self._msg_first += n
        self._fill = 0
        self._file.put((MSG, self._ch_samples, self._msg_log_time, payload))
