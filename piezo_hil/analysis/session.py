"""``piezo-hil analyze RUN.mcap [RUN2.mcap ...]``: figures of recorded runs.

One run file is read in two streaming passes: a scan (no sample decoding) for the
commands, faults and statistics, then one pass over the sample blocks, which feeds each
block to the collectors of the segments it overlaps (:mod:`.segments`). A collector
keeps only what its figures need, so memory does not grow with the run's length:

- a step keeps its first ``step_window_s`` (default 100 ms, or less if the next command
  comes first) and ~1 ms before it;
- a sine keeps its last one or two whole cycles of (U, deflection, reference), averaged
  down to at most ``max_trace_samples`` points, and accumulates the least-squares sine
  fit and the tracking error over the last half of its whole cycles;
- a trajectory accumulates its tracking error and a Welch cross-spectrum;
- the whole run accumulates a tracking-error timeline of at most ``timeline_bins`` bins
  and a histogram of the flag bits.

A run cut short by a crash is analysed up to its last complete chunk; its
``truncated``/``damage`` fields say what was lost.

``--json`` prints one object::

    {"runs": [RUN, ...],            # one entry per file, in the order given
     ...RUN's keys...}              # only with exactly one readable file: its keys at the top too

    RUN = {"path", "rig", "label", "sample_rate_hz", "first_sample", "last_sample",
           "sample_count", "duration_s", "truncated", "damage", "commands", "segments",
           "steps": [STEP, ...], "sines": [SINE, ...], "trajectories": [...],
           "harmonic": [...],       # only when a sweep or a broadband trajectory is present
           "health": {...}}
    or {"path", "error"} for a file that cannot be read

with STEP, SINE, harmonic and health fields as listed in :func:`analyze_run`. Numbers
that do not exist (an unsettled step's settling time, a figure that could not be
computed) are ``null``; such a row carries an ``error`` or ``note`` string. Exit status:
0, or 2 if a file could not be read (the others are still analysed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ..errors import ModelError, PiezoHilError, RecordingError
from .harmonic import CrossSpectrum, GainPhase, SineFit, harmonic_response
from .metrics import step_metrics
from .segments import Segment, find_segments, initial_settings

__all__ = [
    "AnalysisOptions",
    "RunAnalysis",
    "analyze_run",
    "analyze_files",
    "run_segments",
    "segment_samples",
    "format_tables",
    "configure_analyze",
    "run_analyze",
]

_LATE_BIT, _SENSOR_BIT, _FAULT_BIT = 1 << 7, 1 << 4, 1 << 5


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
        return _finite(out)


# ---------------------------------------------------------------------------- collectors
class _Collector:
    """Wants samples ``[lo, hi)``: ``begin()`` when the pass reaches ``lo`` (allocates),
    ``feed()`` with block slices in order, then ``result()`` (releases the buffers)."""

    lo: int
    hi: int

    def begin(self) -> None:
        """Allocate the buffers (only for the collectors active now: memory stays bounded)."""

    def feed(self, k0: int, ref: np.ndarray, shaped: np.ndarray, volt: np.ndarray, defl: np.ndarray) -> None:
        raise NotImplementedError

    def result(self) -> dict[str, Any]:
        raise NotImplementedError


def _base_row(seg: Segment, first_sample: int, fs: float) -> dict[str, Any]:
    return {
        "index": seg.index,
        "start_sample": seg.start_sample,
        "stop_sample": seg.stop_sample,
        "start_time_s": (seg.start_sample - first_sample) / fs,
        "duration_s": seg.length / fs,
        "end_reason": seg.end_reason,
        "shaper": seg.shaper,
        "hysteresis_compensation": seg.hysteresis_compensation,
        "changes": list(seg.changes),
    }


class _Step(_Collector):
    def __init__(self, seg: Segment, fs: float, opt: AnalysisOptions, first_sample: int, keep: bool) -> None:
        self.seg, self.fs, self.opt, self.keep = seg, fs, opt, keep
        self.row = _base_row(seg, first_sample, fs)
        pre = int(round(opt.step_pre_s * fs))
        self.lo = max(first_sample, seg.start_sample - max(pre, 1))
        self.hi = min(seg.stop_sample, seg.start_sample + max(2, int(round(opt.step_window_s * fs))))
        self.trace = None

    def begin(self) -> None:
        n = self.hi - self.lo
        self.ref = np.full(n, np.nan)
        self.defl = np.full(n, np.nan)

    def feed(self, k0, ref, shaped, volt, defl) -> None:
        i = k0 - self.lo
        self.ref[i : i + len(ref)] = ref
        self.defl[i : i + len(defl)] = defl

    def result(self) -> dict[str, Any]:
        if not hasattr(self, "ref"):
            self.begin()
        try:
            return self._result()
        finally:
            del self.ref, self.defl

    def _result(self) -> dict[str, Any]:
        seg, fs, opt = self.seg, self.fs, self.opt
        target = float(seg.command["target_um"])
        k = seg.start_sample - self.lo  # index of the effect sample
        row = self.row
        row.update(target_um=target, window_ms=1e3 * (self.hi - seg.start_sample) / fs, band_percent=100 * opt.band)
        pre_y, pre_r = self.defl[:k], self.ref[:k]
        y_all = self.defl[k:]
        t_all = np.arange(y_all.shape[0]) / fs
        ok = np.isfinite(y_all)
        row["start_reference_um"] = float(pre_r[-1]) if k and np.isfinite(pre_r[-1]) else None
        if np.any(np.isfinite(pre_y)):
            initial = float(np.nanmean(pre_y))
        elif ok.any():
            initial = float(y_all[ok][0])
        else:
            initial = math.nan
        row["start_um"] = initial
        row["step_um"] = target - initial
        t, y = t_all[ok], y_all[ok]
        n_final = max(1, int(round(opt.step_final_s * fs)))
        fields = ("overshoot_percent", "settling_time_ms", "rise_time_ms", "peak_um", "peak_time_ms", "final_um",
                  "steady_state_error_um", "residual_vibration_um", "residual_vibration_percent")
        row.update({f: None for f in fields})
        if self.keep:
            self.trace = {"t_s": t_all, "deflection_um": y_all.copy(), "reference_um": self.ref[k:].copy(),
                          "target_um": target, "initial_um": initial}
        if y.shape[0] < 4:
            row["error"] = f"only {y.shape[0]} valid deflection samples after the step"
            return row
        before = row["start_reference_um"]
        if before is not None and abs(target - before) <= 1e-4 + 1e-5 * abs(target):
            row["error"] = f"no step: the reference was already at {before:g} um"
            return row
        final = float(np.mean(y[-n_final:]))
        try:
            m = step_metrics(t, y, final=final, band=opt.band, initial=initial)
        except ModelError as exc:
            row["error"] = str(exc)
            return row
        size = abs(final - initial)
        settling = m.settling_time_s
        if settling > t[-1] - opt.step_final_s:  # still moving where the final value is estimated
            settling = math.inf
        row.update(
            overshoot_percent=m.overshoot_percent,
            settling_time_ms=1e3 * settling,
            rise_time_ms=1e3 * m.rise_time_s,
            peak_um=m.peak,
            peak_time_ms=1e3 * m.peak_time_s,
            final_um=final,
            steady_state_error_um=final - target,
            residual_vibration_um=m.residual_vibration,
            residual_vibration_percent=100.0 * m.residual_vibration / size if size > 0 else None,
        )
        if math.isinf(settling):
            row["note"] = (f"not settled within the {row['window_ms']:.1f} ms record (before its last "
                           f"{1e3 * opt.step_final_s:g} ms, which give the final value)")
        return row


class _Stats:
    """Tracking-error accumulator (deflection - reference) over finite samples."""

    def __init__(self) -> None:
        self.n = 0
        self.sum_sq = 0.0
        self.peak = 0.0
        self.rmin, self.rmax = math.inf, -math.inf

    def add(self, ref: np.ndarray, defl: np.ndarray) -> None:
        e = defl.astype(np.float64) - ref
        ok = np.isfinite(e)
        if not ok.all():
            e = e[ok]
        if e.size:
            self.n += e.size
            self.sum_sq += float(np.dot(e, e))
            self.peak = max(self.peak, float(np.max(np.abs(e))))
        if ref.size:
            self.rmin = min(self.rmin, float(np.min(ref)))
            self.rmax = max(self.rmax, float(np.max(ref)))

    def fields(self) -> dict[str, Any]:
        rng = self.rmax - self.rmin if self.rmax >= self.rmin else 0.0
        rms = math.sqrt(self.sum_sq / self.n) if self.n else None
        pct = (lambda v: 100.0 * v / rng if (v is not None and rng > 0) else None)
        return {"tracking_rms_um": rms, "tracking_peak_um": self.peak if self.n else None,
                "tracking_rms_percent": pct(rms), "tracking_peak_percent": pct(self.peak if self.n else None),
                "reference_range_um": rng}


class _Averager:
    """Average ``[lo, hi)`` down by an integer factor into preallocated bins."""

    def __init__(self, lo: int, hi: int, max_points: int, n_signals: int) -> None:
        self.lo, self.hi = lo, hi
        self.factor = max(1, math.ceil((hi - lo) / max_points))
        nb = math.ceil((hi - lo) / self.factor)
        self.sums = np.zeros((n_signals, nb))
        self.counts = np.zeros((n_signals, nb))

    def add(self, k0: int, *signals: np.ndarray) -> None:
        a, b = max(k0, self.lo), min(k0 + len(signals[0]), self.hi)
        if b <= a:
            return
        idx = (np.arange(a, b) - self.lo) // self.factor
        base = int(idx[0])
        idx -= base
        for i, s in enumerate(signals):
            v = np.asarray(s[a - k0 : b - k0], dtype=np.float64)
            ok = np.isfinite(v)
            n = int(idx[-1]) + 1
            self.sums[i, base : base + n] += np.bincount(idx[ok], v[ok], minlength=n)
            self.counts[i, base : base + n] += np.bincount(idx[ok], minlength=n)

    def values(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.sums / self.counts


class _Sine(_Collector):
    def __init__(self, seg: Segment, fs: float, opt: AnalysisOptions, first_sample: int, keep: bool) -> None:
        self.seg, self.fs, self.opt, self.keep = seg, fs, opt, keep
        cmd = seg.command
        self.f = float(cmd["frequency_hz"])
        self.period = fs / self.f
        self.row = row = _base_row(seg, first_sample, fs)
        row.update(frequency_hz=self.f, amplitude_um=float(cmd["amplitude_um"]),
                   offset_um=float(cmd.get("offset_um", 0.0)), cycles=float(cmd["cycles"]))
        usable = seg.motion_stop_sample - seg.start_sample
        self.n_cycles = int(math.floor(usable / self.period + 1e-9))
        m = max(1, math.ceil(self.n_cycles / 2))
        h = min(m, opt.hysteresis_cycles)
        self.a0 = seg.start_sample + int(round((self.n_cycles - m) * self.period))
        self.a1 = seg.start_sample + int(round(self.n_cycles * self.period))
        self.h0 = seg.start_sample + int(round((self.n_cycles - h) * self.period))
        self.a0, self.h0 = max(self.a0, seg.start_sample), max(self.h0, seg.start_sample)
        row.update(cycles_whole=self.n_cycles, cycles_analysed=m, analysed_from_sample=self.a0,
                   analysed_to_sample=self.a1)
        self.lo, self.hi = self.a0, self.a1
        self.omega = 2.0 * math.pi * self.f / fs
        self.fit = SineFit(3)
        self.stats = _Stats()
        self.trace = None
        self.avg: _Averager | None = None

    def begin(self) -> None:
        if self.a1 > self.h0:
            self.avg = _Averager(self.h0, self.a1, self.opt.max_trace_samples, 4)

    def feed(self, k0, ref, shaped, volt, defl) -> None:
        j = np.arange(k0 - self.seg.start_sample, k0 - self.seg.start_sample + len(ref), dtype=np.float64)
        r, u, y = (np.asarray(s, dtype=np.float64) for s in (ref, volt, defl))
        ok = np.isfinite(y) & np.isfinite(u)
        if ok.all():
            self.fit.update(self.omega * j, r, u, y)
        else:
            self.fit.update(self.omega * j[ok], r[ok], u[ok], y[ok])
        self.stats.add(r, y)
        if self.avg is not None:
            self.avg.add(k0, r, shaped, u, y)

    def result(self) -> dict[str, Any]:
        try:
            return self._result()
        finally:
            self.avg = None

    def _result(self) -> dict[str, Any]:
        from ..hysteresis import hysteresis_percent

        row = self.row
        row.update(self.stats.fields())
        for name in ("hysteresis_percent", "hysteresis_reference_percent", "hysteresis_shaped_percent", "gain",
                     "gain_db", "phase_deg", "voltage_gain_v_per_um", "voltage_phase_deg", "deflection_offset_um"):
            row[name] = None
        if self.n_cycles < 1:
            have = (self.seg.motion_stop_sample - self.seg.start_sample) / self.period
            row["error"] = f"less than one whole cycle recorded ({have:.2f})"
            return row
        errors = []
        try:
            off, amp = self.fit.result()
            if not abs(amp[0]) > 1e-9:
                raise ModelError(f"the reference has no component at {self.f:g} Hz (amplitude {abs(amp[0]):.3g} um)")
            g = GainPhase.from_complex(self.f, amp[2] / amp[0])
            gu = GainPhase.from_complex(self.f, amp[1] / amp[0])
            row.update(gain=g.gain, gain_db=g.gain_db, phase_deg=g.phase_deg, voltage_gain_v_per_um=gu.gain,
                       voltage_phase_deg=gu.phase_deg, deflection_offset_um=float(off[2]))
            row["_complex_gain"] = complex(amp[2] / amp[0])
        except ModelError as exc:
            errors.append(f"gain/phase: {exc}")
        if self.avg is not None:
            values = self.avg.values()
            r, sh, u, y = values[:, np.all(np.isfinite(values), axis=0)]
            # the bins hysteresis_percent would choose for the raw samples (~100 a bin): the
            # averaged-down trace carries the same information, in fewer points
            n_bins = int(np.clip(int(self.period / 2) // 100, 8, 64))
            planes = [("hysteresis_percent", u), ("hysteresis_reference_percent", r)]
            if not np.array_equal(sh, r):  # without a shaper the shaped plane is the reference plane
                planes.append(("hysteresis_shaped_percent", sh))
            for key, x in planes:
                try:
                    row[key] = hysteresis_percent(x, y, n_bins=n_bins)
                except ModelError as exc:
                    errors.append(f"{key}: {exc}")
            if len(planes) == 2:
                row["hysteresis_shaped_percent"] = row["hysteresis_reference_percent"]
            row["hysteresis_trace_decimation"] = self.avg.factor
            if self.keep:
                self.trace = {"reference_um": r, "shaped_um": sh, "voltage_v": u, "deflection_um": y,
                              "frequency_hz": self.f}
        if errors:
            row["error"] = "; ".join(errors)
        return row


class _Trajectory(_Collector):
    def __init__(self, seg: Segment, fs: float, opt: AnalysisOptions, first_sample: int, keep: bool) -> None:
        self.seg, self.fs = seg, fs
        self.row = row = _base_row(seg, first_sample, fs)
        self.lo, self.hi = seg.start_sample, seg.motion_stop_sample
        row.update(points=len(seg.command.get("points_um") or []), program_samples=seg.program_samples,
                   analysed_samples=self.hi - self.lo)
        self.nfft = 1 << max(4, math.ceil(math.log2(max(16.0, opt.nfft_s * fs))))
        self.stats = _Stats()

    def begin(self) -> None:
        self.spec = CrossSpectrum(self.nfft, self.fs)

    def feed(self, k0, ref, shaped, volt, defl) -> None:
        y = np.asarray(defl, dtype=np.float64)
        if not np.isfinite(y).all():  # hold the last finite value over sensor dropouts
            y = _fill_nan(y)
        self.stats.add(ref, defl)
        self.spec.update(ref, y)

    def result(self) -> dict[str, Any]:
        if not hasattr(self, "spec"):
            self.begin()
        try:
            return self._result()
        finally:
            del self.spec

    def _result(self) -> dict[str, Any]:
        row = self.row
        row.update(self.stats.fields())
        try:
            freq, h, coh, srr = self.spec.result()
        except ModelError as exc:
            row["spectrum_error"] = str(exc)
            return row
        valid = (freq > 0) & np.isfinite(h) & (srr >= 1e-3 * np.max(srr)) & (coh >= 0.8)
        row["coherent_bins"] = int(np.count_nonzero(valid))
        if np.count_nonzero(valid) >= 16 and freq[valid].max() >= 4 * freq[valid].min():
            row["_spectrum"] = (freq[valid], h[valid], srr[valid])
            row["broadband"] = True
        else:
            row["broadband"] = False
        return row


def _fill_nan(y: np.ndarray) -> np.ndarray:
    ok = np.isfinite(y)
    if not ok.any():
        return np.zeros_like(y)
    idx = np.where(ok, np.arange(y.shape[0]), 0)
    np.maximum.accumulate(idx, out=idx)
    out = y[idx]
    out[: int(np.argmax(ok))] = y[int(np.argmax(ok))]
    return out


class _Timeline:
    """Tracking error (deflection - reference) in at most ``max_bins`` bins; bins double when full."""

    def __init__(self, first_sample: int, max_bins: int, width: int) -> None:
        self.first, self.max_bins, self.width = first_sample, max_bins - max_bins % 2, max(1, width)
        self.sum_sq = np.zeros(self.max_bins)
        self.count = np.zeros(self.max_bins)
        self.peak = np.zeros(self.max_bins)
        self.used = 0

    def add(self, k0: int, ref: np.ndarray, defl: np.ndarray) -> None:
        n = ref.shape[0]
        if n == 0:
            return
        while (k0 + n - 1 - self.first) // self.width >= self.max_bins:
            self._merge()
        b0 = (k0 - self.first) // self.width
        e = defl.astype(np.float64) - ref
        if b0 == (k0 + n - 1 - self.first) // self.width:  # the usual case: one bin per message
            ok = np.isfinite(e)
            if not ok.all():
                e = e[ok]
            if e.size:
                self.sum_sq[b0] += float(np.dot(e, e))
                self.count[b0] += e.size
                self.peak[b0] = max(self.peak[b0], float(np.max(np.abs(e))))
                self.used = max(self.used, b0 + 1)
            return
        ok = np.isfinite(e)
        pos = np.arange(k0, k0 + e.shape[0]) - self.first
        b = pos // self.width
        while b[-1] >= self.max_bins:
            self._merge()
            b = pos // self.width
        e, b = np.abs(e[ok]), b[ok]
        if e.size == 0:
            return
        lo = int(b[0])
        n = int(b[-1]) - lo + 1
        bb = b - lo
        self.sum_sq[lo : lo + n] += np.bincount(bb, e * e, minlength=n)
        self.count[lo : lo + n] += np.bincount(bb, minlength=n)
        starts = np.flatnonzero(np.r_[True, bb[1:] != bb[:-1]])  # bb is sorted: one run per bin
        pk = np.zeros(n)
        pk[bb[starts]] = np.maximum.reduceat(e, starts)
        self.peak[lo : lo + n] = np.maximum(self.peak[lo : lo + n], pk)
        self.used = max(self.used, lo + n)

    def _merge(self) -> None:
        for a in (self.sum_sq, self.count):
            a[: self.max_bins // 2] = a.reshape(-1, 2).sum(axis=1)
            a[self.max_bins // 2 :] = 0
        self.peak[: self.max_bins // 2] = self.peak.reshape(-1, 2).max(axis=1)
        self.peak[self.max_bins // 2 :] = 0
        self.width *= 2
        self.used = (self.used + 1) // 2

    def arrays(self, fs: float) -> dict[str, np.ndarray]:
        n = self.used
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(self.sum_sq[:n] / self.count[:n])
        t = (np.arange(n) + 0.5) * self.width / fs
        return {"t_s": t, "rms_um": rms, "peak_um": np.where(self.count[:n] > 0, self.peak[:n], np.nan),
                "bin_s": self.width / fs}


# ---------------------------------------------------------------------------- the pass
def _finite(obj: Any) -> Any:
    """Copy with nan/inf as None and numpy scalars as Python values (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _trace_key(seg: Segment) -> tuple:
    c = seg.command
    return (seg.kind, seg.shaper, seg.hysteresis_compensation, c.get("target_um"), c.get("frequency_hz"),
            c.get("amplitude_um"))


def _make_collectors(segments: list[Segment], fs: float, opt: AnalysisOptions, first: int) -> list[_Collector]:
    out: list[_Collector] = []
    kept: dict[tuple, int] = {}
    for seg in segments:
        key = _trace_key(seg)
        keep = opt.keep_traces > 0 and key not in kept and sum(1 for k in kept if k[0] == seg.kind) < opt.keep_traces
        if keep:
            kept[key] = seg.index
        cls = {"step": _Step, "sine": _Sine, "trajectory": _Trajectory}[seg.kind]
        out.append(cls(seg, fs, opt, first, keep))
    return out


def _health(stats: list[dict], faults: list[dict], events: list[dict], flag_hist: np.ndarray,
            sample_count: int, block_size: int | None) -> dict[str, Any]:
    """Loop health of one run.

    ``/stats`` counters are the loop's since it started (they span runs), so the run's
    share is the increase between its first and last ``/stats`` message; late blocks are
    counted exactly from the ``late`` flag bit the loop sets on every sample of a late block.
    """
    flat = [_flatten({k: v for k, v in rec.items() if k != "log_time_ns"}) for rec in stats]

    def series(name: str) -> list[float]:
        return [v for f in flat for k, v in f.items()
                if k == name and isinstance(v, (int, float)) and not isinstance(v, bool)]

    def increase(name: str) -> Any:
        v = series(name)
        return (v[-1] - v[0]) if len(v) >= 2 else None

    bits = {name: int(sum(int(flag_hist[v]) for v in range(256) if v & bit)) for bit, name in _flag_names().items()}
    late_samples = bits.get("late", 0)
    overrun_events = [e for e in events if e.get("event") == "overrun"]
    overrun_faults = [f for f in faults if f.get("kind") == "overrun"]
    lost_events = sum(int(e.get("lost_samples") or 0) for e in overrun_events)
    lost_stats = increase("lost_samples")
    worst = series("worst_lateness_us")
    last = flat[-1] if flat else {}
    return {
        "samples": sample_count,
        "late_blocks": late_samples // block_size if block_size else increase("late_blocks"),
        "late_samples": late_samples,
        "lost_samples": max(lost_events, lost_stats or 0),
        "overruns": len(overrun_events) + len(overrun_faults),
        "worst_lateness_us": max(worst) if worst else None,
        "lateness_us": {k.split(".", 1)[1]: v for k, v in last.items() if k.startswith("lateness_us.")} or None,
        "fault_count": len(faults),
        "faults": [{k: v for k, v in f.items() if k != "log_time_ns"} for f in faults[:100]],
        "flag_samples": bits,
        "stats_messages": len(stats),
        "loop_totals": {k: v for k, v in last.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
    }


def _block_size(info: Mapping[str, Any]) -> int | None:
    size = (info.get("config") or {}).get("block_size")
    return int(size) if isinstance(size, int) and not isinstance(size, bool) and size > 0 else None


def _flag_names() -> dict[int, str]:
    from ..telemetry import FLAG_NAMES

    return FLAG_NAMES


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _harmonics(sines: list[dict], trajectories: list[dict], opt: AnalysisOptions) -> list[dict[str, Any]]:
    out = []
    groups: dict[tuple, list[dict]] = {}
    for s in sines:
        if s.get("_complex_gain") is not None:
            groups.setdefault((s["shaper"], s["hysteresis_compensation"]), []).append(s)
    for (shaper, hyst), rows in groups.items():
        freqs = {r["frequency_hz"] for r in rows}
        if len(freqs) < opt.sweep_min_points:
            continue
        hr = harmonic_response([r["frequency_hz"] for r in rows], [r["_complex_gain"] for r in rows], "sines")
        out.append({"shaper": shaper, "hysteresis_compensation": hyst, "segments": [r["index"] for r in rows],
                    **hr.to_dict()})
    for tr in trajectories:
        spec = tr.pop("_spectrum", None)
        if spec is None:
            continue
        freq, h, power = spec
        # average the bins down to at most ~200 log-spaced points, weighted by the reference power
        edges = np.geomspace(freq[0], freq[-1] * (1 + 1e-9), min(200, freq.shape[0]) + 1)
        which = np.clip(np.searchsorted(edges, freq, side="right") - 1, 0, edges.shape[0] - 2)
        w = np.bincount(which, power)
        fk = np.bincount(which, power * freq)
        hk = np.bincount(which, power * h.real) + 1j * np.bincount(which, power * h.imag)
        use = w > 0
        hr = harmonic_response(fk[use] / w[use], hk[use] / w[use], "trajectory")
        out.append({"shaper": tr["shaper"], "hysteresis_compensation": tr["hysteresis_compensation"],
                    "segments": [tr["index"]], **hr.to_dict()})
    return out


def analyze_run(path: str | Path, options: AnalysisOptions | None = None,
                progress: Callable[[int, int], None] | None = None) -> RunAnalysis:
    """Analyse one run file in a streaming pass.

    Parameters
    ----------
    path : str or Path
        A run file written by :class:`piezo_hil.recording.RunWriter` (may be truncated).
    options : AnalysisOptions, optional
        Tunables (defaults: 100 ms step records, 2 % band).
    progress : callable, optional
        Called as ``progress(samples_done, samples_total)`` after each block.

    Returns
    -------
    RunAnalysis
        ``steps`` rows: ``index``, ``start_sample``, ``stop_sample``, ``start_time_s``,
        ``duration_s``, ``end_reason``, ``shaper``, ``hysteresis_compensation``,
        ``target_um``, ``start_um`` (mean deflection just before), ``step_um``,
        ``overshoot_percent``, ``settling_time_ms`` (band ``options.band``),
        ``rise_time_ms`` (10-90 %), ``peak_um``, ``peak_time_ms``, ``final_um`` (mean of
        the record's last ``step_final_s``), ``steady_state_error_um`` (final - target),
        ``residual_vibration_um`` (peak-to-peak over the record's last 10 %),
        ``residual_vibration_percent`` (of the step), ``window_ms``.
        ``sines`` rows: ``frequency_hz``, ``amplitude_um``, ``offset_um``, ``cycles``,
        ``cycles_whole``, ``cycles_analysed`` (the last half of the whole cycles),
        ``hysteresis_percent`` (U = voltage_v vs deflection), ``hysteresis_reference_percent``
        (reference vs deflection), ``hysteresis_shaped_percent`` (shaped reference vs
        deflection: without the shaper's delay, what the PI inverse leaves), ``tracking_rms_um``, ``tracking_peak_um``,
        ``tracking_rms_percent``, ``tracking_peak_percent`` (of the reference range),
        ``gain``, ``gain_db``, ``phase_deg`` (deflection / reference),
        ``voltage_gain_v_per_um``, ``voltage_phase_deg``.
        ``trajectories`` rows: tracking fields, ``broadband``, ``coherent_bins``.
        ``harmonic``: one entry per sweep (>= ``sweep_min_points`` sine frequencies with the
        same shaper and compensation) or broadband trajectory: ``shaper``,
        ``hysteresis_compensation``, ``source``, ``frequency_hz``, ``magnitude_db``,
        ``phase_deg``, ``peak`` and ``dip`` (``frequency_hz``, ``magnitude_db``, ``at_edge``).
        A row whose figures cannot be computed has them as None and an ``error``.

    Raises
    ------
    RecordingError
        If the file cannot be read, is not MCAP, or is corrupt inside a complete chunk.
    """
    from ..runfile import RunFile

    opt = options or AnalysisOptions()
    t_start = time.perf_counter()
    rf = RunFile(path)
    commands, faults, stats, events = rf.commands(), rf.faults(), rf.stats(), rf.events()  # pass 1: no decoding
    summary = rf.summary()
    info = _info(rf)
    fs = float(summary.get("sample_rate_hz") or info.get("sample_rate_hz") or 0.0)
    first = summary.get("first_sample")
    count = int(summary.get("sample_count") or 0)
    run = {k: summary.get(k) for k in ("path", "rig", "label", "sample_rate_hz", "first_sample", "last_sample",
                                       "sample_count", "duration_s", "truncated", "damage")}
    run["commands"] = len(commands)
    result = RunAnalysis(run=run)
    segments = _segments(rf, summary, info)
    if not segments and (first is None or count == 0 or not fs > 0):
        run["segments"] = 0
        result.health = _health(stats, faults, events, np.zeros(256, np.int64), 0, None)
        result.analysis_s = time.perf_counter() - t_start
        return result
    run["segments"] = len(segments)
    collectors = _make_collectors(segments, fs, opt, first)
    order = sorted(range(len(collectors)), key=lambda i: collectors[i].lo)
    pending = [collectors[i] for i in order]
    active: list[_Collector] = []
    done: dict[int, dict] = {}
    flag_hist = np.zeros(256, np.int64)
    width = int(info.get("message_samples") or 1000)
    while width % 2 == 0 and width > 64:  # finer bins for short runs; doublings stay multiples of a message
        width //= 2
    timeline = _Timeline(first, opt.timeline_bins, width)
    nxt = 0
    seen = 0
    for block in rf.iter_blocks():  # pass 2
        k0 = int(block["first_sample"])
        ref, shaped, volt, defl = block["reference_um"], block["shaped_um"], block["voltage_v"], block["deflection_um"]
        flags = block["flags"]
        n = flags.shape[0]
        k1 = k0 + n
        flag_hist += np.bincount(flags, minlength=256)
        timeline.add(k0, ref, defl)
        while nxt < len(pending) and pending[nxt].lo < k1:
            pending[nxt].begin()
            active.append(pending[nxt])
            nxt += 1
        if active:
            still = []
            for c in active:
                a, b = max(c.lo, k0), min(c.hi, k1)
                if b > a:
                    i, j = a - k0, b - k0
                    c.feed(a, ref[i:j], shaped[i:j], volt[i:j], defl[i:j])
                if c.hi <= k1:
                    done[id(c)] = c.result()
                else:
                    still.append(c)
            active = still
        seen += n
        if progress is not None:
            progress(seen, count)
    for c in active + pending[nxt:]:  # cut short (truncated during the pass): what was fed
        done[id(c)] = c.result()
    rows = [(c, done[id(c)]) for c in collectors]
    result.steps = [r for c, r in rows if isinstance(c, _Step)]
    result.sines = [r for c, r in rows if isinstance(c, _Sine)]
    result.trajectories = [r for c, r in rows if isinstance(c, _Trajectory)]
    result.harmonic = _harmonics(result.sines, result.trajectories, opt)
    result.health = _health(stats, faults, events, flag_hist, count, _block_size(info))
    if rf.truncated:
        run["truncated"], run["damage"] = True, rf.damage
    result.traces = {
        "steps": {c.seg.index: c.trace for c in collectors if isinstance(c, _Step) and getattr(c, "trace", None)},
        "sines": {c.seg.index: c.trace for c in collectors if isinstance(c, _Sine) and c.trace is not None},
        "timeline": timeline.arrays(fs),
    }
    result.analysis_s = time.perf_counter() - t_start
    return result


def run_segments(path: str | Path) -> list[Segment]:
    """The segments of a run file (from its commands, faults and config; no sample decoding).

    Raises
    ------
    RecordingError
        If the file cannot be read or is not MCAP.
    """
    from ..runfile import RunFile

    rf = RunFile(path)
    return _segments(rf, rf.summary(), _info(rf))


def _info(rf) -> dict[str, Any]:
    try:
        return rf.info()
    except RecordingError:  # no /config and no metadata: still a readable MCAP file
        return {}


def _segments(rf, summary: Mapping[str, Any], info: Mapping[str, Any]) -> list[Segment]:
    first, count = summary.get("first_sample"), int(summary.get("sample_count") or 0)
    fs = float(summary.get("sample_rate_hz") or info.get("sample_rate_hz") or 0.0)
    if first is None or count == 0 or not fs > 0:
        return []
    shaper, hyst = initial_settings(info.get("config"), rf.events())
    return find_segments(rf.commands(), sample_rate_hz=fs, end_sample=first + count, first_sample=first,
                         shaper=shaper, hysteresis_compensation=hyst, faults=rf.faults())


def segment_samples(path: str | Path, segment: Segment) -> dict[str, Any]:
    """All samples of one segment (``RunFile.read_samples`` over its range), for calibration."""
    from ..runfile import RunFile

    return RunFile(path).read_samples(segment.start_sample, segment.stop_sample)


def analyze_files(paths: Iterable[str | Path], options: AnalysisOptions | None = None,
                  progress: bool = False) -> list[RunAnalysis | RecordingError]:
    """:func:`analyze_run` on each file; a file that cannot be read gives its RecordingError."""
    out: list[RunAnalysis | RecordingError] = []
    for p in paths:
        bar = _Progress(Path(p).name) if progress else None
        try:
            out.append(analyze_run(p, options, bar))
        except RecordingError as exc:
            out.append(exc)
        finally:
            if bar is not None:
                bar.close()
    return out


class _Progress:
    """A one-line progress bar on stderr, redrawn at most 10 times a second."""

    def __init__(self, name: str, stream=None) -> None:
        self.name, self.stream = name, stream or sys.stderr
        self.last = 0.0
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if now - self.last < 0.1 and done < total:
            return
        self.last = now
        frac = done / total if total else 1.0
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r{self.name[:30]:30} [{bar:30}] {100 * frac:5.1f} % {done / 1e6:8.2f} M samples")
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            self.stream.write("\r" + " " * 100 + "\r")
            self.stream.flush()


# ---------------------------------------------------------------------------- output
def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-" if v is None else ("inf" if v == math.inf else str(v))
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()
              for r in rows]
    return "\n".join(lines)


def format_tables(result: RunAnalysis) -> str:
    """The terminal report of one run: run line, steps, sines, trajectories, sweeps, health."""
    r = result.run
    out = [f"{r['path']}: rig {r.get('rig')}, label {r.get('label')}, {r['sample_count']} samples at "
           f"{_fmt(r['sample_rate_hz'], 'g')} Hz ({_fmt(r['duration_s'], '.2f')} s), "
           f"{r.get('segments', 0)} segments, analysed in {result.analysis_s:.2f} s"]
    if r.get("truncated"):
        out.append(f"WARNING: {r.get('damage')}")
    if result.steps:
        out += ["", "Steps"]
        out.append(_table(
            ["#", "t (s)", "shaper", "PI", "from um", "target um", "overshoot %", "settle ms", "rise ms",
             "ss err um", "resid vib um"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), s["shaper"], _fmt(s["hysteresis_compensation"]),
              _fmt(s["start_um"]), _fmt(s["target_um"]), _fmt(s["overshoot_percent"]), _fmt(s["settling_time_ms"]),
              _fmt(s["rise_time_ms"], ".3f"), _fmt(s["steady_state_error_um"], ".3f"),
              _fmt(s["residual_vibration_um"], ".3f")] for s in result.steps]))
    if result.sines:
        out += ["", "Sines"]
        out.append(_table(
            ["#", "t (s)", "f Hz", "ampl um", "shaper", "PI", "cycles", "hyst U %", "hyst ref %", "hyst shaped %",
             "rms um",
             "peak um", "rms %", "gain dB", "phase deg"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), _fmt(s["frequency_hz"], "g"),
              _fmt(s["amplitude_um"], "g"),
              s["shaper"], _fmt(s["hysteresis_compensation"]), f"{s['cycles_analysed']}/{s['cycles_whole']}",
              _fmt(s["hysteresis_percent"]), _fmt(s["hysteresis_reference_percent"]),
              _fmt(s["hysteresis_shaped_percent"]), _fmt(s["tracking_rms_um"], ".3f"),
              _fmt(s["tracking_peak_um"], ".3f"), _fmt(s["tracking_rms_percent"]), _fmt(s["gain_db"]),
              _fmt(s["phase_deg"], ".1f")] for s in result.sines]))
    if result.trajectories:
        out += ["", "Trajectories"]
        out.append(_table(
            ["#", "t (s)", "samples", "shaper", "PI", "rms um", "peak um", "rms %", "broadband"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), str(s["analysed_samples"]), s["shaper"],
              _fmt(s["hysteresis_compensation"]), _fmt(s["tracking_rms_um"], ".3f"), _fmt(s["tracking_peak_um"], ".3f"),
              _fmt(s["tracking_rms_percent"]), _fmt(s.get("broadband"))] for s in result.trajectories]))
    for h in result.harmonic:
        p, d = h["peak"], h["dip"]
        line = (f"Harmonic response ({h['source']}, shaper {h['shaper']}, PI {_fmt(h['hysteresis_compensation'])}, "
                f"{len(h['frequency_hz'])} points {h['frequency_hz'][0]:g}-{h['frequency_hz'][-1]:g} Hz): "
                f"peak {p['magnitude_db']:.2f} dB at {p['frequency_hz']:.1f} Hz"
                f"{' (edge of sweep)' if p['at_edge'] else ''}")
        if d is not None and not d["at_edge"]:
            line += f", dip {d['magnitude_db']:.2f} dB at {d['frequency_hz']:.1f} Hz"
        out += ["", line]
    errs = [f"  segment {s['index']} ({'step' if s in result.steps else 'sine'}): {s['error']}"
            for s in result.steps + result.sines if s.get("error")]
    if errs:
        out += ["", "Not measured:"] + errs
    hl = result.health
    flags = hl["flag_samples"]
    out += ["", "Loop health: " + ", ".join([
        f"late blocks {_fmt(hl['late_blocks'], 'g')} ({flags.get('late', 0)} samples flagged late)",
        f"lost samples {_fmt(hl['lost_samples'], 'g')}",
        f"overruns {hl['overruns']}",
        f"worst lateness {_fmt(hl['worst_lateness_us'], '.0f')} us",
        f"faults {hl['fault_count']}",
        f"sensor invalid {flags.get('sensor_invalid', 0)} samples",
        f"voltage clamped {flags.get('voltage_clamped', 0)} samples",
    ])]
    if hl["stats_messages"] == 0:
        out.append("  (no /stats messages in this run)")
    for f in hl["faults"][:10]:
        out.append(f"  fault: {json.dumps(f, default=str)}")
    return "\n".join(out)


