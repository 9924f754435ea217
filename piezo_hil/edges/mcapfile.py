"""The file side of a run: one MCAP file written in order, on a background thread or synchronously.

:class:`McapFile` owns the file, the ``mcap`` writer, its channels and the queue that feeds
it; :class:`~piezo_hil.edges.recording.RunWriter` (the loop-thread side) hands it encoded
messages. The first write error is kept and raised by every later call (see
:class:`~piezo_hil.edges.recording.RunWriter`'s notes).
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Mapping

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from piezo_hil import __version__
from piezo_hil.edges.runformat import JSON_SCHEMAS
from piezo_hil.edges.telemetry import SAMPLE_BLOCK_MSGDEF
from piezo_hil.edges.telemetry import SAMPLE_BLOCK_SCHEMA_NAME
from piezo_hil.errors import RecordingError
from piezo_hil.formatting import json_dumps

__all__ = ["McapFile", "COMPRESSION", "MSG", "FLUSH", "CLOSE"]

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
"""Chunk compression by name."""
MSG, FLUSH, CLOSE = 0, 1, 2
"""The queued operations: ``(MSG, channel, log_time_ns, data)``, ``(FLUSH, done, fsync)``, ``(CLOSE, done, run_end)``."""
_DRAIN_PAUSE_S = 0.005  # well under the time to fill the queue (2 s of samples; 13 ms at 3 M samples/s)


def os_error(path: Path, action: str, exc: BaseException) -> RecordingError:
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


class McapFile:
    """An MCAP run file with its header written: metadata, schemas, channels and ``/config``.

    Parameters
    ----------
    path : Path
        The file; its folder is created. An existing file is an error unless ``overwrite``.
    overwrite : bool
        Replace an existing file.
    chunk_bytes : int
        Uncompressed chunk size bound (bytes).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    run : dict
        The run description (``piezo_hil.run`` metadata).
    config_json : str
        The configuration as JSON text (``piezo_hil.config`` metadata, one key a value).
    models_json : dict
        Model name -> JSON text (``piezo_hil.models`` metadata).
    samples_metadata : dict
        Metadata of the ``/samples`` channel.
    config_message : bytes
        The first ``/config`` message; its chunk is flushed to disk at once.
    queue_messages : int or None
        Bound of the background queue; None writes synchronously.
    put_timeout_s : float
        How long :meth:`put` waits on a full queue (0: not at all) before failing.

    Raises
    ------
    RecordingError
        On an existing file or any I/O error, naming the file and the cause.
    """

    def __init__(self, path: Path, *, overwrite: bool, chunk_bytes: int, compression: str, run: Mapping[str, Any],
                 config_json: str, models_json: Mapping[str, str], samples_metadata: Mapping[str, str],
                 config_message: bytes, queue_messages: int | None, put_timeout_s: float) -> None:
        self.path = path
        self.put_timeout_s = put_timeout_s
        self.error: RecordingError | None = None
        self.error_reported = False
        self.closed = False
        self._sequence: dict[int, int] = {}
        self.lock = threading.Lock()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.stream = _FileStream(path, overwrite)
        except FileExistsError:
            raise RecordingError(f"run file {path} already exists (choose another label or remove it)") from None
        except OSError as exc:
            raise os_error(path, "creating", exc) from None
        try:
            self._writer = writer = Writer(
                self.stream,  # type: ignore[arg-type]
                chunk_size=int(chunk_bytes),
                compression=COMPRESSION[compression],
                index_types=IndexType.ALL,
            )
            writer.start(profile="", library=f"piezo-hil/{__version__} {LIBRARY_IDENTIFIER}")
            writer.add_metadata("piezo_hil.run", {k: json.dumps(v) for k, v in run.items()})
            writer.add_metadata("piezo_hil.config", {str(k): json_dumps(v, f"config[{k!r}]") for k, v in json.loads(config_json).items()})
            writer.add_metadata("piezo_hil.models", dict(models_json))
            schema = writer.register_schema(SAMPLE_BLOCK_SCHEMA_NAME, "ros2msg", SAMPLE_BLOCK_MSGDEF.encode())
            self.channels = {"/samples": writer.register_channel("/samples", "cdr", schema, dict(samples_metadata))}
            for topic, (name, js) in JSON_SCHEMAS.items():
                sid = writer.register_schema(name, "jsonschema", json.dumps(js).encode())
                self.channels[topic] = writer.register_channel(topic, "json", sid)
            self.handle((MSG, self.channels["/config"], run["start_time_ns"], config_message))
            writer.flush()  # the first chunk, with /config, is on disk now
        except BaseException as exc:
            self.stream.close()
            raise os_error(path, "writing", exc) from None
        if self.error is not None:
            raise self.error
        self.queue: queue.Queue | None = None
        self.thread: threading.Thread | None = None
        if queue_messages is not None:
            self.queue = queue.Queue(maxsize=queue_messages)
            self.thread = threading.Thread(target=self._run, name=f"RunWriter {path.name}", daemon=True)
            self.thread.start()

    def put(self, item: tuple) -> None:
        """Queue one operation (or perform it now when synchronous); raises the first error."""
        if self.queue is None:
            with self.lock:
                self.handle(item)
            if self.error is not None:
                self.raise_state()
            return
        try:
            if self.put_timeout_s > 0:
                self.queue.put(item, timeout=self.put_timeout_s)
            else:
                self.queue.put_nowait(item)
        except queue.Full:
            self.fail(
                RecordingError(
                    f"recording to {self.path} cannot keep up: {self.queue.maxsize} messages queued "
                    f"for {self.put_timeout_s} s (disk too slow?)"
                ),
                close=False,  # the writer thread owns the file; it closes it at close()
            )
            self.raise_state()

    def wait(self, done: threading.Event, timeout_s: float, what: str) -> None:
        """Wait for a queued flush or close; raises the first error (unless closed)."""
        if not done.wait(timeout_s):
            self.fail(RecordingError(f"{what} of run file {self.path} did not finish within {timeout_s} s"), close=self.thread is None)
        if self.error is not None and not self.closed:
            self.raise_state()

    def close(self, end: Mapping[str, Any], timeout_s: float) -> None:
        """Write the ``piezo_hil.run_end`` metadata, the summary and the footer; close the file."""
        done = threading.Event()
        if self.thread is not None:
            self.queue.put((CLOSE, done, end))
            self.wait(done, timeout_s, "close")
            self.thread.join(timeout_s)
        else:
            self.handle((CLOSE, done, end))

    def raise_state(self) -> None:
        """Raise the first error, or that the file is closed."""
        if self.error is not None:
            self.error_reported = True
            raise self.error
        raise RecordingError(f"run file {self.path} is closed")

    def fail(self, exc: BaseException, close: bool = True) -> None:
        """Record the first error; the writer side (``close=True``) also closes the file."""
        if self.error is None:
            self.error = os_error(self.path, "writing", exc)
        if close:
            try:
                self.stream.close()
            except OSError:
                pass

    def _run(self) -> None:
        assert self.queue is not None
        q = self.queue
        while True:
            item = q.get()
            while True:
                self.handle(item)
                if item[0] == CLOSE:
                    return
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
            # Waking this thread costs the producer (the loop) a futex wake and a GIL hand-off
            # per message, more than the message's own work: after a drain, the messages of
            # the next few ms are left to queue up without a waiter, then taken together.
            time.sleep(_DRAIN_PAUSE_S)

    def handle(self, item: tuple) -> None:
        """Perform one queued operation (writer thread, or caller when synchronous)."""
        kind = item[0]
        try:
            if self.error is None:
                if kind == MSG:
                    _, channel, log_time, data = item
                    seq = self._sequence.get(channel, 0)
                    self._sequence[channel] = seq + 1
                    self._writer.add_message(channel, log_time, data, log_time, seq)
                elif kind == FLUSH:
                    self._writer.flush()
                    if item[2]:
                        self.stream.fsync()
                elif kind == CLOSE:
                    self._writer.add_metadata("piezo_hil.run_end", {k: json.dumps(v) for k, v in item[2].items()})
                    self._writer.finish()
                    self.stream.fsync()
                    self.stream.close()
        except BaseException as exc:  # every failure of the writer becomes a RecordingError
            self.fail(exc)
        finally:
            if kind != MSG:
                if kind == CLOSE:
                    self.stream.close()
                item[1].set()
