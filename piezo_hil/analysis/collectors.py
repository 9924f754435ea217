"""Collectors of the streaming pass: each keeps only what its segment's figures need.

A collector wants samples ``[lo, hi)``: ``begin()`` when the pass reaches ``lo`` (allocates),
``feed()`` with block slices in order, then ``result()`` (its row; releases the buffers). See
:mod:`.session` for what each kind keeps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from piezo_hil.errors import ModelError
from piezo_hil.analysis.harmonic import CrossSpectrum, GainPhase, SineFit
from piezo_hil.analysis.metrics import step_metrics
from piezo_hil.analysis.result import AnalysisOptions
from piezo_hil.analysis.segments import Segment

__all__ = ["Collector", "StepCollector", "SineCollector", "TrajectoryCollector", "Timeline", "make_collectors"]


class Collector:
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


class StepCollector(Collector):
    def __init__(self, seg: Segment, fs: float, opt: AnalysisOptions, first_sample: int, keep: bool) -> None:
        self.seg, self.fs, self.opt, self.keep = seg, fs, opt, keep
        self.row = _base_row(seg, first_sample, fs)
        pre = int(round(opt.step_pre_s * fs))
        self.lo = max(first_sample, seg.start_sample - max(pre, 1))
        # the metrics' record [lo, win_hi); the hold's end [tail_lo, hi) gives the final error
        self.win_hi = min(seg.stop_sample, seg.start_sample + max(2, int(round(opt.step_window_s * fs))))
        self.hi = seg.stop_sample
        self.tail_lo = max(seg.start_sample, seg.stop_sample - max(1, int(round(opt.step_final_s * fs))))
        self.tail_sum, self.tail_n = 0.0, 0
        self.trace = None

    def begin(self) -> None:
        n = self.win_hi - self.lo
        self.ref = np.full(n, np.nan)
        self.defl = np.full(n, np.nan)

    def feed(self, k0, ref, shaped, volt, defl) -> None:
        i = k0 - self.lo
        m = max(0, min(len(ref), self.win_hi - k0))
        self.ref[i : i + m] = ref[:m]
        self.defl[i : i + m] = defl[:m]
        a = max(0, self.tail_lo - k0)
        if a < len(defl):
            y = np.asarray(defl[a:], dtype=np.float64)
            y = y[np.isfinite(y)]
            self.tail_sum += float(np.sum(y))
            self.tail_n += int(y.size)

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
        row.update(target_um=target, window_ms=1e3 * (self.win_hi - seg.start_sample) / fs, band_percent=100 * opt.band)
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
        self._final_error(row, target, initial)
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


    def _final_error(self, row: dict[str, Any], target: float, initial: float) -> None:
        """``hold_final_um``: mean deflection over the hold's last ``step_final_s``; ``final_error_um``
        = that - target; ``final_error_percent`` = 100 final_error_um / |target - start_um|."""
        fs = self.fs
        row.update(hold_s=(self.seg.stop_sample - self.seg.start_sample) / fs,
                   hold_final_s=(self.hi - self.tail_lo) / fs, hold_final_um=None, final_error_um=None,
                   final_error_percent=None)
        if self.tail_n == 0:
            return
        y_end = self.tail_sum / self.tail_n
        err = y_end - target
        size = abs(target - initial)
        row.update(hold_final_um=y_end, final_error_um=err,
                   final_error_percent=100.0 * err / size if math.isfinite(size) and size > 0 else None)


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


class SineCollector(Collector):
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
        from piezo_hil.numerics.hysteresis import hysteresis_percent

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


class TrajectoryCollector(Collector):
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


class Timeline:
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


def _trace_key(seg: Segment) -> tuple:
    c = seg.command
    return (seg.kind, seg.shaper, seg.hysteresis_compensation, c.get("target_um"), c.get("frequency_hz"),
            c.get("amplitude_um"))


def make_collectors(segments: list[Segment], fs: float, opt: AnalysisOptions, first: int) -> list[Collector]:
    out: list[Collector] = []
    kept: dict[tuple, int] = {}
    for seg in segments:
        key = _trace_key(seg)
        keep = opt.keep_traces > 0 and key not in kept and sum(1 for k in kept if k[0] == seg.kind) < opt.keep_traces
        if keep:
            kept[key] = seg.index
        cls = {"step": StepCollector, "sine": SineCollector, "trajectory": TrajectoryCollector}[seg.kind]
        out.append(cls(seg, fs, opt, first, keep))
    return out

