"""``piezo-hil demo``: the paper's experiments on the simulated cantilever.

1. Identification: a 40 V, 1 Hz sine (PI model, 15 operators) and a voltage
   step (omega_n, zeta), measured through the simulated sensor only.
2. Hysteresis compensation: sine tracking at 7.5 and 15 um, 1 Hz, and a few
   other frequencies, uncompensated (linear gain) and with the PI inverse.
3. Vibration compensation: 15 um steps with no shaper, 2, 3 and 4 impulses
   (ZV family, eq. 5-6) and the robust shapers.
4. The harmonic response with and without shaping (Fig. 12).

Prints a table with the paper's value beside each simulated one, writes PNG
plots into ``--out`` and, with ``--json``, prints the same figures as JSON.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezo_hil.analysis import step_metrics
from piezo_hil.apps.simrun import sim_response
from piezo_hil.formatting import text_table
from piezo_hil.numerics.hysteresis import hysteresis_percent
from piezo_hil.apps.demo_tracking import tracking_preview, tracking_rows
from piezo_hil.apps.identify import identify_model
from piezo_hil.apps.identify import sine_drive
from piezo_hil.apps.identify import step_drive
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.edges.modelfile import save_model
from piezo_hil.apps import demo_robust
from piezo_hil.stages import PIStage, ShaperStage

__all__ = ["run_experiments", "identify_simulated", "format_table", "PAPER"]

#: Table I and section 4 of the paper (NOTES.md).
PAPER = {
    "amplitude_um_at_40v": 15.0,
    "hysteresis_before_percent": 18.6,
    "hysteresis_after_percent": 0.0,
    "omega_n_rad_s": 3092.0,
    "zeta": 0.029,
    "steps": {
        "none": (50.8, "> 28.5"),
        "zv": (3.65, "10.7"),
        "zvd": (0.0, "3.95"),
        "zvdd": (0.0, "~4"),
    },
}

STEP_SHAPERS = ("none", "zv", "zvd", "zvdd", "mzv", "ei", "2hump_ei", "3hump_ei", "um_zv", "si", "robust")
HARMONIC_SHAPERS = ("none", "zv", "zvd", "zvdd")
_IMPULSES = {"none": 1, "zv": 2, "zvd": 3, "zvdd": 4}


@dataclass
class _SimCantilevers:
    """Runs voltage or reference sequences through fresh simulated cantilevers."""

    sample_rate_hz: float
    seed: int
    block: int = 2000
    truth: dict | None = None  # the sim driver's options over its shipped truth (a lab's own actuator)

    def voltage(self, u: np.ndarray) -> np.ndarray:
        """Deflection (um) measured for the voltage sequence ``u`` from rest."""
        self.seed += 1
        return sim_response(u, self.sample_rate_hz, {**(self.truth or {}), "seed": self.seed}, self.block)

    def compensated(self, ref: np.ndarray, model: CompensationModel, shaper_name: str = "none",
                    hysteresis: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Run a reference (um) through shaper -> PI inverse (or linear gain) -> plant.

        Returns the voltage sequence and the measured deflection.
        """
        sh = demo_robust.design(shaper_name, model)  # robust: with the model's lag, as the loop designs it
        shaper = ShaperStage(sh, self.sample_rate_hz)
        inverse = PIStage.inverse_of(model.pi)
        lo, hi = model.output_range_um
        shaped = np.empty_like(ref)
        shaper.process(np.clip(ref, lo, hi), shaped)
        u = np.empty_like(ref)
        if hysteresis:
            inverse.process(shaped, u)
        else:
            u[:] = shaped / model.gain_um_per_v
        return u, self.voltage(u)


def _tail_mean(y: np.ndarray, n: int) -> float:
    return float(np.nanmean(y[-n:]))


def identify_simulated(sample_rate_hz: float = 20_000.0, seed: int = 1) -> tuple[CompensationModel, dict]:
    """Identify a model from the simulated cantilever's measurements (sine and step).

    Returns the model and the raw identification data.
    """
    return _identify(_SimCantilevers(float(sample_rate_hz), seed), float(sample_rate_hz))


