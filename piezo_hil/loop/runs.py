"""Run cutting: the run file open now, the ones prepared for commands, and the sink calls for them.

A run file is created off the loop thread when a command that opens one arrives
(:meth:`Runs.prepare`: creating a file and checking the folder can take tens of ms), used
when the loop applies the command (:meth:`Runs.open`), or dropped if the command is
refused or withdrawn (:meth:`Runs.discard`). The loop hands its samples on before any of
these calls, so a run starts and ends exactly at a block boundary.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.edges.modelfile import model_to_dict
from piezo_hil.loop.sink import LoopSink
from piezo_hil.loop.stats import LoopCounters

__all__ = ["PreparedRun", "Runs"]

log = logging.getLogger("piezo_hil.loop")


class PreparedRun:
    """A run file the sink created for a command, before the loop applies the command."""

    __slots__ = ("token", "label", "model", "used")

    def __init__(self, token: Any, label: str, model: CompensationModel) -> None:
        self.token, self.label, self.model, self.used = token, label, model, False


class Runs:
    """The loop's runs over one sink (``prepare`` on any thread, the rest on the loop thread).

    Parameters
    ----------
    sink : LoopSink
        Where the runs are written.
    counters : LoopCounters
        ``sink_errors`` counts the calls that failed.
    """

    def __init__(self, sink: LoopSink, counters: LoopCounters) -> None:
        self._sink = sink
        self._count = counters
        self.current: dict[str, Any] | None = None
        """``{"path", "label", "first_sample"}`` of the open run, or None."""
        self.session_label = "run"
        """The label of the last ``arm``: ``run_stop`` cuts to a run of that label."""

    @property
    def path(self) -> str | None:
        """The open run's path, or None."""
        return self.current["path"] if self.current else None

    def prepare(self, label: str, model: CompensationModel) -> PreparedRun | None:
        """The next run file, created on the caller's thread; None if the sink prepares none."""
        token = self._sink.prepare_run(label, {"compensation": model_to_dict(model)})
        return None if token is None else PreparedRun(token, label, model)

    def open(self, label: str, k: int, model: CompensationModel, prepared: PreparedRun | None = None) -> str:
        """Open a run from sample ``k`` (the prepared file if it fits); raises :class:`RecordingError`."""
        models = {"compensation": model_to_dict(model)}
        token = None
        if prepared is not None and prepared.label == label and prepared.model is model:
            token, prepared.used = prepared.token, True
        sink = self._sink
        path = sink.open_run(label, k, models, token) if token is not None else sink.open_run(label, k, models)
        self.current = {"path": str(path), "label": label, "first_sample": k}
        return str(path)

    def close(self, last_sample: int, reason: str, stats: Callable[[], dict[str, Any]]) -> None:
        """Close the open run (if any) at ``last_sample`` with the loop's ``stats()``; never raises."""
        if self.current is None:
            return
        run, self.current = self.current, None
        try:
            self._sink.close_run(last_sample, reason, stats())
        except Exception as err:
            self._count.sink_errors += 1
            log.error("closing run %s failed: %s", run.get("path"), err)

    def discard(self, prepared: Any) -> None:
        """Drop ``prepared`` if it is a run file no command used; never raises."""
        if isinstance(prepared, PreparedRun) and not prepared.used:
            prepared.used = True
            try:
                self._sink.discard_run(prepared.token)
            except Exception as err:
                self._count.sink_errors += 1
                log.error("discarding a prepared run failed: %r", err)
