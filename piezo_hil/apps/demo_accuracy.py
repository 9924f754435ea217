"""The demo's accuracy figures (issue 11): static error against the target, and creep drift.

Two models identified from the same simulated measurements, each run through its chain:

- ``paper``: the classical PI (the paper's model, the demo's table) inverted alone;
- ``full``: the asymmetric PI ``y = P(Gamma[u])`` and the creep elements, identified from the
  same 40 V / 1 Hz sine and a 40 V step held :data:`CREEP_IDENT_HOLD_S`, compensated together
  (creep inverse, then the asymmetric PI's inverse).

The staircase goes to 33, 66, 97, 33 and -95 % of the identified range (ZVD-shaped steps held
2 s each, from rest); its static error is the mean deflection over the last 20 ms of each hold
against the target, in um and in % of the target. The creep hold is a 15 um ZVD step held
60 s; its drift is the largest excursion of the deflection (50 ms means) from its value
:data:`DRIFT_FROM_S` after the step, in % of the step, signed. The simulator runs as fast as it
can (the hold takes about a second, not a minute).
"""

from __future__ import annotations

import numpy as np

from piezo_hil.apps.identify import identify_model, sine_drive, step_drive
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.formatting import text_table
from piezo_hil.numerics.shaping import shaper as make_shaper
from piezo_hil.stages import PIStage, ShaperStage

__all__ = ["STAIRCASE_FRACTIONS", "staircase_targets", "compensate", "identify_full", "run_accuracy",
           "format_accuracy", "hold_drift_percent", "CREEP_IDENT_HOLD_S", "CREEP_HOLD_S", "DRIFT_FROM_S"]

STAIRCASE_FRACTIONS = (0.33, 0.66, 0.97, 0.33, -0.95)
"""Staircase targets as fractions of the identified range (positive: of its top, negative: of its bottom)."""
STAIRCASE_HOLD_S = 2.0
CREEP_IDENT_HOLD_S = 20.0
"""How long the identification's 40 V step is held for the creep (s)."""
CREEP_HOLD_S = 60.0
"""The compensated hold whose drift is reported (s)."""
DRIFT_FROM_S = 0.1
"""Drift is measured from this long after the step (s): the vibration has settled."""
_PRE_S = 0.005
_WINDOW_S = 0.02


def staircase_targets(output_range_um, fractions=STAIRCASE_FRACTIONS) -> list[float]:
    """Targets (um): ``f * high`` for ``f > 0``, ``|f| * low`` for ``f < 0`` of ``output_range_um``."""
    lo, hi = (float(x) for x in output_range_um)
    return [f * hi if f > 0 else -f * lo for f in fractions]


def compensate(ref: np.ndarray, model: CompensationModel, chain: str, sample_rate_hz: float,
               shaper_name: str = "zvd") -> np.ndarray:
    """The voltage the ``paper`` or ``full`` chain commands for the reference ``ref`` (um), from rest."""
    sh = make_shaper(shaper_name, model.dynamics.omega_n, model.dynamics.zeta)
    lo, hi = model.output_range_um
    shaped = np.empty_like(ref)
    ShaperStage(sh, sample_rate_hz).process(np.clip(ref, lo, hi), shaped)
    u = np.empty_like(ref)
    if chain == "paper":
        PIStage.inverse_of(model.pi).process(shaped, u)
        return u
    if chain != "full":
        raise ValueError(f"chain {chain!r}: expected 'paper' or 'full'")
    from piezo_hil.stages.creep import CreepStage
    from piezo_hil.stages.gpi import AsymmetricPIInverseStage
    from piezo_hil.stages.lag import LagStage

    # the full chain's order: lag model -> creep inverse -> asymmetric PI inverse -> lag inverse
    x = shaped.copy()
    tau = model.amplifier_lag_s
    if tau:
        LagStage(tau, sample_rate_hz).process(x, x)
    if model.creep is not None:
        CreepStage(model.creep, sample_rate_hz, inverse=True).process(x, x)
    if model.asymmetric is None:
        PIStage.inverse_of(model.pi).process(x, u)
    else:
        AsymmetricPIInverseStage(model.asymmetric).process(x, u)
    if tau:
        LagStage(tau, sample_rate_hz, inverse=True).process(u, u)
    return u


def identify_full(rig, fs: float, u_sine: np.ndarray, y_sine: np.ndarray,
                  hold_s: float = CREEP_IDENT_HOLD_S, **options) -> CompensationModel:
    """The asymmetric PI and the creep from the sine and a 40 V step held ``hold_s`` (fresh cantilever).

    ``options`` go to :func:`~piezo_hil.apps.identify.identify_model` (e.g. ``threshold_exponent``).
    """
    k0 = int(round(_PRE_S * fs))
    u_step = step_drive(40.0, _PRE_S + hold_s, fs, pre_s=_PRE_S)
    y_step = rig.voltage(u_step)
    t = np.arange(len(u_step) - k0) / fs
    m = int(round(0.115 * fs))
    start = float(np.mean(y_step[:k0]))
    return identify_model(u_sine, y_sine, t[:m], y_step[k0:k0 + m], u_step=u_step[k0:k0 + m], asymmetric=True,
                          creep_hold=(t, y_step[k0:], start),
                          provenance={"source": "piezo-hil demo, simulated cantilever", "sample_rate_hz": fs},
                          **options)


