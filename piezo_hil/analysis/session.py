"""Figures of recorded runs (``piezo-hil analyze``): the streaming pass over a run file.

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

The result type is in :mod:`.result`, the collectors in :mod:`.collectors`, the terminal
tables in :mod:`.tables`, the Markdown report in :mod:`.report`; the command line is
:mod:`piezo_hil.cli.analyze`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from piezo_hil.errors import RecordingError
from piezo_hil.analysis.collectors import Collector, SineCollector, StepCollector, Timeline, TrajectoryCollector, make_collectors
from piezo_hil.analysis.harmonic import harmonic_response
from piezo_hil.analysis.result import AnalysisOptions, RunAnalysis, build_json
from piezo_hil.analysis.segments import Segment, find_segments, initial_settings
from piezo_hil.analysis.tables import format_tables

__all__ = [
    "AnalysisOptions",
    "RunAnalysis",
    "analyze_run",
    "analyze_files",
    "run_segments",
    "segment_samples",
    "format_tables",
    "build_json",
]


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
    from piezo_hil.edges.telemetry import FLAG_NAMES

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
        ``residual_vibration_percent`` (of the step), ``window_ms``; the accuracy where the
        user looks, at the end of the whole hold (the segment): ``hold_s``, ``hold_final_um``
        (mean deflection over its last ``step_final_s``, ``hold_final_s``), ``final_error_um``
        (hold_final_um - target) and ``final_error_percent`` (of the step ``|target - start_um|``).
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
    from piezo_hil.edges.runfile import RunFile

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
    collectors = make_collectors(segments, fs, opt, first)
    order = sorted(range(len(collectors)), key=lambda i: collectors[i].lo)
    pending = [collectors[i] for i in order]
    active: list[Collector] = []
    done: dict[int, dict] = {}
    flag_hist = np.zeros(256, np.int64)
    width = int(info.get("message_samples") or 1000)
    while width % 2 == 0 and width > 64:  # finer bins for short runs; doublings stay multiples of a message
        width //= 2
    timeline = Timeline(first, opt.timeline_bins, width)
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
    result.steps = [r for c, r in rows if isinstance(c, StepCollector)]
    result.sines = [r for c, r in rows if isinstance(c, SineCollector)]
    result.trajectories = [r for c, r in rows if isinstance(c, TrajectoryCollector)]
    result.harmonic = _harmonics(result.sines, result.trajectories, opt)
    result.health = _health(stats, faults, events, flag_hist, count, _block_size(info))
    if rf.truncated:
        run["truncated"], run["damage"] = True, rf.damage
    result.traces = {
        "steps": {c.seg.index: c.trace for c in collectors if isinstance(c, StepCollector) and getattr(c, "trace", None)},
        "sines": {c.seg.index: c.trace for c in collectors if isinstance(c, SineCollector) and c.trace is not None},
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
    from piezo_hil.edges.runfile import RunFile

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
    from piezo_hil.edges.runfile import RunFile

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

