"""Read run files back, including runs cut short by a crash.

A run that was not closed (crash, kill, power loss) has no summary section
and no footer, so ``mcap.reader.make_reader(...).iter_messages()`` fails at
once. :class:`RunFile` instead walks the data section record by record, one
chunk in memory at a time, and stops cleanly at the first incomplete or
corrupt record: every complete chunk is read, and :attr:`RunFile.truncated` /
:attr:`RunFile.damage` say what was lost (at most the unfinished chunk, about
one second of samples, see :mod:`piezo_hil.recording`).

Files closed cleanly are summarised from their summary section and metadata
without reading the data (:func:`list_runs` is cheap for them).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from piezo_hil.errors import RecordingError
from piezo_hil.edges.telemetry import SIGNALS
from piezo_hil.edges.telemetry import TelemetryError
from piezo_hil.edges.telemetry import decode_block
from piezo_hil.edges.telemetry import peek_block

__all__ = ["RunFile", "list_runs", "MCAP_MAGIC"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes every MCAP file starts and ends with."""

_JSON_TOPICS = ("/commands", "/faults", "/stats", "/events")
_RECORD_NAMES = {int(op): op.name.lower().replace("_", " ") for op in Opcode}
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
_MAX_RECORD = 1 << 32


@dataclass
class _Pass:
    """What one streaming pass over the data section found."""

    config: dict[str, Any] | None = None
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    json: dict[str, list[dict[str, Any]]] = field(default_factory=lambda: {t: [] for t in _JSON_TOPICS})
    first_sample: int | None = None
    next_sample: int | None = None
    sample_count: int = 0
    sample_rate_hz: float | None = None
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    truncated: bool = False
    damage: str | None = None
    cut: tuple[str, str] | None = None  # (kind, detail) of the damage, worded once samples are known


