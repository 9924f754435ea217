"""``calibration.md`` and its plots."""

from __future__ import annotations

import math
from pathlib import Path

from piezo_hil.apps.calibrate.plan import Calibration, _fmt
from piezo_hil.errors import RecordingError


def write_calibration_report(result: Calibration, out_dir: str | Path) -> Path:
    """``calibration.md`` with the before/after figures and plots (PNG) in ``out_dir``.

    Raises
    ------
    RecordingError
        If the folder cannot be created or written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        lines = _report_lines(result, out)
        path = out / "calibration.md"
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise RecordingError(f"cannot write the calibration report into {out}: {exc.strerror or exc}") from None
    return path


def _report_lines(result: Calibration, out: Path) -> list[str]:
    fig = result.figures
    verdict = "PASSED: model written" if result.passed else "FAILED: no model written, the previous model restored"
    lines = ["# piezo-hil calibration", "", f"**{verdict}**", ""]
    lines += [f"- {r}" for r in result.reasons]
    if fig.get("model"):
        lines.append(f"- model file: `{fig['model']}` (loaded by the daemon)")
    for role, p in (fig.get("runs") or {}).items():
        lines.append(f"- {role} run: `{p}` (`piezo-hil analyze {p}`)")
    ident = fig.get("identification")
    if ident:
        lines += ["", "## Identified model", "",
                  f"omega_n = {ident['omega_n_rad_s']:.1f} rad/s ({ident['omega_n_rad_s'] / (2 * math.pi):.1f} Hz), "
                  f"zeta = {ident['zeta']:.4f} (paper: 3092 rad/s, 0.029); {ident['n_operators']} PI operators, "
                  f"fit rms {ident['pi_fit_rms_um']:.3f} um (max {ident['pi_fit_max_um']:.3f} um); linear gain "
                  f"{ident['gain_um_per_v']:.5f} um/V; output range [{ident['output_range_um'][0]:.3f}, "
                  f"{ident['output_range_um'][1]:.3f}] um; deflection amplitude at 40 V "
                  f"{ident['amplitude_um_at_40v']:.3f} um.", "",
                  f"Shaper `{ident['shaper']['name']}`: amplitudes "
                  f"{', '.join(f'{a:.4f}' for a in ident['shaper']['amplitudes'])} at "
                  f"{', '.join(f'{1e3 * t:.4f}' for t in ident['shaper']['times_s'])} ms."]
        lines += ["", f"Hysteresis model: {ident.get('hysteresis_model')}"
                  + ("" if not ident.get("asymmetric") else
                     f", output polynomial P(q) = q + {' + '.join(f'{a:.4g} q^{i + 2}' for i, a in enumerate(ident['asymmetric']['poly']))}")
                  + f"; amplifier lag {_fmt(None if ident.get('amplifier_lag_s') is None else 1e3 * ident['amplifier_lag_s'], '.3f')} ms."]
        creep = ident.get("creep")
        if creep:
            lines += ["", f"Creep ({creep['hold_s']:.1f} s hold): {len(creep['fractions'])} elements, "
                          + ", ".join(f"{100 * f:.3f} % at {t:.3g} s" for f, t in zip(creep["fractions"],
                                                                                  creep["time_constants_s"]))
                          + f"; predicted drift from {creep['settle_s']:.3g} s to {creep['horizon_s']:g} s "
                          f"{creep['drift_percent']:.3f} +- {creep['drift_std_percent']:.3f} % of the step."]
        if "sweep" in ident:
            s = ident["sweep"]
            lines += ["", f"Sweep ({s['points']} sines): resonance peak {s['peak_db']:.2f} dB at "
                          f"{s['peak_hz']:.1f} Hz; the step's omega_n, zeta put it at "
                          f"{s['resonance_hz_from_step']:.1f} Hz."]
    if "hysteresis" in fig:
        th = fig["thresholds"]
        b, a = fig["steps"]
        lines += ["", "## Before / after", "",
                  "| quantity | before (uncompensated) | after (compensated) | bound | paper before / after |",
                  "|---|---|---|---|---|",
                  f"| hysteresis, 1 Hz sine (%) | {_fmt(fig['hysteresis']['before_percent'], '.2f')} "
                  f"| {_fmt(fig['hysteresis']['after_percent'], '.2f')} | < {th['hysteresis_percent']:g} "
                  f"| 18.6 / not visible |",
                  f"| step overshoot (%) | {_fmt(b['overshoot_percent'], '.2f')} ({b['step_v']:g} V, no shaper) "
                  f"| {_fmt(a['overshoot_percent'], '.2f')} ({a['target_um']:g} um, {a['shaper']}) "
                  f"| < {th['overshoot_percent']:g} | 50.8 / 0 |",
                  f"| step 2 % settling (ms) | {_fmt(b['settling_time_ms'], '.2f')} "
                  f"| {_fmt(a['settling_time_ms'], '.2f')} | < {th['settling_ms']:g} | > 28.5 / 3.95 |",
                  f"| step final value (um) | {_fmt(b['final_um'], '.3f')} | {_fmt(a['final_um'], '.3f')} | | |",
                  f"| step error at the end of the hold vs target (% of the step) "
                  f"| {_fmt(b.get('final_error_percent'), '+.3f')} | {_fmt(a.get('final_error_percent'), '+.3f')} "
                  f"| < {th['static_error_percent']:g} % of the target (abs) | |"]
        for h in fig.get("staircase") or []:
            lines.append(f"| {h['what']}: error at the end of its hold vs target {h['target_um']:+.3f} um "
                         f"(um / % of the target) | | {_fmt(h['error_um'], '+.4f')} / {_fmt(h['error_percent'], '+.3f')} "
                         f"| < {th['static_error_percent']:g} % or {th['static_error_floor_um']:g} um | |")
        for key, what in (("tracking_peak_percent", "max"), ("tracking_rms_percent", "rms")):
            sb, sa = fig["sines"]
            lines.append(f"| sine {what} error vs reference (% of its range) | {_fmt(sb.get(key), '.3f')} "
                         f"| {_fmt(sa.get(key), '.3f')} | | |")
        lines += _plots(result, out)
    return lines


def _plots(result: Calibration, out: Path) -> list[str]:
    a_id, a_ver = result.analyses.get("identify"), result.analyses.get("verify")
    if a_id is None or a_ver is None or not (a_id.traces and a_ver.traces):
        return []
    from matplotlib.figure import Figure

    fig = result.figures
    lines: list[str] = []
    steps = [(a_id, fig["steps"][0]), (a_ver, fig["steps"][1])]
    f = Figure(figsize=(8, 4.5), layout="constrained")
    ax = f.subplots()
    for analysis, row in steps:
        idx = next((s["index"] for s in analysis.steps if s["start_sample"] == row["start_sample"]), None)
        tr = (analysis.traces.get("steps") or {}).get(idx)
        if tr is None or row["final_um"] is None:
            continue
        size = row["final_um"] - tr["initial_um"]
        ax.plot(1e3 * tr["t_s"], (tr["deflection_um"] - tr["initial_um"]) / size, lw=0.9,
                label=f"{row['role']}: {row['shaper']}, PI {'on' if row['hysteresis_compensation'] else 'off'}, "
                      f"OS {_fmt(row['overshoot_percent'], '.2f')} %, ts {_fmt(row['settling_time_ms'], '.2f')} ms")
    ax.axhspan(0.98, 1.02, color="0.85", zorder=0, label="2 % band")
    ax.set(title="step responses, normalised to the final value", xlabel="time from the step (ms)",
           ylabel="(y - y0) / (y_final - y0)")
    ax.legend(fontsize=7)
    f.savefig(out / "calibration_steps.png", dpi=110)
    lines += ["", "## Step responses", "", "![step responses](calibration_steps.png)"]
    f = Figure(figsize=(11, 4.5), layout="constrained")
    axes = f.subplots(1, 2)
    for ax, analysis, row, x_key, title in (
            (axes[0], a_id, fig["sines"][0], "voltage_v", "before: (U, deflection), uncompensated"),
            (axes[1], a_ver, fig["sines"][1], "reference_um", "after: (reference, deflection), PI inverse")):
        idx = next((s["index"] for s in analysis.sines if s["start_sample"] == row["start_sample"]), None)
        tr = (analysis.traces.get("sines") or {}).get(idx)
        if tr is None:
            continue
        h = row["hysteresis_percent"] if row["role"] == "before" else row["hysteresis_reference_percent"]
        ax.plot(tr[x_key], tr["deflection_um"], lw=0.9, label=f"hysteresis {_fmt(h, '.2f')} %")
        ax.set(title=title, xlabel="U (V)" if x_key == "voltage_v" else "reference (um)", ylabel="deflection (um)")
        ax.legend(fontsize=8)
    f.savefig(out / "calibration_hysteresis.png", dpi=110)
    lines += ["", "## Hysteresis loops (last cycle)", "", "![hysteresis loops](calibration_hysteresis.png)"]
    return lines
