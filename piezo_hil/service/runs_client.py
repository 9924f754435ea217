"""The client side of a rig's runs (:mod:`piezo_hil.service.runs`): list, fetch, confirm, find rigs.

Every function takes an open Zenoh session (a :class:`~piezo_hil.service.client.Client`'s
``session``, or one of :func:`~piezo_hil.service.zenoh_session.open_session`), so one
session serves many rigs through a router.

Examples
--------
::

    from piezo_hil.service.client import Client
    with Client("rig2", "tcp/router:7447") as c:
        runs = list_runs(c.session, "rig2")
        done = [r for r in runs if r["finished"]]
        fetch_run(c.session, "rig2", done[-1]["name"], "archive/rig2/")
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Callable

from piezo_hil.edges.rig import rig_problem
from piezo_hil.errors import CommandError, RecordingError
from piezo_hil.logs import SERVICE
from piezo_hil.service.runs import RUN_NAME

__all__ = ["list_runs", "list_all_runs", "fetch_run", "confirm_archived", "find_rigs", "file_crc32",
           "DEFAULT_CHUNK_BYTES", "FETCH_WINDOW"]

log = logging.getLogger(SERVICE)

DEFAULT_CHUNK_BYTES = 1 << 20
"""Bytes asked per fetch query (the daemon's ``[runs] max_chunk_bytes`` default)."""
FETCH_WINDOW = 4
"""Fetch queries in flight at once (the daemon's ``max_concurrent_reads`` default)."""
_BUSY_RETRY_S = 0.05


def _check_rig(rig: str) -> None:
    problem = rig_problem(rig)
    if problem is not None:
        raise CommandError(problem)


def _error_text(reply) -> str:
    raw = reply.err.payload.to_bytes()
    try:
        return str(json.loads(raw).get("error", raw[:200]))
    except (ValueError, AttributeError):
        return raw[:200].decode("utf-8", "replace")


def list_runs(session, rig: str, timeout: float = 5.0) -> list[dict[str, Any]]:
    """The runs of ``rig``, oldest first, as its daemon lists them on ``piezo/<rig>/runs``.

    Each is a dict with ``name``, ``bytes``, ``finished``, ``label``, ``start_time_ns``,
    ``end_time_ns``, ``truncated``, ``summary``, ``archived`` (docs/archive.md).

    Raises
    ------
    CommandError
        ``rig`` is not a rig name, no daemon answered within ``timeout`` s, or it refused.
    """
    _check_rig(rig)
    return _list(session, f"piezo/{rig}/runs", timeout)[rig]


def list_all_runs(session, timeout: float = 5.0) -> dict[str, list[dict[str, Any]]]:
    """Every reachable rig's runs (one wildcard query ``piezo/*/runs``): rig -> runs."""
    return _list(session, "piezo/*/runs", timeout, wildcard=True)


def _list(session, selector: str, timeout: float, wildcard: bool = False) -> dict[str, list[dict[str, Any]]]:
    import zenoh

    out: dict[str, list[dict[str, Any]]] = {}
    errors = []
    for attempt in range(20):
        busy = False
        for reply in session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                text = _error_text(reply)
                busy = busy or text.startswith("busy")
                errors.append(text)
                continue
            rig = str(reply.ok.key_expr).split("/")[1]
            runs = json.loads(reply.ok.payload.to_bytes())
            if not isinstance(runs, list):
                raise CommandError(f"{reply.ok.key_expr}: expected a JSON list of runs, got {type(runs).__name__}")
            out[rig] = runs
        if out or wildcard or not busy:
            break
        errors.clear()
        time.sleep(_BUSY_RETRY_S * (attempt + 1))
    if not out and not wildcard:
        why = f"refused: {errors[0]}" if errors else f"no daemon answered within {timeout:g} s"
        raise CommandError(f"{selector}: {why}")
    return out


def find_rigs(session, timeout: float = 2.0) -> list[str]:
    """Names of the rigs whose liveliness token ``piezo/<rig>/alive`` is reachable, sorted."""
    rigs = set()
    for reply in session.liveliness().get("piezo/*/alive", timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3 and rig_problem(parts[1]) is None:
                rigs.add(parts[1])
    return sorted(rigs)


def file_crc32(path: str | os.PathLike) -> tuple[int, int]:
    """``(size, crc32)`` of a file, read in 1 MiB pieces."""
    crc, size = 0, 0
    with open(path, "rb") as f:
        while data := f.read(1 << 20):
            crc = zlib.crc32(data, crc)
            size += len(data)
    return size, crc


class _Chunks:
    """Fetch queries of one run, ``window`` in flight, each verified and retried on its own."""

    def __init__(self, session, key: str, chunk_bytes: int, timeout: float, retries: int,
                 on_chunk: Callable[[int, bytes], bytes] | None, stats: dict[str, Any]) -> None:
        self.session, self.key, self.chunk_bytes, self.timeout = session, key, chunk_bytes, timeout
        self.retries, self.on_chunk, self.stats = retries, on_chunk, stats
        self.size: int | None = None

    def request(self, offset: int):
        import zenoh

        return self.session.get(f"{self.key}?offset={offset};length={self.chunk_bytes}", timeout=self.timeout,
                                consolidation=zenoh.ConsolidationMode.NONE)

    def receive(self, offset: int, pending) -> bytes:
        """The verified bytes at ``offset``: from ``pending``'s reply, or asked again up to ``retries`` times."""
        problem = "?"
        for attempt in range(self.retries + 1):
            rx = pending if attempt == 0 else self.request(offset)
            problem = self._verify(offset, rx)
            if isinstance(problem, bytes):
                return problem
            if problem.startswith("refused:") and "busy" not in problem:
                break
            self.stats["retries"] += 1
            log.warning("%s at offset %d: %s; asking again (%d of %d)", self.key, offset, problem, attempt + 1,
                        self.retries)
            if "busy" in problem:
                time.sleep(_BUSY_RETRY_S * (attempt + 1))
        raise RecordingError(f"{self.key}: chunk at offset {offset}: {problem}")

    def _verify(self, offset: int, rx) -> bytes | str:
        replies = list(rx)
        if not replies:
            return f"no reply within {self.timeout:g} s"
        reply = replies[0]
        if reply.ok is None:
            return f"refused: {_error_text(reply)}"
        try:
            header = json.loads(reply.ok.attachment.to_bytes())
        except (AttributeError, ValueError):
            return "the reply has no JSON header"
        data = reply.ok.payload.to_bytes()
        if self.on_chunk is not None:  # test hook: corrupt a chunk in flight
            data = self.on_chunk(offset, data)
        if self.size is None:
            self.size = header.get("size")
        want = None if self.size is None else min(self.chunk_bytes, self.size - offset)
        if header.get("offset") != offset or header.get("size") != self.size:
            return (f"the reply is for offset {header.get('offset')} of a {header.get('size')}-byte file, "
                    f"expected offset {offset} of {self.size} bytes (the file changed?)")
        if len(data) != header.get("length") or len(data) != want:
            return f"{len(data)} bytes received, header says {header.get('length')}, expected {want}"
        crc = zlib.crc32(data)
        if crc != header.get("crc32"):
            self.stats["damaged"] += 1
            return f"CRC-32 {crc:08x} of the bytes received differs from the rig's {header.get('crc32', 0):08x}"
        return data


def fetch_run(session, rig: str, name: str, dest: str | os.PathLike, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
              timeout: float = 10.0, retries: int = 3, window: int = FETCH_WINDOW,
              on_chunk: Callable[[int, bytes], bytes] | None = None,
              stats: dict[str, Any] | None = None) -> Path:
    """Fetch finished run ``name`` of ``rig`` into ``dest`` through Zenoh, verified, atomically.

    Chunks of ``chunk_bytes`` are asked for ``window`` at a time; each reply's offset, length,
    file size and CRC-32 are checked, a damaged or missing chunk is asked again up to
    ``retries`` times, and the file appears under its final name only once complete (a
    ``.part`` file is written, synced and renamed).

    Parameters
    ----------
    dest : str or Path
        An existing folder (the file keeps ``name``) or the file's path (its folder is created).
    on_chunk : callable, optional
        ``on_chunk(offset, data) -> data`` applied to each chunk as received, before it is
        verified: the test hook that corrupts a chunk in flight.
    stats : dict, optional
        Filled with ``bytes``, ``chunks``, ``retries``, ``damaged``, ``seconds``.

    Returns
    -------
    Path
        The fetched file.

    Raises
    ------
    CommandError
        Not a rig name, or not a run file name.
    RecordingError
        A chunk still bad after ``retries``, a refusal (unknown run, still being written),
        or the file cannot be written.
    """
    _check_rig(rig)
    if not RUN_NAME.fullmatch(name):
        raise CommandError(f"run {name[:80]!r}: not a run file name")
    if not 4096 <= chunk_bytes <= 16 << 20:
        raise CommandError(f"chunk_bytes: {chunk_bytes} outside [4096, {16 << 20}]")
    dest = Path(dest)
    target = dest / name if dest.is_dir() else dest
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.part")
    st = stats if stats is not None else {}
    st.update(bytes=0, chunks=0, retries=0, damaged=0, seconds=0.0)
    t0 = time.perf_counter()
    chunks = _Chunks(session, f"piezo/{rig}/runs/{name}", chunk_bytes, timeout, retries, on_chunk, st)
    try:
        with open(part, "wb") as f:
            f.write(chunks.receive(0, chunks.request(0)))
            st["chunks"] = 1
            size = chunks.size or 0
            pending: collections.deque = collections.deque()
            next_offset = f.tell()
            while next_offset < size or pending:
                while len(pending) < max(1, window) and next_offset < size:
                    pending.append((next_offset, chunks.request(next_offset)))
                    next_offset += chunk_bytes
                offset, rx = pending.popleft()
                f.write(chunks.receive(offset, rx))
                st["chunks"] += 1
            if f.tell() != size:
                raise RecordingError(f"piezo/{rig}/runs/{name}: {f.tell()} bytes written, the rig has {size}")
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, target)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    st["bytes"], st["seconds"] = size, time.perf_counter() - t0
    return target


def confirm_archived(session, rig: str, name: str, size: int, crc32: int, archive: str,
                     timeout: float = 30.0) -> dict[str, Any]:
    """Tell ``rig`` that run ``name`` is archived as ``size`` bytes with ``crc32``.

    The daemon checks both against its copy (a whole-file read) and records the
    confirmation; only confirmed runs are pruned by its retention.

    Returns
    -------
    dict
        The recorded confirmation (``size``, ``crc32``, ``archive``, ``time_ns``).

    Raises
    ------
    CommandError
        No reply (or access denied: Zenoh drops the query), or the daemon refused
        (size or CRC differ, unknown run).
    """
    _check_rig(rig)
    body = json.dumps({"size": int(size), "crc32": int(crc32), "archive": archive})
    key = f"piezo/{rig}/runs/{name}/archived"
    for attempt in range(20):
        replies = list(session.get(key, payload=body, timeout=timeout))
        if not replies:
            raise CommandError(f"{key}: no reply within {timeout:g} s (no daemon, or not allowed to confirm)")
        reply = replies[0]
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["archived"]
        text = _error_text(reply)
        if not text.startswith("busy"):
            raise CommandError(f"{key}: refused: {text}")
        time.sleep(_BUSY_RETRY_S * (attempt + 1))
    raise CommandError(f"{key}: refused: {text}")
