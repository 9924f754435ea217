"""What a calibration runs and how it is judged: the plan, the thresholds, the result, the paths."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.errors import ModelError, RecordingError


@dataclass(frozen=True)
class CalibrationPlan:
    """The experiments (defaults: the paper's, as the demo runs them).

    Attributes
    ----------
    amplitude_v, frequency_hz, cycles : float
        Identification sine: V, Hz, periods (from phase 0; the fit uses all of it).
    step_v : float
        Identification voltage step (V), from 0 V after a demagnetisation.
    step_hold_s, step_record_s : float
        How long each step is held (s) and how much of it the identification uses (s).
    creep_hold_s : float
        How long the identification step is held for the creep model (s; 0: no creep model).
        The model must predict a 60 s hold: at least 10 s; 20 s (the default) leaves a
        prediction error of a few hundredths of a percent of the step on the truths tested.
    n_operators : int
        PI operators.
    asymmetric, degree : bool, int
        Identify the asymmetric PI (output polynomial of ``degree``) rather than the classical PI.
    demag_frequency_hz, demag_cycles, demag_dt_s : float, int, float
        Demagnetisation: a flat first cycle then a linear decay to 0 over ``demag_cycles``
        periods, sent as a trajectory sampled every ``demag_dt_s`` (resampled linearly).
    rest_s : float
        Wait after each demagnetisation and before each experiment's end (s).
    verify_step_um, verify_shaper : float, str
        Verification step (um, from rest) and its shaper.
    verify_sine_um, verify_sine_hz, verify_cycles : float
        Verification sine (compensated, no shaper).
    sweep_points, sweep_v, sweep_min_hz, sweep_max_hz : int, float
        Optional sweep of uncompensated sines (0 points: none).
    staircase, staircase_hold_s : tuple of float, float
        Verification staircase: targets as fractions of the identified range (positive: of its
        top, negative: of its bottom), each held ``staircase_hold_s`` (s), with ``verify_shaper``.
    """

    amplitude_v: float = 40.0
    frequency_hz: float = 1.0
    cycles: float = 2.0
    step_v: float = 40.0
    step_hold_s: float = 0.12
    step_record_s: float = 0.115
    creep_hold_s: float = 20.0
    n_operators: int = 15
    asymmetric: bool = True
    degree: int = 3
    demag_frequency_hz: float = 20.0
    demag_cycles: int = 40
    demag_dt_s: float = 5e-4
    rest_s: float = 0.02
    verify_step_um: float = 15.0
    verify_shaper: str = "zvd"
    verify_sine_um: float = 15.0
    verify_sine_hz: float = 1.0
    verify_cycles: float = 2.0
    sweep_points: int = 0
    sweep_v: float = 5.0
    sweep_min_hz: float = 20.0
    sweep_max_hz: float = 2000.0
    staircase: tuple = (0.33, 0.66, 0.97, 0.33, -0.95)
    staircase_hold_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("amplitude_v", "frequency_hz", "cycles", "step_v", "step_hold_s", "step_record_s",
                     "demag_frequency_hz", "demag_dt_s", "verify_step_um", "verify_sine_um", "verify_sine_hz",
                     "verify_cycles", "sweep_v", "sweep_min_hz", "sweep_max_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ModelError(f"{name} = {v!r} must be finite and > 0")
        if not self.step_record_s <= self.step_hold_s:
            raise ModelError(f"step_record_s = {self.step_record_s} s must be <= step_hold_s = {self.step_hold_s} s")
        if not (isinstance(self.n_operators, int) and 2 <= self.n_operators <= 200):
            raise ModelError(f"n_operators = {self.n_operators!r} must be an integer in [2, 200]")
        if not (isinstance(self.demag_cycles, int) and self.demag_cycles >= 2):
            raise ModelError(f"demag_cycles = {self.demag_cycles!r} must be an integer >= 2")
        if not (isinstance(self.sweep_points, int) and (self.sweep_points == 0 or self.sweep_points >= 3)):
            raise ModelError(f"sweep_points = {self.sweep_points!r} must be 0 (no sweep) or an integer >= 3")
        if not self.rest_s >= 0:
            raise ModelError(f"rest_s = {self.rest_s!r} must be >= 0")
        if not (isinstance(self.creep_hold_s, (int, float)) and (self.creep_hold_s == 0 or 10.0 <= self.creep_hold_s
                                                                  <= 600.0)):
            raise ModelError(f"creep_hold_s = {self.creep_hold_s!r} must be 0 (no creep model) or in [10, 600] s "
                             "(the model predicts a 60 s hold from it)")
        if not all(isinstance(f, (int, float)) and 0 < abs(f) <= 1 for f in self.staircase):
            raise ModelError(f"staircase = {self.staircase!r}: each target must be a fraction of the range in "
                             "[-1, 0) or (0, 1]")
        if not (isinstance(self.staircase_hold_s, (int, float)) and 0.05 <= self.staircase_hold_s <= 600):
            raise ModelError(f"staircase_hold_s = {self.staircase_hold_s!r} must be in [0.05, 600] s")

    @property
    def identification_hold_s(self) -> float:
        """How long the identification step is held (s): for the dynamics and, if asked, the creep."""
        return max(self.step_hold_s, self.creep_hold_s)


@dataclass(frozen=True)
class Thresholds:
    """Verification bounds (strict: a figure must be below its bound).

    ``static_error_percent`` bounds the static error at the end of every hold of the
    verification (the shaped step and each staircase step): the mean deflection over the last
    20 ms of the hold against the commanded target, in % of the target, or
    ``static_error_floor_um`` where that is larger (the sensor's 10 nm resolution). The default
    0.5 % is issue 11's bound after calibration on a truth it has not seen (0.2 % on the shipped
    one); the classical PI leaves about 2 % on the shipped simulated truth and fails it.
    """

    hysteresis_percent: float = 2.0
    overshoot_percent: float = 1.0
    settling_ms: float = 5.0
    static_error_percent: float = 0.5
    static_error_floor_um: float = 0.01

    def __post_init__(self) -> None:
        for name in ("hysteresis_percent", "overshoot_percent", "settling_ms", "static_error_percent",
                     "static_error_floor_um"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ModelError(f"thresholds.{name} = {v!r} must be finite and > 0")


@dataclass
class Calibration:
    """What a calibration measured and decided.

    Attributes
    ----------
    passed : bool
        Every verification figure below its threshold.
    reasons : list of str
        Why it failed (empty when it passed).
    figures : dict
        JSON-ready: ``identification``, ``hysteresis`` (``before_percent``,
        ``after_percent``), ``steps`` (before / after rows), ``sines``, ``runs``,
        ``thresholds``, ``model`` (the file written, or None), ``daemon_model``.
    model : CompensationModel or None
        The identified model (None if the identification failed).
    analyses : dict
        ``identify`` / ``verify`` :class:`~piezo_hil.analysis.session.RunAnalysis`.
    """

    passed: bool = False
    reasons: list[str] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)
    model: Any = None
    analyses: dict[str, Any] = field(default_factory=dict)


def demag_path(amplitude: float, frequency_hz: float = 20.0, cycles: int = 40, dt_s: float = 5e-4) -> np.ndarray:
    """A demagnetising path: one full-amplitude cycle, then a linear decay to 0 over the rest.

    The first peak (``amplitude``) wipes the memory of every swing smaller than it (play
    operators keep only the dominant extrema), the slow decay leaves each operator within
    ``amplitude / cycles`` of zero.

    Parameters
    ----------
    amplitude : float
        Peak (V or um: the unit of the reference it is sent as), > 0.
    frequency_hz : float
        Oscillation frequency (Hz); quasi-static against the actuator's resonance.
    cycles : int
        Periods in all (>= 2).
    dt_s : float
        Point spacing (s).

    Returns
    -------
    ndarray
        Points from 0 to 0, ``round(cycles / (frequency_hz dt_s)) + 1`` of them.

    Examples
    --------
    >>> p = demag_path(40.0, 20.0, 4, 5e-4)
    >>> len(p), float(p[0]), float(p[-1]), round(float(p.max()), 6)
    (401, 0.0, 0.0, 40.0)
    """
    if not (math.isfinite(amplitude) and amplitude > 0 and frequency_hz > 0 and dt_s > 0 and cycles >= 2):
        raise ModelError(f"demag_path: amplitude {amplitude!r}, frequency_hz {frequency_hz!r}, dt_s {dt_s!r} "
                         f"must be > 0 and cycles {cycles!r} >= 2")
    period = 1.0 / frequency_hz
    total = cycles * period
    n = int(round(total / dt_s))
    t = np.arange(n + 1) * dt_s
    envelope = np.clip((total - t) / (total - period), 0.0, 1.0)
    path = amplitude * envelope * np.sin(2.0 * np.pi * frequency_hz * t)
    path[0] = path[-1] = 0.0
    return path


def default_model_path(rig: str, when: float | None = None, folder: str | Path | None = None) -> Path:
    """``model_<rig>_<UTC time>.json`` in ``folder`` (default: the shipped configs folder; never overwrites)."""
    from piezo_hil.paths import CONFIG_DIR

    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if when is None else when))
    return Path(CONFIG_DIR if folder is None else folder) / f"model_{rig}_{stamp}.json"


# ------------------------------------------------------------------------------ figures


def _row(rows: list[dict], start: int) -> dict[str, Any]:
    for r in rows:
        if r["start_sample"] == start:
            return r
    raise RecordingError(f"the analysis has no segment starting at sample {start}")


_STEP_KEYS = ("start_sample", "shaper", "hysteresis_compensation", "target_um", "start_um", "final_um",
              "overshoot_percent", "settling_time_ms", "rise_time_ms", "steady_state_error_um",
              "residual_vibration_um", "hold_final_um", "final_error_um", "final_error_percent")
_SINE_KEYS = ("start_sample", "shaper", "hysteresis_compensation", "frequency_hz", "amplitude_um",
              "hysteresis_percent", "hysteresis_reference_percent", "tracking_rms_um", "tracking_peak_um",
              "tracking_rms_percent", "tracking_peak_percent")


def _pick(row: dict[str, Any], keys) -> dict[str, Any]:
    return {k: row.get(k) for k in keys}


def hold_error(row: dict[str, Any], what: str) -> dict[str, Any]:
    """A step row's static error against its target: the end of its hold, um and % of the target."""
    final, target = row.get("hold_final_um"), float(row["target_um"])
    err = None if final is None else float(final) - target
    return {"what": what, "start_sample": row["start_sample"], "target_um": target, "hold_final_um": final,
            "error_um": err, "error_percent": None if err is None else 100.0 * err / abs(target)}


def _judge(after: dict[str, Any], holds: list[dict[str, Any]], thresholds: Thresholds) -> list[str]:
    reasons = []
    h = after["hysteresis_percent"]
    if h is None or not h < thresholds.hysteresis_percent:
        reasons.append(f"compensated hysteresis {_fmt(h)} % is not below {thresholds.hysteresis_percent:g} % "
                       "(--max-hysteresis)")
    os_ = after["overshoot_percent"]
    if os_ is None or not os_ < thresholds.overshoot_percent:
        reasons.append(f"{after['shaper']} step overshoot {_fmt(os_)} % is not below "
                       f"{thresholds.overshoot_percent:g} % (--max-overshoot)")
    ts = after["settling_time_ms"]
    if ts is None or not ts < thresholds.settling_ms:
        what = "did not settle within the record" if ts is None else f"settles (2 %) in {ts:.3f} ms"
        reasons.append(f"{after['shaper']} step {what}, not below {thresholds.settling_ms:g} ms (--max-settling-ms)")
    for hold in holds:
        err = hold.get("error_um")
        bound = max(thresholds.static_error_percent * abs(hold["target_um"]) / 100.0, thresholds.static_error_floor_um)
        if err is None or not abs(err) < bound:
            what = "n/a" if err is None else f"{err:+.4f} um ({hold['error_percent']:+.3f} % of the target)"
            reasons.append(f"{hold['what']} to {hold['target_um']:.3f} um: static error {what} at the end of its hold "
                           f"is not below {thresholds.static_error_percent:g} % of the target or "
                           f"{thresholds.static_error_floor_um:g} um ({bound:.4f} um; --max-static-error)")
    return reasons


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)
