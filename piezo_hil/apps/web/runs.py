"""The console's Runs panel: a rig's runs listed, fetched, analysed and served, all through Zenoh.

The daemon lists its runs on ``piezo/<rig>/runs`` and serves their bytes on
``piezo/<rig>/runs/<name>`` (:mod:`piezo_hil.service.runs`), so the console works from
another machine: :class:`RunCache` fetches a finished run once
(:func:`~piezo_hil.service.runs_client.fetch_run`, verified) into the console's own
temporary folder, and writes its ``analyze`` report there
(:func:`~piezo_hil.analysis.report.write_report`) on first demand.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

from piezo_hil.errors import PiezoHilError, RecordingError
from piezo_hil.service.runs import RUN_NAME
from piezo_hil.service.runs_client import fetch_run, list_runs

__all__ = ["RunCache"]


class RunCache:
    """Fetched runs and their reports, in a temporary folder removed by :meth:`close`."""

    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="piezo-hil-web-"))
        self._locks: dict[tuple[str, str], threading.Lock] = {}
        self._guard = threading.Lock()

    def _lock(self, rig: str, name: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault((rig, name), threading.Lock())

    @staticmethod
    def listing(session, rig: str) -> list[dict[str, Any]]:
        """The rig's runs, newest first (blocking; raises ``CommandError`` when no daemon answers)."""
        return list(reversed(list_runs(session, rig)))

    def run_file(self, session, rig: str, name: str) -> Path:
        """The fetched MCAP of ``name`` (fetched now if not yet; blocking).

        Raises
        ------
        RecordingError
            Not a run name, unknown, still being written, or a fetch that failed.
        """
        if not RUN_NAME.fullmatch(name):
            raise RecordingError(f"run {name[:80]!r}: not a run file name")
        path = self.root / rig / name
        with self._lock(rig, name):
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                try:
                    fetch_run(session, rig, name, path)
                except PiezoHilError as exc:
                    raise RecordingError(str(exc)) from None
        return path

    def report(self, session, rig: str, name: str) -> Path:
        """The folder of the run's ``analyze`` report (``report.md`` and its figures), made on first demand."""
        from piezo_hil.analysis.report import write_report
        from piezo_hil.analysis.result import AnalysisOptions
        from piezo_hil.analysis.session import analyze_run

        mcap = self.run_file(session, rig, name)
        out = self.root / rig / (name + ".report")
        with self._lock(rig, name + ".report"):
            if not (out / "report.md").exists():
                result = analyze_run(mcap, AnalysisOptions(keep_traces=8))
                write_report([result], out)
        return out

    def close(self) -> None:
        """Remove the temporary folder."""
        shutil.rmtree(self.root, ignore_errors=True)
