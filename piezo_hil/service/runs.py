"""The rig's recorded runs on Zenoh: listing, chunked fetch, archive confirmation.

Keys (prefix ``piezo/<rig>``), served on Zenoh's threads (the loop never waits for them):

- ``runs``: a query answered by one JSON list, one object per run file in the run folder,
  oldest first: ``name``, ``bytes``, ``finished`` (False while the daemon writes it),
  ``label``, ``start_time_ns``, ``end_time_ns``, ``truncated``, ``summary`` (the run's
  :meth:`~piezo_hil.edges.runfile.RunFile.summary` without its path; None while written)
  and ``archived`` (the archive's confirmation, or None). A wildcard query such as
  ``piezo/*/runs`` is answered by every rig.
- ``runs/<name>?offset=O;length=L``: bytes ``[O, O + L)`` of a finished run file listed by
  ``runs`` (``L`` at most ``[runs] max_chunk_bytes``, default that). The payload is the
  bytes; the attachment is JSON ``{"name", "offset", "length", "size", "crc32"}``
  (``size``: the whole file's, ``crc32``: zlib CRC-32 of the payload). Refusals are
  error replies ``{"ok": false, "error": ...}``.
- ``runs/<name>/archived``: the archive's confirmation, a JSON payload ``{"size", "crc32",
  "archive"}`` (the whole file's size and CRC-32 as stored, and who stores it). The daemon
  checks both against its own copy and records them next to it in ``<name>.archived``;
  only confirmed runs are ever deleted by retention (:mod:`piezo_hil.service.retention`).

Only the names of regular files in the run folder matching :data:`RUN_NAME` are served,
opened relative to the folder with ``O_NOFOLLOW``, so no query reaches a path outside it
(a symlink is neither listed nor opened). Fetch and confirmation queries beyond
``[runs] max_concurrent_reads`` at once are refused with ``busy`` (the client retries).
"""

from __future__ import annotations

import json
import logging
import os
import re

import stat
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Callable

from piezo_hil.edges.config import RunsConfig
from piezo_hil.edges.runfile import RunFile
from piezo_hil.errors import RecordingError
from piezo_hil.formatting import json_dumps
from piezo_hil.logs import SERVICE

__all__ = ["RunCatalog", "RUN_NAME", "MARK_SUFFIX", "parse_range"]

log = logging.getLogger(SERVICE)

RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,250}\.mcap")
"""A run file's name (what :func:`~piezo_hil.edges.runfolder.run_path` writes); nothing else is served."""
MARK_SUFFIX = ".archived"
"""``<name>.archived`` beside a run file: the archive's confirmation (JSON)."""
_READ_BYTES = 1 << 20
_NUMBER = re.compile(r"[0-9]{1,15}")
_ARCHIVE_MAX = 200


def parse_range(parameters: Any, max_chunk_bytes: int) -> tuple[int, int]:
    """``(offset, length)`` of a fetch query's ``offset`` and ``length`` parameters.

    ``offset`` defaults to 0, ``length`` to ``max_chunk_bytes``; both are decimal integers.

    Raises
    ------
    RecordingError
        A parameter that is not a non-negative integer, or ``length`` above the bound.
    """
    out = []
    for name, default in (("offset", 0), ("length", max_chunk_bytes)):
        text = parameters.get(name) if parameters is not None else None
        if text is None or text == "":
            out.append(default)
            continue
        if not _NUMBER.fullmatch(str(text)):
            raise RecordingError(f"{name}: {str(text)[:40]!r} is not a non-negative integer")
        out.append(int(text))
    if out[1] > max_chunk_bytes:
        raise RecordingError(f"length: {out[1]} exceeds runs.max_chunk_bytes = {max_chunk_bytes}")
    return out[0], out[1]