def _staircase(rig, model: CompensationModel, chain: str, fs: float, name: str) -> list[dict]:
    targets = staircase_targets(model.output_range_um)
    k0, n_hold = int(round(_PRE_S * fs)), int(round(STAIRCASE_HOLD_S * fs))
    ref = np.zeros(k0 + n_hold * len(targets))
    for i, x in enumerate(targets):
        ref[k0 + i * n_hold:k0 + (i + 1) * n_hold] = x
    y = rig.voltage(compensate(ref, model, chain, fs))
    w = int(round(_WINDOW_S * fs))
    rows = []
    for i, x in enumerate(targets):
        end = k0 + (i + 1) * n_hold
        err = float(np.nanmean(y[end - w:end])) - x
        rows.append({"target_um": float(x), "error_um": err, "error_percent": float(100 * err / abs(x)),
                     "model": name})
    return rows


def hold_drift_percent(y: np.ndarray, k_step: int, fs: float, step_um: float) -> float:
    """Largest excursion (signed, % of ``step_um``) of 50 ms means from the one at :data:`DRIFT_FROM_S`."""
    w = int(round(0.05 * fs))
    seg = y[k_step + int(round(DRIFT_FROM_S * fs)):]
    means = np.nanmean(seg[: seg.shape[0] // w * w].reshape(-1, w), axis=1)
    d = means - means[0]
    return float(100 * d[int(np.argmax(np.abs(d)))] / abs(step_um))


def _creep_hold(rig, model: CompensationModel, chain: str, fs: float, target_um: float = 15.0) -> float:
    k0 = int(round(_PRE_S * fs))
    ref = np.zeros(k0 + int(round(CREEP_HOLD_S * fs)))
    ref[k0:] = target_um
    y = rig.voltage(compensate(ref, model, chain, fs))
    return hold_drift_percent(y, k0, fs, target_um)


def _sine(rig, model: CompensationModel, chain: str, fs: float, amplitude_um: float) -> dict:
    ref = sine_drive(amplitude_um, 1.0, 2.0, fs)
    y = rig.voltage(compensate(ref, model, chain, fs, shaper_name="none"))
    last = slice(len(ref) // 2, None)  # the second cycle, as the demo's tracking rows
    err = y[last] - ref[last]
    return {"model": chain, "amplitude_um": float(amplitude_um), "frequency_hz": 1.0,
            "tracking_peak_percent": float(100 * np.nanmax(np.abs(err)) / np.ptp(ref)),
            "tracking_rms_percent": float(100 * np.sqrt(np.nanmean(err ** 2)) / np.ptp(ref))}


def run_accuracy(rig, classical: CompensationModel, full: CompensationModel, fs: float) -> dict:
    """``accuracy`` (the staircase, both chains), ``creep`` (60 s hold, both chains) and
    ``sine_accuracy`` (1 Hz sine of 15 um, or 97 % of the smaller half of the full model's
    range where that is less: a reference beyond the range is clipped), JSON-ready."""
    rows = _staircase(rig, classical, "paper", fs, "paper") + _staircase(rig, full, "full", fs, "full")
    amp = min(15.0, 0.97 * min(full.output_range_um[1], -full.output_range_um[0]))
    return {
        "accuracy": rows,
        "sine_accuracy": [_sine(rig, classical, "paper", fs, amp), _sine(rig, full, "full", fs, amp)],
        "creep": {"hold_s": CREEP_HOLD_S,
                  "drift_percent_uncompensated": _creep_hold(rig, classical, "paper", fs),
                  "drift_percent_compensated": _creep_hold(rig, full, "full", fs)},
    }


def format_accuracy(result: dict) -> str:
    """The before/after table: static error of each staircase hold, and the creep drift."""
    paper = [r for r in result["accuracy"] if r["model"] == "paper"]
    full = [r for r in result["accuracy"] if r["model"] == "full"]
    rows = []
    for i, (p, f) in enumerate(zip(paper, full)):
        rows.append((f"staircase hold {i + 1}: target (um)", f"{p['target_um']:+.3f}", f"{f['target_um']:+.3f}", ""))
        rows.append((f"staircase hold {i + 1}: error vs target (um / %)",
                     f"{p['error_um']:+.4f} / {p['error_percent']:+.3f}",
                     f"{f['error_um']:+.4f} / {f['error_percent']:+.3f}", "< 0.2 % or 10 nm"))
    c = result["creep"]
    rows.append((f"creep drift over a {c['hold_s']:g} s hold (% of the step)",
                 f"{c['drift_percent_uncompensated']:+.4f}", f"{c['drift_percent_compensated']:+.4f}", "< 0.05 %"))
    for p, f in zip(*(([r for r in result.get("sine_accuracy", []) if r["model"] == m]) for m in ("paper", "full"))):
        rows.append((f"sine {p['amplitude_um']:.3g} um {p['frequency_hz']:g} Hz: max / rms err (% of range)",
                     f"{p['tracking_peak_percent']:.3f} / {p['tracking_rms_percent']:.3f}",
                     f"{f['tracking_peak_percent']:.3f} / {f['tracking_rms_percent']:.3f}", "max < 0.3 %"))
    return text_table(("accuracy (2 s holds, ZVD)", "classical PI (paper chain)", "asymmetric PI + creep (full chain)",
                       "target"), rows, right_align=False)
