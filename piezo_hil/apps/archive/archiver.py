"""``piezo-hil archive``: copy every rig's finished runs into an archive folder, verified and indexed.

One pass (:meth:`Archiver.run_pass`): find the rigs by their liveliness tokens
(``piezo/<rig>/alive``), list each rig's runs (``piezo/<rig>/runs``), and for each finished
run not yet in the index:

1. fetch it in verified chunks (:func:`~piezo_hil.service.runs_client.fetch_run`: each
   chunk's size and CRC-32 checked, a damaged chunk asked again) into ``<dir>/<rig>/.incoming``;
2. check the whole file's size against the listing and read it back with the mcap library,
   checking every chunk's CRC (:func:`~piezo_hil.apps.archive.figures.verify_mcap`); every
   transfer chunk arrived intact by then, so a file that fails is damaged on the rig: it is
   kept as ``.incoming/<name>.rejected``, reported, and not confirmed;
3. move it to ``<dir>/<rig>/<name>``, analyse it (``piezo-hil analyze``'s figures) and write
   its row and its steps into ``<dir>/index.sqlite`` (:mod:`~piezo_hil.apps.archive.index`);
4. confirm it to the rig (``piezo/<rig>/runs/<name>/archived`` with its size and CRC-32),
   which records the confirmation beside its copy: only confirmed runs are ever deleted by
   the rig's retention. A run already indexed whose confirmation the rig lacks (a lost
   reply, a rig reinstalled) is confirmed again without a new transfer.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable

from piezo_hil.apps.archive.figures import run_figures, verify_mcap
from piezo_hil.apps.archive.index import INDEX_NAME, ArchiveIndex, utc_text
from piezo_hil.errors import PiezoHilError, RecordingError
from piezo_hil.logs import SERVICE
from piezo_hil.service.runs_client import DEFAULT_CHUNK_BYTES, confirm_archived, fetch_run, file_crc32, find_rigs
from piezo_hil.service.runs_client import list_runs

__all__ = ["Archiver", "default_archive_name"]

log = logging.getLogger(SERVICE)


def default_archive_name(archive_dir: str | Path) -> str:
    """``<host>:<absolute dir>``: who stores the runs, as recorded by each rig (at most 200 characters)."""
    return f"{socket.gethostname()}:{Path(archive_dir).resolve()}"[:200]


class Archiver:
    """Archive the finished runs of the rigs reachable through ``session`` into ``archive_dir``.

    Parameters
    ----------
    session : zenoh.Session
        An open session (through the lab's router, or to a rig directly).
    archive_dir : str or Path
        Created if missing; holds ``<rig>/<name>`` files and ``index.sqlite``.
    name : str, optional
        This archive's name in the rigs' confirmations (default :func:`default_archive_name`).
    chunk_bytes, retries, timeout :
        Of each fetch (:func:`~piezo_hil.service.runs_client.fetch_run`).
    on_chunk : callable, optional
        Passed to ``fetch_run``: the test hook that corrupts a chunk in flight.
    rigs : list of str, optional
        Only these rigs (default: every rig found).
    """

    def __init__(self, session, archive_dir: str | Path, *, name: str | None = None,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, retries: int = 3, timeout: float = 10.0,
                 on_chunk: Callable[[int, bytes], bytes] | None = None, rigs: list[str] | None = None) -> None:
        self.session = session
        self.dir = Path(archive_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name or default_archive_name(self.dir)
        self.chunk_bytes, self.retries, self.timeout = chunk_bytes, retries, timeout
        self.on_chunk = on_chunk
        self.rigs = rigs
        self.index = ArchiveIndex(self.dir / INDEX_NAME)

    def close(self) -> None:
        """Close the index."""
        self.index.close()

    # -- one pass ------------------------------------------------------------------------

    def run_pass(self) -> list[dict[str, Any]]:
        """Archive what is new on every rig; one report per run handled (``action``: ``archived``,
        ``confirmed`` (already stored, confirmation renewed), or ``error`` with its message)."""
        rigs = self.rigs if self.rigs is not None else find_rigs(self.session, timeout=min(self.timeout, 5.0))
        reports = []
        for rig in rigs:
            try:
                runs = list_runs(self.session, rig, timeout=self.timeout)
            except PiezoHilError as err:
                reports.append({"rig": rig, "action": "error", "error": str(err)})
                log.warning("archive: cannot list the runs of rig %s: %s", rig, err)
                continue
            for entry in runs:
                if not entry.get("finished"):
                    continue
                try:
                    report = self.archive_run(rig, entry)
                except PiezoHilError as err:
                    report = {"rig": rig, "name": entry.get("name"), "action": "error", "error": str(err)}
                    log.error("archive: run %s of rig %s: %s", entry.get("name"), rig, err)
                if report is not None:
                    reports.append(report)
        return reports

    def run_forever(self, interval_s: float, stop: threading.Event) -> None:
        """:meth:`run_pass` every ``interval_s`` until ``stop`` is set."""
        while not stop.is_set():
            for r in self.run_pass():
                log.info("archive: %s", r)
            stop.wait(interval_s)

    # -- one run --------------------------------------------------------------------------

    def archive_run(self, rig: str, entry: dict[str, Any]) -> dict[str, Any] | None:
        """Fetch, verify, store, index and confirm one finished run; None if nothing was to do.

        Raises
        ------
        RecordingError
            A chunk still damaged after ``retries``, a file that fails verification, or one
            that cannot be stored.
        """
        name = entry["name"]
        known = self.index.get(rig, name)
        if known is not None and known["bytes"] == entry["bytes"] and (self.dir / known["path"]).is_file():
            mark = entry.get("archived")
            if mark is not None and mark.get("crc32") == known["crc32"] and mark.get("size") == known["bytes"]:
                return None
            confirm_archived(self.session, rig, name, known["bytes"], known["crc32"], self.name, timeout=self.timeout)
            return {"rig": rig, "name": name, "action": "confirmed", "bytes": known["bytes"]}
        incoming = self.dir / rig / ".incoming"
        incoming.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        stats: dict[str, Any] = {}
        part = fetch_run(self.session, rig, name, incoming / name, chunk_bytes=self.chunk_bytes,
                         retries=self.retries, timeout=self.timeout, on_chunk=self.on_chunk, stats=stats)
        report: dict[str, Any] = {"rig": rig, "name": name, "action": "archived", "retries": stats["retries"],
                                  "damaged": stats["damaged"], "fetch_s": stats["seconds"]}
        t1 = time.perf_counter()
        try:  # every chunk arrived intact: a failure here is the rig's file itself (kept for a look)
            size, crc = file_crc32(part)
            if size != entry["bytes"]:
                raise RecordingError(f"run {name} of rig {rig}: {size} bytes fetched, the rig lists {entry['bytes']}")
            report["chunks"] = verify_mcap(part, truncated=bool(entry.get("truncated")))
        except RecordingError:
            os.replace(part, part.with_name(name + ".rejected"))
            raise
        report["verify_s"] = time.perf_counter() - t1
        final = self.dir / rig / name
        os.replace(part, final)
        t2 = time.perf_counter()
        fields, steps, sines = run_figures(final)
        report["analyze_s"] = time.perf_counter() - t2
        summary = entry.get("summary") or {}
        row = {
            "rig": rig, "name": name, "label": entry.get("label"), "start_time": utc_text(entry.get("start_time_ns")),
            "start_time_ns": entry.get("start_time_ns"), "end_time_ns": entry.get("end_time_ns"),
            "duration_s": summary.get("duration_s"), "sample_rate_hz": summary.get("sample_rate_hz"),
            "sample_count": summary.get("sample_count"), "bytes": size, "crc32": crc, "chunks": report["chunks"],
            "truncated": entry.get("truncated"), "damage": summary.get("damage"),
            "path": str(final.relative_to(self.dir)), "archived_time": utc_text(time.time_ns()), **fields,
        }
        self.index.put(row, steps, sines)
        confirm_archived(self.session, rig, name, size, crc, self.name, timeout=max(self.timeout, 30.0))
        report.update(bytes=size, crc32=crc, seconds=time.perf_counter() - t0, steps=len(steps))
        return report
