"""``piezo-hil analyze --report DIR``: a Markdown report with matplotlib figures.

For each analysed run: step responses (normalised, with the settling band), hysteresis
loops in the (U, deflection) and (reference, deflection) planes, the Bode plot of every
sweep (the paper's Fig. 12) and the tracking error over the whole run. Figures are drawn
from the traces :func:`~piezo_hil.analysis.session.analyze_run` keeps
(``AnalysisOptions.keep_traces``), so writing a report costs no second pass.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Sequence

from piezo_hil.errors import RecordingError
from piezo_hil.formatting import format_number as _num
from piezo_hil.analysis.result import RunAnalysis

__all__ = ["write_report"]


def _figure(width: float, height: float, ncols: int = 1, nrows: int = 1):
    # Figure without pyplot: no global state, no GUI backend.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _stem(run: RunAnalysis, i: int) -> str:
    name = Path(str(run.run.get("path") or f"run{i}")).stem
    return f"{i:02d}_" + re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60]


def _plot_steps(run: RunAnalysis, path: Path) -> bool:
    traces = run.traces.get("steps") or {}
    if not traces:
        return False
    fig, ax = _figure(8, 4.5)
    ax = ax[0, 0]
    rows = {s["index"]: s for s in run.steps}
    band = None
    for idx, tr in sorted(traces.items()):
        row = rows[idx]
        size = tr["target_um"] - tr["initial_um"]
        if not (math.isfinite(size) and size != 0):
            continue
        u = (tr["deflection_um"] - tr["initial_um"]) / size
        band = row.get("band_percent", 2.0) / 100.0
        ax.plot(1e3 * tr["t_s"], u, lw=0.9,
                label=f"#{idx} {row['shaper']}, {tr['initial_um']:.3g}->{tr['target_um']:.3g} um, "
                      f"OS {_num(row['overshoot_percent'])} %, ts {_num(row['settling_time_ms'])} ms")
    if band is None:
        return False
    ax.axhspan(1 - band, 1 + band, color="0.85", zorder=0, label=f"{100 * band:g} % band")
    ax.set(title="step responses (normalised to the step)", xlabel="time from the step (ms)",
           ylabel="(y - y0) / (target - y0)")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return True


def _plot_hysteresis(run: RunAnalysis, path: Path) -> bool:
    traces = run.traces.get("sines") or {}
    if not traces:
        return False
    # loops are read at quasi-static rates: draw the lowest-frequency sines (within a decade)
    f_min = min(tr["frequency_hz"] for tr in traces.values())
    traces = {i: tr for i, tr in traces.items() if tr["frequency_hz"] <= 10.0 * f_min}
    fig, axes = _figure(11, 4.5, ncols=2)
    rows = {s["index"]: s for s in run.sines}
    for idx, tr in sorted(traces.items()):
        row = rows[idx]
        label = f"#{idx} {row['frequency_hz']:g} Hz, {row['shaper']}, PI {_num(row['hysteresis_compensation'])}"
        axes[0, 0].plot(tr["voltage_v"], tr["deflection_um"], lw=0.9,
                        label=f"{label}: {_num(row['hysteresis_percent'])} %")
        axes[0, 1].plot(tr["reference_um"], tr["deflection_um"], lw=0.9,
                        label=f"{label}: {_num(row['hysteresis_reference_percent'])} %")
    axes[0, 0].set(title="(U, deflection) plane", xlabel="U (V)", ylabel="deflection (um)")
    axes[0, 1].set(title="(reference, deflection) plane", xlabel="reference (um)", ylabel="deflection (um)")
    for ax in axes[0]:
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return True


def _plot_bode(run: RunAnalysis, path: Path) -> bool:
    if not run.harmonic:
        return False
    fig, axes = _figure(8, 6, nrows=2)
    mag, ph = axes[0, 0], axes[1, 0]
    for h in run.harmonic:
        label = f"{h['source']}: shaper {h['shaper']}, PI {_num(h['hysteresis_compensation'])}"
        style = "o-" if h["source"] == "sines" else "-"
        mag.semilogx(h["frequency_hz"], h["magnitude_db"], style, ms=3, lw=1, label=label)
        ph.semilogx(h["frequency_hz"], h["phase_deg"], style, ms=3, lw=1)
        p = h["peak"]
        mag.plot([p["frequency_hz"]], [p["magnitude_db"]], "kv", ms=6)
        mag.annotate(f"{p['magnitude_db']:.1f} dB @ {p['frequency_hz']:.0f} Hz", (p["frequency_hz"], p["magnitude_db"]),
                     textcoords="offset points", xytext=(5, 5), fontsize=7)
    mag.set(title="harmonic response: deflection / reference (Fig. 12)", ylabel="magnitude (dB)")
    ph.set(xlabel="frequency (Hz)", ylabel="phase (deg)")
    mag.grid(True, which="both", alpha=0.3)
    ph.grid(True, which="both", alpha=0.3)
    mag.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return True


def _plot_tracking(run: RunAnalysis, path: Path) -> bool:
    tl = run.traces.get("timeline")
    if not tl or len(tl["t_s"]) == 0:
        return False
    fig, ax = _figure(9, 3.8)
    ax = ax[0, 0]
    ax.plot(tl["t_s"], tl["peak_um"], lw=0.8, label="peak |error| per bin")
    ax.plot(tl["t_s"], tl["rms_um"], lw=0.8, label="rms error per bin")
    ax.set(title=f"tracking error (deflection - reference), bins of {1e3 * tl['bin_s']:.0f} ms",
           xlabel="time in run (s)", ylabel="error (um)")
    for s in run.steps + run.sines + run.trajectories:
        ax.axvline(s["start_time_s"], color="0.8", lw=0.5, zorder=0)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return True


def write_report(runs: Sequence[RunAnalysis], out_dir: str | Path) -> Path:
    """Write ``report.md`` and its PNG figures into ``out_dir`` (created).

    Parameters
    ----------
    runs : sequence of RunAnalysis
        Results of :func:`~piezo_hil.analysis.session.analyze_run` (run with
        ``keep_traces > 0`` for the step and hysteresis figures).
    out_dir : str or Path
        Output folder.

    Returns
    -------
    Path
        The ``report.md`` written.

    Raises
    ------
    RecordingError
        If the folder cannot be created or written (the message names it).
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"cannot create the report folder {out}: {exc.strerror or exc}") from None
    lines = ["# piezo-hil analysis report", ""]
    try:
        for i, run in enumerate(runs):
            lines += _run_section(run, out, _stem(run, i))
        path = out / "report.md"
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise RecordingError(f"cannot write the report into {out}: {exc.strerror or exc}") from None
    return path


