"""Where the loop's output goes: the :class:`LoopSink` protocol and :class:`NullSink`."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

__all__ = ["LoopSink", "NullSink"]


class LoopSink(Protocol):
    """Where the loop's output goes (telemetry, recording). Called on the loop thread only.

    ``on_block`` receives the loop's buffers: copy or serialise them before returning.
    ``open_run`` returns the run file's path, or raises :class:`RecordingError` (the arm or
    cut is refused); a :class:`RecordingError` from ``on_block`` faults the loop.
    """

    def on_block(self, first_sample: int, reference_um: np.ndarray, shaped_um: np.ndarray,
                 voltage_v: np.ndarray, deflection_um: np.ndarray, flags: np.ndarray) -> None: ...

    def prepare_run(self, label: str, models: dict[str, Any]) -> Any:
        """Create the next run file off the loop thread (file system work); returns a token
        for :meth:`open_run` / :meth:`discard_run`, or raises :class:`RecordingError`."""

    def open_run(self, label: str, first_sample: int, models: dict[str, Any], prepared: Any = None) -> str: ...

    def discard_run(self, prepared: Any) -> None:
        """Drop a prepared run that will not be used (its command was refused or withdrawn)."""

    def close_run(self, last_sample: int, reason: str, stats: dict[str, Any]) -> None: ...

    def on_command(self, record: dict[str, Any]) -> None:
        """``record`` = ``{"command": dict, "reply": dict, "sample": int}``."""

    def on_fault(self, fault: dict[str, Any]) -> None: ...

    def on_event(self, event: dict[str, Any]) -> None: ...

    def on_status(self, status: dict[str, Any]) -> None: ...

    def on_stats(self, stats: dict[str, Any]) -> None: ...

    def status_fields(self) -> dict[str, Any]:
        """Extra fields of the status (e.g. the recording's), merged into :meth:`ControlLoop.status`."""


class NullSink:
    """A sink that drops everything (no telemetry, no recording)."""

    def on_block(self, first_sample, reference_um, shaped_um, voltage_v, deflection_um, flags) -> None:
        pass

    def prepare_run(self, label: str, models: dict[str, Any]) -> Any:
        return None

    def open_run(self, label: str, first_sample: int, models: dict[str, Any], prepared: Any = None) -> str:
        return ""

    def discard_run(self, prepared: Any) -> None:
        pass

    def close_run(self, last_sample: int, reason: str, stats: dict[str, Any]) -> None:
        pass

    def on_command(self, record) -> None:
        pass

    def on_fault(self, fault) -> None:
        pass

    def on_event(self, event) -> None:
        pass

    def on_status(self, status) -> None:
        pass

    def on_stats(self, stats) -> None:
        pass

    def status_fields(self) -> dict[str, Any]:
        return {}
