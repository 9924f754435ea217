"""``piezo-hil analyze`` in a terminal: the text tables of one analysed run."""

from __future__ import annotations

import json

from piezo_hil.formatting import format_number as _fmt
from piezo_hil.formatting import text_table as _table
from piezo_hil.analysis.result import RunAnalysis

__all__ = ["format_tables"]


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
             "ss err um", "resid vib um", "end err um", "end err %"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), s["shaper"], _fmt(s["hysteresis_compensation"]),
              _fmt(s["start_um"]), _fmt(s["target_um"]), _fmt(s["overshoot_percent"]), _fmt(s["settling_time_ms"]),
              _fmt(s["rise_time_ms"], ".3f"), _fmt(s["steady_state_error_um"], ".3f"),
              _fmt(s["residual_vibration_um"], ".3f"), _fmt(s.get("final_error_um"), ".3f"),
              _fmt(s.get("final_error_percent"))] for s in result.steps]))
    if result.sines:
        out += ["", "Sines"]
        out.append(_table(
            ["#", "t (s)", "f Hz", "ampl um", "shaper", "PI", "cycles", "hyst U %", "hyst ref %", "hyst shaped %",
             "rms um",
             "peak um", "rms %", "peak %", "gain dB", "phase deg"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), _fmt(s["frequency_hz"], "g"),
              _fmt(s["amplitude_um"], "g"),
              s["shaper"], _fmt(s["hysteresis_compensation"]), f"{s['cycles_analysed']}/{s['cycles_whole']}",
              _fmt(s["hysteresis_percent"]), _fmt(s["hysteresis_reference_percent"]),
              _fmt(s["hysteresis_shaped_percent"]), _fmt(s["tracking_rms_um"], ".3f"),
              _fmt(s["tracking_peak_um"], ".3f"), _fmt(s["tracking_rms_percent"]),
              _fmt(s["tracking_peak_percent"]), _fmt(s["gain_db"]),
              _fmt(s["phase_deg"], ".1f")] for s in result.sines]))
    if result.trajectories:
        out += ["", "Trajectories"]
        out.append(_table(
            ["#", "t (s)", "samples", "shaper", "PI", "rms um", "peak um", "rms %", "peak %", "broadband"],
            [[str(s["index"]), _fmt(s["start_time_s"], ".3f"), str(s["analysed_samples"]), s["shaper"],
              _fmt(s["hysteresis_compensation"]), _fmt(s["tracking_rms_um"], ".3f"), _fmt(s["tracking_peak_um"], ".3f"),
              _fmt(s["tracking_rms_percent"]), _fmt(s["tracking_peak_percent"]), _fmt(s.get("broadband"))]
             for s in result.trajectories]))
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

