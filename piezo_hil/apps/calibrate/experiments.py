"""The identification and verification runs, and the model identified from the recorded one."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.apps.calibrate.plan import CalibrationPlan, demag_path
from piezo_hil.apps.demo_accuracy import staircase_targets
from piezo_hil.apps.rig import Rig
from piezo_hil.errors import CommandError, RecordingError


def _identification_run(rig: Rig, plan: CalibrationPlan, st: dict[str, Any]) -> dict[str, Any]:
    gain = float(st["model"]["gain_um_per_v"])
    lo, hi = (float(x) for x in st["limits"]["reference_range_um"])
    reach = min(hi, -lo) / gain
    for name in ("amplitude_v", "step_v"):
        v = getattr(plan, name)
        if v > reach:
            raise CommandError(
                f"{name} = {v:g} V: uncompensated, the loaded model's reference range [{lo:g}, {hi:g}] um at "
                f"{gain:g} um/V reaches only {reach:.3f} V; lower it or load a model identified over a wider range")
    um = lambda v: float(v) * gain  # noqa: E731 - a voltage as the reference the linear gain maps back to it
    rig.send({"type": "shaper", "name": "none"})
    rig.send({"type": "hysteresis_compensation", "enabled": False})
    arm = rig.send({"type": "arm", "label": "calibrate-identify"})
    rig.log(f"identification run {arm['run']}")
    _record_settings(rig, "none", False)
    demag = [um(v) for v in demag_path(plan.amplitude_v, plan.demag_frequency_hz, plan.demag_cycles, plan.demag_dt_s)]
    demag_cmd = {"type": "trajectory", "points_um": demag, "dt_s": plan.demag_dt_s, "preview": False}
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    sine = rig.motion({"type": "sine", "amplitude_um": um(plan.amplitude_v), "frequency_hz": plan.frequency_hz,
                       "offset_um": 0.0, "cycles": plan.cycles, "preview": False}, plan.rest_s, "identification sine")
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    step = rig.motion({"type": "step", "target_um": um(plan.step_v)}, plan.identification_hold_s,
                      "identification step" + (f" (held {plan.creep_hold_s:g} s for the creep)" if plan.creep_hold_s
                                               else ""))
    rig.motion({"type": "step", "target_um": 0.0}, plan.step_hold_s, "step back to 0 V")
    sweep, sweep_run = [], None
    if plan.sweep_points:
        # a run of its own: the analysis makes one harmonic response of it, without the 40 V sine
        sweep_run = rig.send({"type": "run_start", "label": "calibrate-sweep"})["run"]
        for f in np.geomspace(plan.sweep_min_hz, plan.sweep_max_hz, plan.sweep_points):
            cycles = float(max(6.0, math.ceil(0.06 * f)))
            sweep.append(rig.motion({"type": "sine", "amplitude_um": um(plan.sweep_v), "frequency_hz": float(f),
                                     "offset_um": 0.0, "cycles": cycles, "preview": False}, 0.0,
                                    f"sweep sine {f:.1f} Hz"))
    rig.send({"type": "disarm"})
    return {"run": arm["run"], "sine": int(sine["sample"]), "step": int(step["sample"]), "gain_um_per_v": gain,
            "sweep": [int(r["sample"]) for r in sweep], "sweep_run": sweep_run}


def _record_settings(rig: Rig, shaper: str, hysteresis: bool) -> None:
    """Repeat the settings once armed (no change at rest), so the run's own commands say them.

    Settings sent while disarmed are not in the run file, and the analysis would take the
    config's (shaper zvd, compensation on) for the segments.
    """
    rig.send({"type": "shaper", "name": shaper})
    rig.send({"type": "hysteresis_compensation", "enabled": hysteresis})


def _verification_run(rig: Rig, plan: CalibrationPlan, model) -> dict[str, Any]:
    lo, hi = (float(x) for x in model.output_range_um)
    if not plan.verify_step_um <= hi:
        raise CommandError(f"verify_step_um = {plan.verify_step_um:g} um leaves the identified output range "
                           f"[{lo:.3f}, {hi:.3f}] um")
    # an asymmetric actuator reaches less on one side: the sine stays inside the range
    sine_um = min(plan.verify_sine_um, 0.97 * min(hi, -lo))
    if sine_um < plan.verify_sine_um:
        rig.log(f"verification sine: {sine_um:.3f} um (97 % of the identified range's smaller half), not "
                f"{plan.verify_sine_um:g} um")
    rig.send({"type": "shaper", "name": "none"})
    rig.send({"type": "hysteresis_compensation", "enabled": True})
    arm = rig.send({"type": "arm", "label": "calibrate-verify"})
    rig.log(f"verification run {arm['run']}")
    _record_settings(rig, "none", True)
    # the full identified range: through the inverse, the identification's full voltage swing
    demag = demag_path(0.999 * min(hi, -lo), plan.demag_frequency_hz, plan.demag_cycles, plan.demag_dt_s)
    demag_cmd = {"type": "trajectory", "points_um": demag.tolist(), "dt_s": plan.demag_dt_s, "preview": False}
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    rig.send({"type": "shaper", "name": plan.verify_shaper})
    step = rig.motion({"type": "step", "target_um": plan.verify_step_um}, plan.step_hold_s, "verification step")
    rig.motion({"type": "step", "target_um": 0.0}, plan.step_hold_s, "step back to 0 um")
    rig.send({"type": "shaper", "name": "none"})
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    sine = rig.motion({"type": "sine", "amplitude_um": sine_um, "frequency_hz": plan.verify_sine_hz,
                       "offset_um": 0.0, "cycles": plan.verify_cycles, "preview": False}, plan.rest_s,
                      "verification sine")
    # the staircase (issue 11): static error against the target at the end of each hold
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    rig.send({"type": "shaper", "name": plan.verify_shaper})
    stairs = []
    for target in staircase_targets(model.output_range_um, plan.staircase):
        reply = rig.motion({"type": "step", "target_um": target}, plan.staircase_hold_s,
                           f"staircase step to {target:.3f} um")
        stairs.append(int(reply["sample"]))
    rig.motion({"type": "step", "target_um": 0.0}, plan.step_hold_s, "step back to 0 um")
    rig.send({"type": "disarm"})
    return {"run": arm["run"], "step": int(step["sample"]), "sine": int(sine["sample"]), "staircase": stairs}


def _segment(segments, kind: str, start: int, path: Path):
    for seg in segments:
        if seg.kind == kind and seg.start_sample == start:
            return seg
    raise RecordingError(f"{path}: no recorded {kind} segment starting at sample {start} "
                         f"(segments: {[(s.kind, s.start_sample) for s in segments]})")


def _identify(path: Path, ident: dict[str, Any], plan: CalibrationPlan, st: dict[str, Any]):
    """The model from the recorded identification run (voltage and deflection as recorded)."""
    from piezo_hil.analysis.session import run_segments, segment_samples
    from piezo_hil.apps.identify import identify_model

    segments = run_segments(path)
    fs = float(st["sample_rate_hz"])
    seg = _segment(segments, "sine", ident["sine"], path)
    n = int(seg.program_samples or 0)
    data = segment_samples(path, seg)
    u_sine = np.asarray(data["voltage_v"][:n], dtype=np.float64)
    y_sine = np.asarray(data["deflection_um"][:n], dtype=np.float64)
    if n == 0 or u_sine.shape[0] != n:
        raise RecordingError(f"{path}: the identification sine has {u_sine.shape[0]} of its {n} samples")
    seg_step = _segment(segments, "step", ident["step"], path)
    m = int(round(plan.step_record_s * fs))
    m_hold = max(m, int(round(plan.creep_hold_s * fs)))
    data = segment_samples(path, seg_step)
    y_hold = np.asarray(data["deflection_um"][:m_hold], dtype=np.float64)
    u_step = np.asarray(data["voltage_v"][:m], dtype=np.float64)  # as sent (limits included): the lag's input
    if y_hold.shape[0] != m_hold or u_step.shape[0] != m:
        raise RecordingError(f"{path}: the identification step has {y_hold.shape[0]} of its {m_hold} samples")
    y_step = y_hold[:m]
    t_step = np.arange(m) / fs
    # the plant answers a command from the next sample on: the step's first sample is the rest
    creep_hold = (np.arange(m_hold) / fs, y_hold, float(y_hold[0])) if plan.creep_hold_s else None
    from piezo_hil import __version__

    provenance = {
        "source": "piezo-hil calibrate, through the daemon",
        "tool": "piezo_hil.calibrate",
        "piezo_hil_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "rig": st.get("rig"),
        "driver": (st.get("driver") or {}).get("name"),
        "sample_rate_hz": fs,
        "run": path.name,
        "segments": {"sine": [seg.start_sample, seg.start_sample + n],
                     "step": [seg_step.start_sample, seg_step.start_sample + m_hold]},
        "previous_model": (st.get("model") or {}).get("path"),
    }
    model = identify_model(u_sine, y_sine, t_step, y_step, u_step=u_step, n_operators=plan.n_operators,
                           provenance=provenance, asymmetric=plan.asymmetric, degree=plan.degree, creep_hold=creep_hold)
    last = slice(n // 2, None)
    extra = {"amplitude_um_at_40v": float(np.ptp(y_sine[last]) / 2), "sine_start_um": float(y_sine[0])}
    return model, extra