def _run_section(run: RunAnalysis, out: Path, stem: str) -> list[str]:
    r = run.run
    lines = [f"## {Path(str(r.get('path'))).name}", "",
             f"rig `{r.get('rig')}`, label `{r.get('label')}`, {r.get('sample_count')} samples at "
             f"{_num(r.get('sample_rate_hz'), 'g')} Hz ({_num(r.get('duration_s'))} s), "
             f"{r.get('segments', 0)} segments.", ""]
    if r.get("truncated"):
        lines += [f"**Damaged file:** {r.get('damage')}", ""]
    figures = [("steps", "Step responses", _plot_steps), ("hysteresis", "Hysteresis loops", _plot_hysteresis),
               ("bode", "Harmonic response", _plot_bode), ("tracking", "Tracking error over time", _plot_tracking)]
    drawn = {}
    for key, title, fn in figures:
        name = f"{stem}_{key}.png"
        if fn(run, out / name):
            drawn[key] = (title, name)
    if run.steps:
        lines += ["### Steps", ""]
        lines += _md_table(
            ["#", "t (s)", "shaper", "PI", "from (um)", "target (um)", "overshoot (%)", "settling (ms)",
             "rise (ms)", "ss error (um)", "residual vib. p-p (um)"],
            [[str(s["index"]), _num(s["start_time_s"], ".3f"), s["shaper"], _num(s["hysteresis_compensation"]),
              _num(s["start_um"]), _num(s["target_um"]), _num(s["overshoot_percent"]), _num(s["settling_time_ms"]),
              _num(s["rise_time_ms"], ".3f"), _num(s["steady_state_error_um"], ".3f"),
              _num(s["residual_vibration_um"], ".3f")] for s in run.steps])
        lines.append("")
    if run.sines:
        lines += ["### Sines", ""]
        lines += _md_table(
            ["#", "f (Hz)", "ampl. (um)", "shaper", "PI", "hysteresis U (%)", "hysteresis ref (%)",
             "hysteresis shaped (%)",
             "rms err (um)", "peak err (um)", "rms err (%)", "gain (dB)", "phase (deg)"],
            [[str(s["index"]), _num(s["frequency_hz"], "g"), _num(s["amplitude_um"], "g"), s["shaper"],
              _num(s["hysteresis_compensation"]), _num(s["hysteresis_percent"]),
              _num(s["hysteresis_reference_percent"]), _num(s["hysteresis_shaped_percent"]),
              _num(s["tracking_rms_um"], ".3f"), _num(s["tracking_peak_um"], ".3f"), _num(s["tracking_rms_percent"]),
              _num(s["gain_db"]), _num(s["phase_deg"], ".1f")] for s in run.sines])
        lines.append("")
    if run.trajectories:
        lines += ["### Trajectories", ""]
        lines += _md_table(
            ["#", "samples", "shaper", "PI", "rms err (um)", "peak err (um)", "broadband"],
            [[str(s["index"]), str(s["analysed_samples"]), s["shaper"], _num(s["hysteresis_compensation"]),
              _num(s["tracking_rms_um"], ".3f"), _num(s["tracking_peak_um"], ".3f"), _num(s.get("broadband"))]
             for s in run.trajectories])
        lines.append("")
    for h in run.harmonic:
        p = h["peak"]
        lines.append(f"- Harmonic response ({h['source']}, shaper {h['shaper']}): resonance peak "
                     f"{p['magnitude_db']:.2f} dB at {p['frequency_hz']:.1f} Hz"
                     f"{' (at the edge of the sweep)' if p['at_edge'] else ''}.")
    hl = run.health
    lines += ["", "### Loop health", "",
              f"late blocks {_num(hl.get('late_blocks'), 'g')}, lost samples {_num(hl.get('lost_samples'), 'g')}, "
              f"overruns {hl.get('overruns')}, worst lateness {_num(hl.get('worst_lateness_us'), '.0f')} us, "
              f"faults {hl.get('fault_count')}.", ""]
    for f in hl.get("faults", [])[:20]:
        lines.append(f"- fault at sample {f.get('sample')}: {f.get('kind', '')} {f.get('cause', '')}".rstrip())
    for key, (title, name) in drawn.items():
        lines += ["", f"### {title}", "", f"![{title}]({name})"]
    lines.append("")
    return lines