class RunCatalog:
    """The run folder as the rig serves it: listing, chunks and confirmations.

    Parameters
    ----------
    runs_dir : str or Path
        The run folder (may not exist yet).
    writing : callable
        Names of the run files the daemon is writing now
        (:meth:`~piezo_hil.service.sink.DaemonSink.writing`): listed unfinished, never served.
    config : RunsConfig, optional
        The bounds of fetch queries.
    """

    def __init__(self, runs_dir: str | os.PathLike, writing: Callable[[], frozenset[str]] = frozenset,
                 config: RunsConfig | None = None) -> None:
        self.runs_dir = Path(runs_dir)
        self.config = config or RunsConfig()
        self._writing = writing
        self._slots = threading.BoundedSemaphore(self.config.max_concurrent_reads)
        self._summaries: dict[str, tuple[tuple[int, int], dict[str, Any] | None]] = {}
        self._lock = threading.Lock()
        self.on_confirmed: Callable[[], Any] | None = None
        """Called after each recorded confirmation (the daemon's retention check)."""

    # -- the folder -----------------------------------------------------------------------

    def files(self) -> dict[str, os.stat_result]:
        """Regular files (not symlinks) named like a run, name -> stat, oldest first."""
        out = {}
        try:
            with os.scandir(self.runs_dir) as it:
                for entry in it:
                    if RUN_NAME.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                        try:
                            out[entry.name] = entry.stat(follow_symlinks=False)
                        except OSError:
                            pass  # deleted meanwhile
        except FileNotFoundError:
            return {}
        except OSError as err:
            raise RecordingError(f"runs folder {self.runs_dir} cannot be read: {err.strerror or err}") from None
        return dict(sorted(out.items()))

    def _open(self, name: str) -> int:
        """A read-only descriptor of run ``name`` in the folder, never through a symlink."""
        if not RUN_NAME.fullmatch(name):
            raise RecordingError(f"run {name[:80]!r}: not a run file name (see piezo/<rig>/runs)")
        try:
            folder = os.open(self.runs_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as err:
            raise RecordingError(f"runs folder {self.runs_dir}: {err.strerror or err}") from None
        try:
            fd = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=folder)
        except OSError as err:
            raise RecordingError(f"run {name!r}: no such run on this rig ({err.strerror or err})") from None
        finally:
            os.close(folder)
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise RecordingError(f"run {name!r}: not a regular file")
        return fd

    def writing(self) -> frozenset[str]:
        """Names of the run files being written now."""
        return self._writing()

    def mark(self, name: str) -> dict[str, Any] | None:
        """The archive's confirmation of run ``name`` (``<name>.archived``), or None."""
        try:
            with open(self.runs_dir / (name + MARK_SUFFIX), "rb") as f:
                mark = json.loads(f.read(4096))
        except (OSError, ValueError):
            return None
        return mark if isinstance(mark, dict) else None

    # -- listing --------------------------------------------------------------------------

    def listing(self) -> list[dict[str, Any]]:
        """One JSON-ready object per run file, oldest first (see the module docstring)."""
        writing = self._writing()
        files = self.files()
        out = []
        for name, st in files.items():
            finished = name not in writing
            summary = self._summary(name, st) if finished else None
            head = summary or self._head(name, st)
            mark = self.mark(name) if finished else None
            if mark is not None and mark.get("size") != st.st_size:
                mark = None  # confirmed a different content: not archived
            out.append({
                "name": name,
                "bytes": st.st_size,
                "finished": finished,
                "label": head.get("label"),
                "start_time_ns": head.get("start_time_ns"),
                "end_time_ns": summary.get("end_time_ns") if summary else None,
                "truncated": summary.get("truncated") if summary else None,
                "summary": summary,
                "archived": mark,
            })
        with self._lock:  # forget the summaries of deleted runs
            for gone in set(self._summaries) - set(files):
                del self._summaries[gone]
        return out

    def _summary(self, name: str, st: os.stat_result) -> dict[str, Any]:
        stamp = (st.st_size, st.st_mtime_ns)
        with self._lock:
            cached = self._summaries.get(name)
        if cached is not None and cached[0] == stamp and cached[1] is not None:
            return cached[1]
        try:
            summary = RunFile(self.runs_dir / name).summary()
            summary.pop("path", None)
        except RecordingError as err:
            summary = {"error": str(err).replace(str(self.runs_dir) + os.sep, "")}
        with self._lock:
            self._summaries[name] = (stamp, summary)
        return summary

    def _head(self, name: str, st: os.stat_result) -> dict[str, Any]:
        try:
            return RunFile(self.runs_dir / name).info()
        except RecordingError:
            return {}

    # -- chunks and confirmations ---------------------------------------------------------

    def _finished(self, name: str) -> None:
        if name in self._writing():
            raise RecordingError(f"run {name!r} is still being written; fetch it once it is finished "
                                 "(\"finished\": true in piezo/<rig>/runs)")

    def read_chunk(self, name: str, offset: int, length: int) -> tuple[bytes, dict[str, Any]]:
        """Bytes ``[offset, offset + length)`` of finished run ``name`` and their header.

        Raises
        ------
        RecordingError
            Not a run of this folder, still being written, ``offset`` beyond the end,
            ``length`` above ``max_chunk_bytes``, or an I/O error.
        """
        if length > self.config.max_chunk_bytes:
            raise RecordingError(f"length: {length} exceeds runs.max_chunk_bytes = {self.config.max_chunk_bytes}")
        self._finished(name)
        fd = self._open(name)
        try:
            size = os.fstat(fd).st_size
            if offset > size:
                raise RecordingError(f"offset: {offset} is beyond the end of run {name!r} ({size} bytes)")
            data = os.pread(fd, min(length, size - offset), offset)
        except OSError as err:
            raise RecordingError(f"run {name!r}: read failed ({err.strerror or err})") from None
        finally:
            os.close(fd)
        return data, {"name": name, "offset": offset, "length": len(data), "size": size,
                      "crc32": zlib.crc32(data)}

    def file_crc32(self, name: str) -> tuple[int, int]:
        """``(size, crc32)`` of the whole run file ``name`` (read in 1 MiB pieces)."""
        fd = self._open(name)
        crc, size, pos = 0, 0, 0
        try:
            while True:
                data = os.pread(fd, _READ_BYTES, pos)
                if not data:
                    break
                crc = zlib.crc32(data, crc)
                pos += len(data)
            size = pos
        except OSError as err:
            raise RecordingError(f"run {name!r}: read failed ({err.strerror or err})") from None
        finally:
            os.close(fd)
        return size, crc

    def confirm(self, name: str, payload: bytes) -> dict[str, Any]:
        """Record the archive's confirmation of run ``name`` once its size and CRC-32 match.

        Parameters
        ----------
        payload : bytes
            JSON ``{"size": int, "crc32": int, "archive": str}``.

        Raises
        ------
        RecordingError
            A malformed payload, a run not finished or not on this rig, or a size or CRC that
            differs from the rig's copy (nothing is recorded then).
        """
        try:
            claim = json.loads(payload[:4096])
        except ValueError:
            raise RecordingError("archived: the payload is not JSON {\"size\", \"crc32\", \"archive\"}") from None
        if not isinstance(claim, dict) or set(claim) != {"size", "crc32", "archive"}:
            raise RecordingError("archived: expected exactly the keys size, crc32, archive")
        for k in ("size", "crc32"):
            if type(claim[k]) is not int or claim[k] < 0:
                raise RecordingError(f"archived: {k} = {claim[k]!r} is not a non-negative integer")
        if not isinstance(claim["archive"], str) or not 0 < len(claim["archive"]) <= _ARCHIVE_MAX:
            raise RecordingError(f"archived: archive must be a name of 1 to {_ARCHIVE_MAX} characters")
        self._finished(name)
        size, crc = self.file_crc32(name)
        if (size, crc) != (claim["size"], claim["crc32"]):
            raise RecordingError(f"archived: run {name!r} here is {size} bytes with CRC-32 {crc:08x}, the archive "
                                 f"claims {claim['size']} bytes with CRC-32 {claim['crc32']:08x}; not recorded")
        mark = {"size": size, "crc32": crc, "archive": claim["archive"], "time_ns": time.time_ns()}
        target = self.runs_dir / (name + MARK_SUFFIX)
        tmp = target.with_name(f".{target.name}.{threading.get_ident()}.tmp")
        try:
            tmp.write_text(json.dumps(mark))
            os.replace(tmp, target)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            raise RecordingError(f"archived: cannot record the confirmation of {name!r}: {err.strerror or err}") from None
        log.info("run %s confirmed archived by %s (%d bytes, CRC-32 %08x)", name, claim["archive"], size, crc)
        if self.on_confirmed is not None:
            self.on_confirmed()
        return mark

    # -- Zenoh queryables (Zenoh threads) -------------------------------------------------

    def declare(self, session, prefix: str) -> list:
        """Declare the three queryables under ``prefix`` (``piezo/<rig>``); undeclare each when done."""
        self._prefix = prefix
        return [session.declare_queryable(f"{prefix}/runs", self._on_list),
                session.declare_queryable(f"{prefix}/runs/*", self._on_fetch),
                session.declare_queryable(f"{prefix}/runs/*/archived", self._on_confirm)]

    def _name_of(self, query, suffix: str = "") -> str | None:
        """The run name of a concrete query key; None for a wildcard query (not answered)."""
        text = str(query.key_expr)
        head = self._prefix + "/runs/"
        if not text.startswith(head) or not text.endswith(suffix):
            return None
        name = text[len(head):len(text) - len(suffix)]
        return None if any(c in name for c in "*$?#") else name

    def _on_list(self, query) -> None:
        self._serve(query, lambda: (json_dumps(self.listing(), "runs"), None), f"{self._prefix}/runs")

    def _on_fetch(self, query) -> None:
        name = self._name_of(query)
        if name is None:
            query.drop()
            return

        def chunk():
            offset, length = parse_range(query.parameters, self.config.max_chunk_bytes)
            data, header = self.read_chunk(name, offset, length)
            return data, json.dumps(header)
        self._serve(query, chunk, f"{self._prefix}/runs/{name}")

    def _on_confirm(self, query) -> None:
        name = self._name_of(query, "/archived")
        if name is None:
            query.drop()
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._serve(query, lambda: (json_dumps({"ok": True, "name": name, "archived": self.confirm(name, payload)},
                                               "archived"), None),
                    f"{self._prefix}/runs/{name}/archived")

    def _serve(self, query, work: Callable[[], tuple[Any, str | None]], key: str) -> None:
        """Answer one query with ``work()``'s ``(payload, attachment)`` or an error reply; bounded."""
        import zenoh

        if not self._slots.acquire(blocking=False):
            self._reply_err(query, f"busy: {self.config.max_concurrent_reads} runs queries are being served "
                                   "(runs.max_concurrent_reads); retry")
            query.drop()
            return
        try:
            payload, attachment = work()
            enc = zenoh.Encoding.APPLICATION_OCTET_STREAM if attachment else zenoh.Encoding.APPLICATION_JSON
            query.reply(key, payload, encoding=enc, attachment=attachment)
        except RecordingError as err:
            self._reply_err(query, str(err))
        except Exception as err:  # never leave a query without an answer
            self._reply_err(query, f"internal error: {type(err).__name__}: {err}")
        finally:
            self._slots.release()
            query.drop()

    def _reply_err(self, query, text: str) -> None:
        try:
            query.reply_err(json.dumps({"ok": False, "error": text}))
        except Exception as err:
            log.debug("runs error reply failed: %s", err)
