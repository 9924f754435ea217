"""The result type of :func:`~piezo_hil.analysis.session.analyze_run`, its options and the JSON object."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezo_hil.errors import ModelError, RecordingError
from piezo_hil.formatting import json_ready

__all__ = ["AnalysisOptions", "RunAnalysis", "build_json"]


@dataclass(frozen=True)
class AnalysisOptions:
    """Tunables of :func:`analyze_run`.

    Attributes
    ----------
    step_window_s : float
        Length of a step's record from its effect sample (s); shorter if the segment is.
    step_final_s : float
        The step's final value is the mean of the last ``step_final_s`` of the record (s).
    step_pre_s : float
        The step's initial value is the mean deflection over this long before it (s).
    band : float
        Settling band, fraction of the step (0.02: 2 %).
    hysteresis_cycles : int
        Whole cycles of a sine kept for the hysteresis loops (the last ones).
    max_trace_samples : int
        Largest kept trace of a sine (points); longer ones are averaged down by an integer
        factor before the hysteresis loops are measured (the bins stay those of the raw
        samples, about 100 samples a bin, so the noise averaging is the same).
    timeline_bins : int
        Largest number of bins of the tracking-error timeline.
    sweep_min_points : int
        Distinct sine frequencies (same shaper and compensation) that make a sweep.
    nfft_s : float
        Welch frame length for trajectories (s, rounded up to a power of two of samples).
    keep_traces : int
        Steps and sines whose samples are kept for plots (0: none; the first ones of
        each distinct setting).
    """

    step_window_s: float = 0.1
    step_final_s: float = 0.02
    step_pre_s: float = 0.001
    band: float = 0.02
    hysteresis_cycles: int = 2
    max_trace_samples: int = 4000
    timeline_bins: int = 2048
    sweep_min_points: int = 3
    nfft_s: float = 0.2
    keep_traces: int = 0

    def __post_init__(self) -> None:
        for name in ("step_window_s", "step_final_s", "nfft_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ModelError(f"{name} = {v!r} must be finite and > 0")
        if not (math.isfinite(self.step_pre_s) and self.step_pre_s >= 0):
            raise ModelError(f"step_pre_s = {self.step_pre_s!r} must be finite and >= 0")
        if not 0 < self.band < 1:
            raise ModelError(f"band = {self.band!r} must be in (0, 1)")
        for name, low in (("hysteresis_cycles", 1), ("max_trace_samples", 100), ("timeline_bins", 16),
                          ("sweep_min_points", 2), ("keep_traces", 0)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= low):
                raise ModelError(f"{name} = {v!r} must be an integer >= {low}")


@dataclass
class RunAnalysis:
    """Figures of one run file.

    Attributes
    ----------
    run : dict
        ``path``, ``rig``, ``label``, ``sample_rate_hz``, ``first_sample``,
        ``last_sample``, ``sample_count``, ``duration_s``, ``truncated``, ``damage``.
    steps, sines, trajectories : list of dict
        One dict per segment (see :func:`analyze_run`).
    harmonic : list of dict
        Harmonic responses (sweeps of sines, broadband trajectories).
    health : dict
        Loop health from ``/stats``, ``/faults`` and the flag bits.
    traces : dict
        Samples kept for plots: ``steps``/``sines`` (segment index -> dict of arrays) and
        ``timeline`` (``t_s``, ``rms_um``, ``peak_um``). Not part of :meth:`to_dict`.
    analysis_s : float
        Wall time of the analysis (s).
    """

    run: dict[str, Any]
    steps: list[dict[str, Any]] = field(default_factory=list)
    sines: list[dict[str, Any]] = field(default_factory=list)
    trajectories: list[dict[str, Any]] = field(default_factory=list)
    harmonic: list[dict[str, Any]] = field(default_factory=list)
    health: dict[str, Any] = field(default_factory=dict)
    traces: dict[str, Any] = field(default_factory=dict)
    analysis_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: the ``run`` fields, then ``steps``, ``sines``, ``trajectories``,
        ``harmonic`` (only when present) and ``health``."""
        out: dict[str, Any] = dict(self.run)
        out.update(steps=self.steps, sines=self.sines, trajectories=self.trajectories)
        if self.harmonic:
            out["harmonic"] = self.harmonic
        out["health"] = self.health
        return json_ready(out, drop_private=True)


def build_json(results: list[RunAnalysis | RecordingError], paths: list[Path]) -> dict[str, Any]:
    """The ``--json`` object: ``runs`` (one entry per file: the :meth:`RunAnalysis.to_dict`
    fields, or ``{"path", "error"}``), and with one readable file its fields at the top level too."""
    runs = [r.to_dict() if isinstance(r, RunAnalysis) else {"path": str(p), "error": str(r)}
            for r, p in zip(results, paths)]
    out: dict[str, Any] = {}
    if len(runs) == 1 and "error" not in runs[0]:
        out.update(runs[0])
    out["runs"] = runs
    return out

