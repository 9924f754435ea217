"""Retention of the run folder: delete the oldest runs the archive confirmed, never another.

``[runs] retention_gb`` (total size of the run files) and ``keep_free_gb`` (free space on the
run folder's disk) are checked every ``prune_interval_s`` and after every archive
confirmation, on a thread of their own (``piezo-hil-runs``), never the loop's. The same
thread refreshes, every :data:`DISK_REFRESH_S`, the ``runs_disk`` figures the status shows
(:meth:`Retention.disk` only returns the last ones, so the loop thread never touches the disk).
"""

from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any

from piezo_hil.edges.config import RunsConfig
from piezo_hil.logs import SERVICE, Throttle
from piezo_hil.service.runs import MARK_SUFFIX, RunCatalog

__all__ = ["Retention", "DISK_REFRESH_S"]

log = logging.getLogger(SERVICE)

DISK_REFRESH_S = 5.0
"""How often the ``runs_disk`` status figures are refreshed (and retention checked at most)."""


class Retention:
    """Prune ``catalog``'s folder to the limits of ``config`` and keep the disk figures.

    Parameters
    ----------
    catalog : RunCatalog
        The run folder, its confirmations and the runs being written.
    config : RunsConfig, optional
        The limits (none by default: nothing is ever deleted).
    """

    def __init__(self, catalog: RunCatalog, config: RunsConfig | None = None) -> None:
        self.catalog = catalog
        self.config = config or RunsConfig()
        self._prune_lock = threading.Lock()
        self._disk: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._throttle = Throttle(interval_s=300.0)

    def prune(self) -> list[str]:
        """Delete the oldest confirmed runs while over ``retention_gb`` or under ``keep_free_gb``.

        A run the archive has not confirmed (or confirmed with another size), or one being
        written, is never deleted. Returns the deleted names; refreshes :meth:`disk`.
        """
        cfg = self.config
        with self._prune_lock:
            files = self.catalog.files()
            deleted: list[str] = []
            if cfg.retention_gb is not None or cfg.keep_free_gb is not None:
                total = sum(st.st_size for st in files.values())
                free = self._free_bytes()
                limit = None if cfg.retention_gb is None else cfg.retention_gb * 1e9
                keep = None if cfg.keep_free_gb is None else cfg.keep_free_gb * 1e9
                writing = self.catalog.writing()

                def over() -> bool:
                    return (limit is not None and total > limit) or (keep is not None and free is not None
                                                                     and free < keep)
                for name, st in files.items():
                    if not over():
                        break
                    mark = self.catalog.mark(name)
                    if name in writing or mark is None or mark.get("size") != st.st_size:
                        continue
                    try:
                        (self.catalog.runs_dir / name).unlink()
                        (self.catalog.runs_dir / (name + MARK_SUFFIX)).unlink(missing_ok=True)
                    except OSError as err:
                        log.error("retention: cannot delete run %s: %s", name, err)
                        continue
                    deleted.append(name)
                    total -= st.st_size
                    if free is not None:
                        free += st.st_size
                    log.info("retention: deleted run %s (%d bytes, archived by %s)", name, st.st_size,
                             mark.get("archive"))
                if over():
                    self._throttle.log(log, logging.WARNING, "retention: %.3f GB of runs, %s free: the limit "
                                       "is not met and every run left is unarchived or being written",
                                       total / 1e9, "?" if free is None else f"{free / 1e9:.3f} GB")
            for name in deleted:
                files.pop(name, None)
            self._refresh_disk(files)
            return deleted

    def _free_bytes(self) -> int | None:
        try:
            return shutil.disk_usage(self._existing_dir()).free
        except OSError:
            return None

    def _existing_dir(self) -> Path:
        p = self.catalog.runs_dir.absolute()
        while not p.exists() and p != p.parent:
            p = p.parent
        return p

    def _refresh_disk(self, files: dict[str, os.stat_result]) -> None:
        try:
            usage = shutil.disk_usage(self._existing_dir())
            free, total = usage.free, usage.total
        except OSError:
            free = total = None
        archived = sum(1 for name, st in files.items() if (m := self.catalog.mark(name)) and m.get("size") == st.st_size)
        self._disk = {"free_bytes": free, "total_bytes": total, "runs": len(files),
                      "run_bytes": sum(st.st_size for st in files.values()), "archived": archived,
                      "unarchived": len(files) - archived, "checked_time": time.time()}

    def disk(self) -> dict[str, Any] | None:
        """The run folder's disk as last checked (status field ``runs_disk``); never touches the disk."""
        return self._disk

    def start(self) -> None:
        """Check retention and the disk now, then every :data:`DISK_REFRESH_S` on a thread of its own."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._main, name="piezo-hil-runs", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End the retention thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None

    def _main(self) -> None:
        last_prune = -float("inf")
        while True:
            try:
                now = time.monotonic()
                if now - last_prune >= self.config.prune_interval_s:
                    last_prune = now
                    self.prune()
                else:
                    self._refresh_disk(self.catalog.files())
            except Exception as err:  # the thread must not die: status would go stale
                self._throttle.log(log, logging.ERROR, "runs folder check failed: %s", err)
            if self._stop.wait(min(DISK_REFRESH_S, self.config.prune_interval_s)):
                return