class RunFile:
    """A recorded run (MCAP file written by :class:`~piezo_hil.recording.RunWriter`).

    Parameters
    ----------
    path : str or Path
        The run file.

    Raises
    ------
    RecordingError
        If the file cannot be opened or is not an MCAP file.

    Notes
    -----
    Every method opens the file itself, so a ``RunFile`` holds no file
    descriptor and may be kept around. Methods that need the whole file
    (:meth:`commands`, :meth:`summary` of an unclosed file, ...) stream it once
    and cache the small results; :meth:`iter_blocks` streams it every time.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self._path = Path(path)
        try:
            with open(self._path, "rb") as f:
                head = f.read(len(MCAP_MAGIC))
            self._size = self._path.stat().st_size
        except OSError as exc:
            raise RecordingError(f"cannot read run file {self._path}: {exc.strerror or exc}") from None
        if head != MCAP_MAGIC:
            what = "it is empty" if not head else f"it starts with {head.hex(' ')}"
            raise RecordingError(
                f"{self._path} is not an MCAP file ({what}, expected the MCAP magic {MCAP_MAGIC.hex(' ')})"
            )
        self._scan: _Pass | None = None
        self._head: _Pass | None = None
        self._closed_summary: dict[str, Any] | None = None
        self._summary_tried = False

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> Path:
        """The run file."""
        return self._path

    @property
    def truncated(self) -> bool:
        """True if the data section does not read to its clean end (cut, unclosed or corrupt).

        Known after a complete :meth:`iter_blocks` pass; otherwise the file is
        scanned (or, when cleanly closed, its footer is checked).
        """
        if self._scan is None and self._clean_summary() is not None:
            return False
        return self._scanned().truncated

    @property
    def damage(self) -> str | None:
        """What was lost and where (None for an intact file); see :attr:`truncated`."""
        if self._scan is None and self._clean_summary() is not None:
            return None
        return self._scanned().damage

    # ------------------------------------------------------------------ samples
    def iter_blocks(self, start: int | None = None, stop: int | None = None) -> Iterator[dict[str, Any]]:
        """Yield the ``/samples`` messages in file order, decoded, with bounded memory.

        Parameters
        ----------
        start, stop : int, optional
            Only yield messages overlapping loop samples ``[start, stop)``
            (whole messages; :meth:`read_samples` trims them).

        Yields
        ------
        dict
            :func:`~piezo_hil.telemetry.decode_block` output plus
            ``log_time_ns``.

        Raises
        ------
        RecordingError
            If a message inside an intact chunk is not a valid block or the
            samples are not contiguous (a corrupt file, not a crash).

        Notes
        -----
        Reading stops quietly at the first incomplete or corrupt record; the
        pass then sets :attr:`truncated` and :attr:`damage`.
        """
        yield from self._pass(decode=True, start=start, stop=stop)

    def read_samples(self, start: int | None = None, stop: int | None = None) -> dict[str, Any]:
        """All samples (or loop samples ``[start, stop)``) as concatenated arrays.

        Returns
        -------
        dict
            ``first_sample`` (int, None if no samples), ``sample_rate_hz``,
            one float32 array per name in :data:`~piezo_hil.telemetry.SIGNALS`
            and ``flags`` (uint8), all of equal length; ``truncated``.
            Memory grows with the run: use :meth:`iter_blocks` for long runs.
        """
        parts: dict[str, list[np.ndarray]] = {name: [] for name in (*SIGNALS, "flags")}
        first: int | None = None
        rate: float | None = None
        for block in self.iter_blocks(start, stop):
            n = len(block["flags"])
            lo = 0 if start is None else max(0, start - block["first_sample"])
            hi = n if stop is None else min(n, stop - block["first_sample"])
            if hi <= lo:
                continue
            if first is None:
                first = block["first_sample"] + lo
            rate = block["sample_rate_hz"]
            for name in parts:
                parts[name].append(block[name][lo:hi])
        out: dict[str, Any] = {"first_sample": first, "sample_rate_hz": rate}
        for name, chunks in parts.items():
            dtype = np.uint8 if name == "flags" else np.float32
            out[name] = np.concatenate(chunks) if chunks else np.empty(0, dtype)
        out["truncated"] = self._scan.truncated if self._scan is not None else self.truncated
        return out

    # ------------------------------------------------------------------ run description
    def info(self) -> dict[str, Any]:
        """The ``/config`` message: rig, label, sample_rate_hz, start_time_ns, config, models, ...

        Read from the first chunk (cheap); falls back to the ``piezo_hil.*``
        metadata records if that chunk is damaged.

        Raises
        ------
        RecordingError
            If the file has neither (not a piezo-hil run file).
        """
        head = self._scan or self._read_head()
        if head.config is not None:
            return head.config
        meta = head.metadata
        if "piezo_hil.run" in meta:
            return {**meta["piezo_hil.run"], "config": meta.get("piezo_hil.config", {}), "models": meta.get("piezo_hil.models", {})}
        raise RecordingError(f"{self._path} has no /config message and no piezo_hil.run metadata: not a piezo-hil run file")

    def config(self) -> dict[str, Any]:
        """The daemon configuration the run was recorded with."""
        return self.info()["config"]

    def models(self) -> dict[str, Any]:
        """The compensation models in use at the start of the run (name -> model dict)."""
        return self.info()["models"]

    def metadata(self) -> dict[str, dict[str, Any]]:
        """MCAP metadata records, name -> {key: JSON-decoded value} (values kept as text if not JSON)."""
        return self._scanned().metadata

    def commands(self) -> list[dict[str, Any]]:
        """``/commands`` messages: dicts with ``log_time_ns``, ``sample``, ``command``, ``reply``."""
        return self._scanned().json["/commands"]

    def faults(self) -> list[dict[str, Any]]:
        """``/faults`` messages (the recorded dict plus ``log_time_ns``)."""
        return self._scanned().json["/faults"]

    def stats(self) -> list[dict[str, Any]]:
        """``/stats`` messages (the recorded dict plus ``log_time_ns``)."""
        return self._scanned().json["/stats"]

    def events(self) -> list[dict[str, Any]]:
        """``/events`` messages (the recorded dict plus ``log_time_ns``)."""
        return self._scanned().json["/events"]

    def summary(self) -> dict[str, Any]:
        """One line of ``piezo-hil runs``.

        Returns
        -------
        dict
            ``path``, ``size_bytes``, ``rig``, ``label``, ``sample_rate_hz``,
            ``start_time_ns``, ``end_time_ns`` (wall clock at close, or of the
            last record read), ``first_sample``, ``last_sample``,
            ``sample_count``, ``duration_s`` (samples / rate), ``truncated``,
            ``damage``. From the summary section and metadata when the file
            was closed cleanly, else from one streaming pass.
        """
        clean = self._clean_summary() if self._scan is None else None
        if clean is not None:
            return dict(clean)
        scan = self._scanned()
        try:
            info = self.info()
        except RecordingError:
            info = {}
        rate = info.get("sample_rate_hz", scan.sample_rate_hz)
        return self._summary_dict(info, scan.first_sample, scan.sample_count, rate, scan.truncated, scan.damage,
                                  scan.last_log_time_ns)

    # ------------------------------------------------------------------ internals
    def _summary_dict(self, info, first, count, rate, truncated, damage, end_ns=None) -> dict[str, Any]:
        return {
            "path": str(self._path),
            "size_bytes": self._size,
            "rig": info.get("rig"),
            "label": info.get("label"),
            "sample_rate_hz": rate,
            "start_time_ns": info.get("start_time_ns"),
            "end_time_ns": end_ns,
            "first_sample": first,
            "last_sample": None if first is None or count == 0 else first + count - 1,
            "sample_count": count,
            "duration_s": count / rate if rate else 0.0,
            "truncated": truncated,
            "damage": damage,
        }

    def _clean_summary(self) -> dict[str, Any] | None:
        """Summary from the footer, summary section and metadata of a cleanly closed file."""
        if self._summary_tried:
            return self._closed_summary
        self._summary_tried = True
        try:
            with open(self._path, "rb") as f:
                if self._size < 2 * len(MCAP_MAGIC) + _FOOTER_BYTES:
                    return None
                f.seek(-(len(MCAP_MAGIC) + _FOOTER_BYTES), io.SEEK_END)
                tail = f.read()
                if tail[0] != Opcode.FOOTER or tail[-len(MCAP_MAGIC) :] != MCAP_MAGIC:
                    return None
                f.seek(0)
                reader = SeekingReader(f)
                if reader.get_summary() is None:
                    return None
                meta = {m.name: _decode_metadata(m) for m in reader.iter_metadata()}
        except Exception:  # any inconsistency: fall back to streaming
            return None
        run, end = meta.get("piezo_hil.run"), meta.get("piezo_hil.run_end")
        if run is None or end is None:
            return None
        first = end.get("first_sample")
        self._closed_summary = self._summary_dict(run, first, int(end.get("sample_count", 0)), run.get("sample_rate_hz"), False, None,
                                                  end.get("end_time_ns"))
        return self._closed_summary

    def _scanned(self) -> _Pass:
        if self._scan is None:
            for _ in self._pass(decode=False):
                pass
        assert self._scan is not None
        return self._scan

    def _read_head(self) -> _Pass:
        """Stream until the /config message (the first chunk) and keep what was seen."""
        if self._head is None:
            head = _Pass()
            for topic, msg in self._messages(head):
                if topic == "/config":
                    head.config = self._json(topic, msg)
                    break
            self._head = head
        return self._head

    def _json(self, topic: str, msg: Message) -> dict[str, Any]:
        try:
            value = json.loads(msg.data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise RecordingError(f"{self._path}: {topic} message at log time {msg.log_time} is not JSON: {exc}") from None
        if not isinstance(value, dict):
            raise RecordingError(f"{self._path}: {topic} message at log time {msg.log_time} is {type(value).__name__}, expected an object")
        return value

    def _pass(self, decode: bool, start: int | None = None, stop: int | None = None) -> Iterator[dict[str, Any]]:
        """One streaming pass; caches its findings if it runs to the end."""
        found = _Pass()
        for topic, msg in self._messages(found):
            if topic == "/samples":
                try:
                    first, rate, n = peek_block(msg.data)
                    block = decode_block(msg.data) if decode else None
                except TelemetryError as exc:
                    raise RecordingError(f"{self._path}: /samples message at log time {msg.log_time}: {exc}") from None
                if found.next_sample is None:
                    found.first_sample = first
                elif first != found.next_sample:
                    raise RecordingError(
                        f"{self._path}: /samples are not contiguous: a message starts at sample {first}, "
                        f"expected {found.next_sample} (corrupt file)"
                    )
                found.next_sample = first + n
                found.sample_count += n
                found.sample_rate_hz = rate
                if found.first_log_time_ns is None:
                    found.first_log_time_ns = msg.log_time
                found.last_log_time_ns = msg.log_time
                if block is not None and (start is None or first + n > start) and (stop is None or first < stop):
                    block["log_time_ns"] = msg.log_time
                    yield block
            elif topic in found.json:
                found.json[topic].append({"log_time_ns": msg.log_time, **self._json(topic, msg)})
            elif topic == "/config" and found.config is None:
                found.config = self._json(topic, msg)
        if found.cut is not None:
            found.damage = self._word_damage(found)
        self._scan = found

    def _word_damage(self, found: _Pass) -> str:
        kind, detail = found.cut
        last = "before any sample" if found.next_sample is None else f"after sample {found.next_sample - 1}"
        if kind == "cut_chunk":
            return f"{self._path.name}: file ends inside {detail} {last}; the last incomplete chunk was lost"
        if kind == "cut":
            return (
                f"{self._path.name}: file ends inside {detail} {last}; every complete chunk was read, "
                f"samples not yet written when the recording stopped were lost"
            )
        if kind == "unclosed":
            return (
                f"{self._path.name}: file ends {last} without a summary or footer: the recording was not "
                f"closed, and samples not yet written when it stopped were lost"
            )
        return f"{self._path.name}: {detail}; reading stopped {last}, the rest of the file was not read"

    def _messages(self, found: _Pass) -> Iterator[tuple[str, Message]]:
        """Yield ``(topic, message)`` of the data section; record damage in ``found``."""
        channels: dict[int, str] = {}
        for record in self._records(found):
            if isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is None:
                    found.truncated = True
                    found.cut = ("corrupt", f"a message refers to unknown channel {record.channel_id}")
                    return
                yield topic, record
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Metadata):
                found.metadata[record.name] = _decode_metadata(record)

    def _records(self, found: _Pass) -> Iterator[Any]:
        """Walk the data section record by record, breaking up chunks one at a time."""
        size = self._size
        with open(self._path, "rb") as f:
            pos = f.seek(len(MCAP_MAGIC))
            while True:
                if pos >= size:
                    found.truncated = True
                    found.cut = ("unclosed", "")
                    return
                head = f.read(9)
                if len(head) < 9:
                    found.truncated, found.cut = True, ("cut", f"a record header at byte {pos}")
                    return
                opcode, length = head[0], int.from_bytes(head[1:], "little")
                name = _RECORD_NAMES.get(opcode, f"record (opcode {opcode:#x})")
                if length > min(_MAX_RECORD, size - pos - 9):
                    have = size - pos - 9
                    found.truncated = True
                    kind = "cut_chunk" if opcode == Opcode.CHUNK else "cut"
                    found.cut = (kind, f"a {name} record (at byte {pos}, {max(have, 0)} of {length} bytes present)")
                    return
                pos += 9 + length
                if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                    return  # clean end of the data section
                if opcode not in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA, Opcode.HEADER):
                    f.seek(length, io.SEEK_CUR)  # indexes, attachments: not needed here
                    continue
                data = f.read(length)
                try:
                    stream = ReadDataStream(io.BytesIO(data))
                    if opcode == Opcode.CHUNK:
                        records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                    elif opcode == Opcode.MESSAGE:
                        records = [Message.read(stream, length)]
                    elif opcode == Opcode.SCHEMA:
                        records = [Schema.read(stream)]
                    elif opcode == Opcode.CHANNEL:
                        records = [Channel.read(stream)]
                    elif opcode == Opcode.METADATA:
                        records = [Metadata.read(stream)]
                    else:
                        Header.read(stream)
                        records = []
                except Exception as exc:  # CRC, decompression or framing error: a corrupt record
                    found.truncated = True
                    found.cut = ("corrupt", f"the {name} at byte {pos - 9 - length} is corrupt ({type(exc).__name__}: {exc})")
                    return
                yield from records


def _decode_metadata(record: Metadata) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, text in record.metadata.items():
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


def list_runs(runs_dir: str | os.PathLike, pattern: str = "*.mcap") -> list[dict[str, Any]]:
    """Summaries of the run files in a folder, oldest first (by file name).

    Parameters
    ----------
    runs_dir : str or Path
        The runs folder (a missing folder has no runs).
    pattern : str
        Glob of run files.

    Returns
    -------
    list of dict
        :meth:`RunFile.summary` of each file; a file that cannot be read
        gives ``{"path": ..., "error": "<message>"}`` instead of being
        skipped silently.
    """
    folder = Path(runs_dir)
    if not folder.is_dir():
        return []
    out: list[dict[str, Any]] = []
    for path in sorted(folder.glob(pattern)):
        try:
            out.append(RunFile(path).summary())
        except RecordingError as exc:
            out.append({"path": str(path), "error": str(exc)})
    return out