def _identify(rig: _SimCantilevers, fs: float) -> tuple[CompensationModel, dict]:
    u_sine = sine_drive(40.0, 1.0, 2.0, fs)
    y_sine = rig.voltage(u_sine)
    pre = 0.005
    u_step = step_drive(40.0, 0.12, fs, pre_s=pre)
    y_step = rig.voltage(u_step)
    k0 = int(round(pre * fs))
    t_step = np.arange(len(u_step) - k0) / fs
    model = identify_model(u_sine, y_sine, t_step, y_step[k0:], u_step=u_step[k0:],
                           provenance={"source": "piezo-hil demo, simulated cantilever",
                                       "sample_rate_hz": fs})
    last = slice(len(u_sine) // 2, None)  # the second cycle: the major loop
    raw = {"u_sine": u_sine, "y_sine": y_sine, "t_step": t_step, "y_step": y_step[k0:],
           "hysteresis_before_percent": hysteresis_percent(u_sine[last], y_sine[last]),
           "amplitude_um_at_40v": float(np.ptp(y_sine[last]) / 2)}
    return model, raw


def _tracking(rig: _SimCantilevers, model: CompensationModel, fs: float) -> list[dict]:
    rows = []
    for amp, freq in ((7.5, 1.0), (15.0, 1.0), (7.5, 10.0), (7.5, 50.0)):
        ref = sine_drive(amp, freq, 2.0, fs)
        last = slice(len(ref) // 2, None)
        row = {"amplitude_um": amp, "frequency_hz": freq}
        for label, comp in (("uncompensated", False), ("compensated", True)):
            u, y = rig.compensated(ref, model, "none", hysteresis=comp)
            err = y[last] - ref[last]
            row[label] = {
                "hysteresis_percent": float(hysteresis_percent(ref[last], y[last])),
                "tracking_rms_um": float(np.sqrt(np.nanmean(err**2))),
                "tracking_peak_um": float(np.nanmax(np.abs(err))),
                "tracking_rms_percent": float(100 * np.sqrt(np.nanmean(err**2)) / np.ptp(ref)),
                "tracking_peak_percent": float(100 * np.nanmax(np.abs(err)) / np.ptp(ref)),
            }
            row.setdefault("traces", {})[label] = (ref, u, y)
        rows.append(row)
    return rows


def _steps(rig: _SimCantilevers, model: CompensationModel, fs: float, target_um: float = 15.0) -> list[dict]:
    pre, dur = 0.005, 0.12
    n, k0 = int(round(dur * fs)), int(round(pre * fs))
    ref = np.zeros(n)
    ref[k0:] = target_um
    t = (np.arange(n) - k0) / fs
    rows = []
    for name in STEP_SHAPERS:
        sh = demo_robust.design(name, model)
        _, y = rig.compensated(ref, model, name)
        m = step_metrics(t[k0:], y[k0:], final=_tail_mean(y, int(0.02 * fs)))
        err = m.final - target_um  # the end of the hold (its last 20 ms) against the target
        rows.append({
            "shaper": name,
            "impulses": int(len(sh.amplitudes)),
            "overshoot_percent": float(m.overshoot_percent),
            "settling_time_ms": float(m.settling_time_s * 1e3),
            "rise_time_ms": float(m.rise_time_s * 1e3),
            "final_um": float(m.final),
            "target_um": float(target_um),
            "final_error_um": float(err),
            "final_error_percent": float(100 * err / abs(target_um)),
            "trace": (t, y),
        })
    return rows


def _harmonic(rig: _SimCantilevers, model: CompensationModel, fs: float, freqs: np.ndarray,
              amplitude_um: float = 2.0) -> dict:
    out = {"frequency_hz": freqs.tolist()}
    for name in HARMONIC_SHAPERS:
        mags, phases = [], []
        for f in freqs:
            cycles = max(6.0, np.ceil(0.06 * f))
            ref = sine_drive(amplitude_um, f, cycles, fs)
            _, y = rig.compensated(ref, model, name)
            n_per = fs / f
            start = int(round(len(ref) - np.floor(cycles / 2) * n_per))
            seg = slice(start, len(ref))
            tt = np.arange(len(ref))[seg] / fs
            basis = np.exp(-2j * np.pi * f * tt)
            yy = y[seg] - np.nanmean(y[seg])
            g = np.nansum(yy * basis) / np.sum(ref[seg] * basis)
            mags.append(float(20 * np.log10(abs(g))))
            phases.append(float(np.degrees(np.angle(g))))
        out[name] = {"magnitude_db": mags, "phase_deg": phases}
    return out


def run_experiments(sample_rate_hz: float = 20_000.0, seed: int = 1, out_dir: Path | None = None,
             harmonic_points: int = 40) -> dict:
    """Run every experiment and return the figures (and write plots if ``out_dir``).

    Returns
    -------
    dict
        JSON-ready: ``identification``, ``hysteresis`` (``before_percent``,
        ``after_percent``), ``tracking``, ``steps`` (list of ``shaper``,
        ``impulses``, ``overshoot_percent``, ``settling_time_ms``, ``final_um``, ``target_um``,
        ``final_error_um`` and ``final_error_percent``: the end of the hold against the target, %
        of the step), ``harmonic``, ``robust_steps`` (:func:`piezo_hil.apps.demo_robust.robust_steps`:
        zvd and robust with the truth's omega_n off by -10..+10 %, the model kept), ``tracking_preview`` (:func:`piezo_hil.apps.demo_tracking.tracking_preview`:
        ``frequency_hz``, ``rms_error_percent`` with preview, ...). ``tracking`` rows carry ``tracking_rms_percent`` and
        ``tracking_peak_percent``: the error against the reference, % of its range. ``accuracy``
        and ``creep``: :func:`piezo_hil.apps.demo_accuracy.run_accuracy`.
    """
    fs = float(sample_rate_hz)
    rig = _SimCantilevers(fs, seed)
    model, ident = _identify(rig, fs)
    tracking = _tracking(rig, model, fs)
    steps = _steps(rig, model, fs)
    freqs = np.geomspace(20.0, 2000.0, harmonic_points)
    harmonic = _harmonic(rig, model, fs, freqs)
    from piezo_hil.apps.demo_accuracy import identify_full, run_accuracy

    full = identify_full(rig, fs, ident["u_sine"], ident["y_sine"])  # issue 11: asymmetric PI and creep
    accuracy = run_accuracy(rig, model, full, fs)
    preview_rows = tracking_preview(model, fs, seed=rig.seed + 1)  # issue 12: preview beside the paper's chain
    main = next(r for r in tracking if r["amplitude_um"] == 15.0 and r["frequency_hz"] == 1.0)
    result = {
        "sample_rate_hz": fs,
        "identification": {
            "omega_n_rad_s": float(model.dynamics.omega_n),
            "zeta": float(model.dynamics.zeta),
            "amplitude_um_at_40v": ident["amplitude_um_at_40v"],
            "pi_fit_rms_um": model.provenance["pi_fit_rms_um"],
            "n_operators": int(model.pi.n_operators),
        },
        "hysteresis": {
            "before_percent": float(ident["hysteresis_before_percent"]),
            "after_percent": main["compensated"]["hysteresis_percent"],
        },
        "tracking": [{k: v for k, v in r.items() if k != "traces"} for r in tracking],
        "steps": [{k: v for k, v in r.items() if k != "trace"} for r in steps],
        "harmonic": harmonic,
        "robust_steps": demo_robust.robust_steps(model, fs, seed),
        **accuracy,
        "tracking_preview": preview_rows,
    }
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        save_model(model, out_dir / "model.json")
        save_model(full, out_dir / "model_full.json")
        from piezo_hil.apps.demo_plots import write_plots

        result["plots"] = [str(p) for p in write_plots(out_dir, ident, tracking, steps, harmonic)]
    return result


def format_table(result: dict) -> str:
    """The paper's value beside each simulated one, as a text table."""
    rows = [("quantity", "paper", "simulated", "note")]
    ident, hyst = result["identification"], result["hysteresis"]
    rows += [
        ("deflection amplitude at 40 V (um)", "~15", f"{ident['amplitude_um_at_40v']:.2f}", ""),
        ("omega_n from step (rad/s)", "3092", f"{ident['omega_n_rad_s']:.0f}", "identified from the simulated sensor"),
        ("zeta from step", "0.029", f"{ident['zeta']:.4f}", ""),
        ("hysteresis 1 Hz / 40 V, before (%)", "18.6", f"{hyst['before_percent']:.2f}", ""),
        ("hysteresis 1 Hz / 15 um, after (%)", "~0 (not visible)", f"{hyst['after_percent']:.2f}",
         "15-operator PI fitted to a different truth law: residual is honest"),
    ]
    for r in result["tracking"]:
        c, u = r["compensated"], r["uncompensated"]
        rows.append((f"tracking {r['amplitude_um']:g} um {r['frequency_hz']:g} Hz: rms err (um)", "",
                     f"{u['tracking_rms_um']:.3f} -> {c['tracking_rms_um']:.3f}",
                     f"hysteresis {u['hysteresis_percent']:.1f} % -> {c['hysteresis_percent']:.2f} %"))
        rows.append((f"tracking {r['amplitude_um']:g} um {r['frequency_hz']:g} Hz: max / rms err (% of range)", "",
                     f"{u['tracking_peak_percent']:.2f} / {u['tracking_rms_percent']:.2f} -> "
                     f"{c['tracking_peak_percent']:.2f} / {c['tracking_rms_percent']:.2f}",
                     "against the reference, beside the loop width above"))
    for s in result["steps"]:
        paper = PAPER["steps"].get(s["shaper"])
        p_os, p_ts = (f"{paper[0]:g}", paper[1]) if paper else ("", "")
        note = ""
        if s["shaper"] == "none":
            note = "D(s) alone: 91.3 %; the amplifier's first-order lag brings it to ~51 %"
        elif s["shaper"] == "zv":
            note = "ZV is the least robust shaper: residual from PI model error (paper: model/delay error)"
        rows.append((f"step 15 um, {s['shaper']} ({s['impulses']} imp): overshoot %", p_os,
                     f"{s['overshoot_percent']:.2f}", note))
        rows.append((f"step 15 um, {s['shaper']} ({s['impulses']} imp): 2 % settling (ms)", p_ts,
                     f"{s['settling_time_ms']:.2f}", ""))
        rows.append((f"step 15 um, {s['shaper']} ({s['impulses']} imp): final error vs target (%)", "",
                     f"{s['final_error_percent']:+.2f}", f"{s['final_error_um']:+.3f} um at the end of the hold"))
    rows += tracking_rows(result.get("tracking_preview", []))
    text = text_table(rows[0], rows[1:], right_align=False)
    if result.get("robust_steps"):
        text += ("\n\n15 um steps with the truth's omega_n off, the model kept (+-45 V, 20 V per sample):\n"
                 + demo_robust.format_robust(result["robust_steps"]))
    return text