def configure_analyze(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil analyze``."""
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN.mcap", help="run files to analyse")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (with 'runs': one entry per file; with one file its "
                             "'steps', 'sines', 'harmonic', 'health' are also at the top level)")
    parser.add_argument("--report", type=Path, metavar="DIR", help="write report.md and PNG plots into DIR")
    parser.add_argument("--step-window-ms", type=float, default=100.0,
                        help="record length of a step from its effect sample (default 100 ms)")
    parser.add_argument("--band", type=float, default=2.0, help="settling band in %% of the step (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (shown only on a terminal)")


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


def run_analyze(args: argparse.Namespace) -> int:
    """``piezo-hil analyze``: 0 on success, 2 if a file cannot be read (others are still analysed)."""
    try:
        opt = AnalysisOptions(step_window_s=args.step_window_ms / 1e3, band=args.band / 100.0,
                              keep_traces=8 if args.report else 0)
    except ModelError as exc:
        print(f"piezo-hil analyze: error: {exc}", file=sys.stderr)
        return 2
    show = not args.no_progress and sys.stderr.isatty()
    results = analyze_files(args.runs, opt, progress=show)
    code = 0
    for p, r in zip(args.runs, results):
        if isinstance(r, RecordingError):
            print(f"piezo-hil analyze: error: {r}", file=sys.stderr)
            code = 2
        elif r.run.get("truncated"):
            print(f"piezo-hil analyze: warning: {r.run.get('damage')}; analysed the "
                  f"{r.run.get('sample_count')} samples that were read", file=sys.stderr)
    good = [r for r in results if isinstance(r, RunAnalysis)]
    if args.json:
        if good or len(results) > 1:
            print(json.dumps(build_json(results, args.runs), indent=1, allow_nan=False))
    else:
        for i, r in enumerate(good):
            if i:
                print()
            print(format_tables(r))
    if args.report and good:
        try:
            from .report import write_report

            path = write_report(good, args.report)
        except (OSError, PiezoHilError) as exc:
            print(f"piezo-hil analyze: error: cannot write the report into {args.report}: {exc}", file=sys.stderr)
            return 2
        print(f"report: {path}", file=sys.stderr)
    return code
