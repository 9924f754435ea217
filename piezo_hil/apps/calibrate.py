"""``piezo-hil calibrate``: identify both compensators from the rig itself, through a running daemon.

The paper's procedure, run by the daemon (any driver) and recorded like any other run:

1. *Identification run* (label ``calibrate-identify``). Hysteresis compensation off and
   no shaper, so the loop commands ``U = reference / gain_um_per_v`` of the loaded model:
   a reference of ``V * gain`` um is a voltage of ``V`` volts, whatever that model is
   (only its reference range bounds it). A demagnetisation (a decaying 20 Hz oscillation
   from the full amplitude to 0 V) puts the actuator in its virgin state, then the 40 V,
   1 Hz sine (2 cycles) for the PI model; another demagnetisation, then a 40 V step held
   120 ms for omega_n and zeta; optionally a sweep of small sines (``--sweep``), cut into a
   run of its own (``calibrate-sweep``) so its harmonic response is the sweep's alone.
2. That run is read back (:class:`~piezo_hil.runfile.RunFile`, its segments from the
   recorded commands: :func:`~piezo_hil.analysis.session.run_segments`) and the
   recorded voltage and deflection go to :func:`~piezo_hil.identify.identify_model`,
   the identification the demo runs offline. The inverse and the shaper are built to
   check that they exist.
3. *Verification run* (``calibrate-verify``) with the candidate loaded by ``reload_model``,
   hysteresis compensation on: a demagnetisation in um through the new inverse (its first
   full swing wipes the memory of the actuator and of the daemon's estimate of its state
   alike, so they agree whatever came before, and the decay leaves both at rest),
   a 15 um step with the 3-impulse shaper (ZVD), another demagnetisation, a compensated
   15 um, 1 Hz sine (2 cycles, no shaper). Both runs are analysed with
   :func:`~piezo_hil.analysis.session.analyze_run`: the figures are those
   ``piezo-hil analyze`` prints for the same files.
4. Pass (compensated hysteresis < 2 %, overshoot < 1 %, 2 % settling < 5 ms): the model
   file is written and the daemon reloads it from there. Fail: nothing is written, the
   previous model is reloaded, the reasons are printed, exit status 1.

Shaper and hysteresis compensation are put back as they were in both cases. Calibrate
refuses to take over an armed daemon, and shares a filesystem with it: it reads the
daemon's run files (``--runs DIR`` if the daemon's paths are not valid here) and hands it
the candidate model by path. It reads nothing but the daemon's replies and recordings.

Exit status: 0 model verified and written, 1 verification failed or an experiment could
not run (the reason is printed), 2 no daemon answered or a usage error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from piezo_hil.errors import CommandError, ConfigError, ModelError, PiezoHilError, RecordingError

__all__ = [
    "CalibrationPlan",
    "Thresholds",
    "Calibration",
    "calibrate",
    "demag_path",
    "default_model_path",
    "write_calibration_report",
]

_MCAP_MAGIC = b"\x89MCAP0\r\n"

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
    n_operators : int
        PI operators.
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
    """

    amplitude_v: float = 40.0
    frequency_hz: float = 1.0
    cycles: float = 2.0
    step_v: float = 40.0
    step_hold_s: float = 0.12
    step_record_s: float = 0.115
    n_operators: int = 15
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


@dataclass(frozen=True)
class Thresholds:
    """Verification bounds (strict: a figure must be below its bound)."""

    hysteresis_percent: float = 2.0
    overshoot_percent: float = 1.0
    settling_ms: float = 5.0

    def __post_init__(self) -> None:
        for name in ("hysteresis_percent", "overshoot_percent", "settling_ms"):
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


# ------------------------------------------------------------------------------ the daemon


class _Rig:
    """Commands to one daemon, and waits measured in loop samples (paced or not)."""

    def __init__(self, client, timeout_s: float, log: Callable[[str], None]) -> None:
        self.client = client
        self.timeout_s = float(timeout_s)
        self.log = log
        st = self.status()
        self.fs = float(st["sample_rate_hz"])
        self._last = (int(st["sample"]), time.monotonic())
        self.rate = self.fs

    def send(self, cmd: dict[str, Any]) -> dict[str, Any]:
        reply = self.client.command(cmd, timeout=self.timeout_s)
        if reply.get("ok") is not True:
            raise CommandError(f"the daemon refused {_short(cmd)}: {reply.get('error', reply)}")
        return reply

    def status(self) -> dict[str, Any]:
        st = self.client.status(self.timeout_s)
        if st.get("ok") is False:
            raise CommandError(f"status: {st.get('error')}")
        return st

    def _observe(self, st: dict[str, Any]) -> None:
        k, t = int(st["sample"]), time.monotonic()
        k0, t0 = self._last
        if t - t0 > 1e-3 and k > k0:
            self.rate = max(self.fs / 10.0, (k - k0) / (t - t0))
        self._last = (k, t)

    def wait_sample(self, target: int, what: str) -> dict[str, Any]:
        """Wait until the loop has produced sample ``target`` while staying armed."""
        st = self.status()
        self._observe(st)
        left = target - int(st["sample"])
        deadline = time.monotonic() + 3.0 * max(left, 0) / self.fs + 10.0
        while True:
            if st["state"] != "armed":
                cause = (st.get("fault") or st.get("last_fault") or {}).get("cause", "")
                raise CommandError(f"{what}: the daemon left the armed state ({st['state']}"
                                   f"{': ' + cause if cause else ''}) at sample {st['sample']}")
            left = target - int(st["sample"])
            if left <= 0:
                return st
            if time.monotonic() > deadline:
                raise CommandError(f"{what}: the loop did not reach sample {target} in time "
                                   f"(at {st['sample']}, {self.rate:.0f} samples/s)")
            # unpaced, the rate swings with the machine's load: short naps keep the overshoot small
            cap = 0.5 if self.rate < 1.5 * self.fs else 0.02
            time.sleep(min(cap, max(0.001, 0.9 * left / self.rate)))
            st = self.status()
            self._observe(st)

    def motion(self, cmd: dict[str, Any], after_s: float, what: str) -> dict[str, Any]:
        """Send a motion command and wait until its program ended ``after_s`` ago."""
        reply = self.send(cmd)
        end = int(reply.get("end_sample", reply["sample"]))
        self.wait_sample(end + int(round(after_s * self.fs)), what)
        return reply

    def wait_rest(self, what: str) -> dict[str, Any]:
        """Wait until disarmed with the output ramp finished (reload_model needs it)."""
        deadline = time.monotonic() + self.timeout_s + 10.0
        while True:
            st = self.status()
            if st["state"] != "armed" and not st.get("ramping"):
                return st
            if time.monotonic() > deadline:
                raise CommandError(f"{what}: the daemon is still {st['state']}"
                                   f"{' and ramping' if st.get('ramping') else ''}")
            time.sleep(0.002 if self.rate > 2 * self.fs else 0.02)


def _short(cmd: dict[str, Any]) -> str:
    if "points_um" in cmd:
        cmd = {**cmd, "points_um": f"[{len(cmd['points_um'])} points]"}
    return json.dumps(cmd)


def _local_run(path: str, runs_dir: Path | None, timeout_s: float = 30.0) -> Path:
    """The daemon's run file here, once it is finished (footer written on its closing thread)."""
    candidates = [Path(path)]
    if runs_dir is not None:
        candidates.insert(0, Path(runs_dir) / Path(path).name)
    deadline = time.monotonic() + timeout_s
    while True:
        for p in candidates:
            try:
                with open(p, "rb") as f:
                    f.seek(-len(_MCAP_MAGIC), 2)
                    if f.read() == _MCAP_MAGIC:
                        return p
            except OSError:
                continue
        if time.monotonic() > deadline:
            where = " or ".join(str(p) for p in candidates)
            raise RecordingError(f"run file {where} not found or not finished within {timeout_s:g} s; calibrate "
                                 "reads the daemon's runs: run it on the daemon's machine, or give --runs DIR")
        time.sleep(0.02)


# ------------------------------------------------------------------------------ experiments


def _identification_run(rig: _Rig, plan: CalibrationPlan, st: dict[str, Any]) -> dict[str, Any]:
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
    demag_cmd = {"type": "trajectory", "points_um": demag, "dt_s": plan.demag_dt_s}
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    sine = rig.motion({"type": "sine", "amplitude_um": um(plan.amplitude_v), "frequency_hz": plan.frequency_hz,
                       "offset_um": 0.0, "cycles": plan.cycles}, plan.rest_s, "identification sine")
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    step = rig.motion({"type": "step", "target_um": um(plan.step_v)}, plan.step_hold_s, "identification step")
    rig.motion({"type": "step", "target_um": 0.0}, plan.step_hold_s, "step back to 0 V")
    sweep, sweep_run = [], None
    if plan.sweep_points:
        # a run of its own: the analysis makes one harmonic response of it, without the 40 V sine
        sweep_run = rig.send({"type": "run_start", "label": "calibrate-sweep"})["run"]
        for f in np.geomspace(plan.sweep_min_hz, plan.sweep_max_hz, plan.sweep_points):
            cycles = float(max(6.0, math.ceil(0.06 * f)))
            sweep.append(rig.motion({"type": "sine", "amplitude_um": um(plan.sweep_v), "frequency_hz": float(f),
                                     "offset_um": 0.0, "cycles": cycles}, 0.0, f"sweep sine {f:.1f} Hz"))
    rig.send({"type": "disarm"})
    return {"run": arm["run"], "sine": int(sine["sample"]), "step": int(step["sample"]), "gain_um_per_v": gain,
            "sweep": [int(r["sample"]) for r in sweep], "sweep_run": sweep_run}


def _record_settings(rig: _Rig, shaper: str, hysteresis: bool) -> None:
    """Repeat the settings once armed (no change at rest), so the run's own commands say them.

    Settings sent while disarmed are not in the run file, and the analysis would take the
    config's (shaper zvd, compensation on) for the segments.
    """
    rig.send({"type": "shaper", "name": shaper})
    rig.send({"type": "hysteresis_compensation", "enabled": hysteresis})


def _verification_run(rig: _Rig, plan: CalibrationPlan, model) -> dict[str, Any]:
    lo, hi = (float(x) for x in model.output_range_um)
    for name in ("verify_step_um", "verify_sine_um"):
        v = getattr(plan, name)
        if not (lo <= -v and v <= hi):
            raise CommandError(f"{name} = {v:g} um leaves the identified output range [{lo:.3f}, {hi:.3f}] um")
    rig.send({"type": "shaper", "name": "none"})
    rig.send({"type": "hysteresis_compensation", "enabled": True})
    arm = rig.send({"type": "arm", "label": "calibrate-verify"})
    rig.log(f"verification run {arm['run']}")
    _record_settings(rig, "none", True)
    # the full identified range: through the inverse, the identification's full voltage swing
    demag = demag_path(0.999 * min(hi, -lo), plan.demag_frequency_hz, plan.demag_cycles, plan.demag_dt_s)
    demag_cmd = {"type": "trajectory", "points_um": demag.tolist(), "dt_s": plan.demag_dt_s}
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    rig.send({"type": "shaper", "name": plan.verify_shaper})
    step = rig.motion({"type": "step", "target_um": plan.verify_step_um}, plan.step_hold_s, "verification step")
    rig.motion({"type": "step", "target_um": 0.0}, plan.step_hold_s, "step back to 0 um")
    rig.send({"type": "shaper", "name": "none"})
    rig.motion(demag_cmd, plan.rest_s, "demagnetisation")
    sine = rig.motion({"type": "sine", "amplitude_um": plan.verify_sine_um, "frequency_hz": plan.verify_sine_hz,
                       "offset_um": 0.0, "cycles": plan.verify_cycles}, plan.rest_s, "verification sine")
    rig.send({"type": "disarm"})
    return {"run": arm["run"], "step": int(step["sample"]), "sine": int(sine["sample"])}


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
    data = segment_samples(path, seg_step)
    y_step = np.asarray(data["deflection_um"][:m], dtype=np.float64)
    if y_step.shape[0] != m:
        raise RecordingError(f"{path}: the identification step has {y_step.shape[0]} of its {m} samples")
    t_step = np.arange(m) / fs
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
                     "step": [seg_step.start_sample, seg_step.start_sample + m]},
        "previous_model": (st.get("model") or {}).get("path"),
    }
    model = identify_model(u_sine, y_sine, t_step, y_step, n_operators=plan.n_operators, provenance=provenance)
    last = slice(n // 2, None)
    extra = {"amplitude_um_at_40v": float(np.ptp(y_sine[last]) / 2), "sine_start_um": float(y_sine[0])}
    return model, extra


# ------------------------------------------------------------------------------ figures


def _row(rows: list[dict], start: int) -> dict[str, Any]:
    for r in rows:
        if r["start_sample"] == start:
            return r
    raise RecordingError(f"the analysis has no segment starting at sample {start}")


_STEP_KEYS = ("start_sample", "shaper", "hysteresis_compensation", "target_um", "start_um", "final_um",
              "overshoot_percent", "settling_time_ms", "rise_time_ms", "steady_state_error_um",
              "residual_vibration_um")
_SINE_KEYS = ("start_sample", "shaper", "hysteresis_compensation", "frequency_hz", "amplitude_um",
              "hysteresis_percent", "hysteresis_reference_percent", "tracking_rms_um", "tracking_peak_um",
              "tracking_rms_percent")


def _pick(row: dict[str, Any], keys) -> dict[str, Any]:
    return {k: row.get(k) for k in keys}


def _judge(after: dict[str, Any], thresholds: Thresholds) -> list[str]:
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
    return reasons


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


# ------------------------------------------------------------------------------ calibrate


def calibrate(client, plan: CalibrationPlan | None = None, thresholds: Thresholds | None = None, *,
              out: str | Path | None = None, runs_dir: str | Path | None = None, keep_traces: bool = False,
              timeout_s: float = 5.0, log: Callable[[str], None] | None = None) -> Calibration:
    """Identify, verify and (if it passes) write and load a model, through a daemon.

    Parameters
    ----------
    client : piezo_hil.client.Client
        Connected to the daemon (which must be disarmed).
    plan : CalibrationPlan, optional
        The experiments (default: the paper's).
    thresholds : Thresholds, optional
        Verification bounds (default: 2 %, 1 %, 5 ms).
    out : path, optional
        Model file to write on success, inside the daemon's model folder (``commands.model_dir``,
        published in its status; default :func:`default_model_path` there).
    runs_dir : path, optional
        Where the daemon's run files are, seen from here (default: the paths it reports).
    keep_traces : bool
        Keep the samples the report's figures need (in ``analyses``).
    timeout_s : float
        Per-command reply timeout (s).
    log : callable, optional
        Progress lines (default: none).

    Returns
    -------
    Calibration
        ``passed`` and the figures; on a failed verification nothing is written and the
        previous model is back in the daemon.

    Raises
    ------
    DaemonUnreachable
        No daemon answered.
    CommandError
        The daemon is armed or faulted, refused a command, or faulted during an experiment.
    RecordingError, ModelError
        A run file could not be read, or the recording identifies no model.
    """
    from piezo_hil.analysis.session import AnalysisOptions, analyze_run
    from piezo_hil.edges.modelfile import load_model
    from piezo_hil.edges.modelfile import save_model
    from piezo_hil.numerics.shaping import shaper as make_shaper

    plan = plan or CalibrationPlan()
    thresholds = thresholds or Thresholds()
    log = log or (lambda line: None)
    rig = _Rig(client, timeout_s, log)
    st = rig.status()
    if st["state"] == "fault":
        raise CommandError(f"the daemon is in fault ({(st.get('fault') or {}).get('cause', '')}): see what happened, "
                           "then clear it (piezo-hil send disarm) and calibrate again")
    if st["state"] != "disarmed" or st.get("ramping"):
        raise CommandError(f"the daemon is {st['state']}{' (ramping)' if st.get('ramping') else ''}: calibrate needs "
                           "the rig to itself; disarm it first (piezo-hil send disarm)")
    # the daemon reloads models only from its model folder (commands.model_dir), seen from here
    model_dir = (st.get("limits") or {}).get("model_dir")
    if out is not None and model_dir is not None and not Path(out).resolve().is_relative_to(Path(model_dir)):
        raise CommandError(f"--out {out} is outside the daemon's model folder {model_dir} (commands.model_dir): "
                           "the daemon could not load the model; write it there, or set commands.model_dir")
    rig.log(f"daemon {st['rig']}: driver {(st.get('driver') or {}).get('name')}, {rig.fs:g} Hz, pacing "
            f"{(st.get('loop') or {}).get('pacing')}, model {st['model'].get('path')}")
    saved = {"shaper": dict(st["shaper"]), "hysteresis_compensation": bool(st["hysteresis_compensation"]),
             "model_path": st["model"].get("path"), "model_dynamics": (st["model"]["omega_n_rad_s"],
                                                                        st["model"]["zeta"])}
    result = Calibration()
    opt = AnalysisOptions(keep_traces=4 if keep_traces else 0)
    # the candidate goes where the daemon may read it (a temporary folder, removed at the end)
    try:
        workdir = Path(tempfile.mkdtemp(prefix=".piezo-hil-calibrate-", dir=model_dir))
    except OSError:  # not writable from here: the daemon will say it cannot read the candidate
        workdir = Path(tempfile.mkdtemp(prefix="piezo-hil-calibrate-"))
    loaded = None  # path of the model we loaded into the daemon, when it is not the saved one
    final_path: Path | None = None
    try:
        ident = _identification_run(rig, plan, st)
        rig.wait_rest("after the identification run")
        ident_path = _local_run(ident["run"], None if runs_dir is None else Path(runs_dir))
        model, extra = _identify(ident_path, ident, plan, st)
        result.model = model
        a_ident = analyze_run(ident_path, opt)
        result.analyses["identify"] = a_ident
        before_sine = _pick(_row(a_ident.sines, ident["sine"]), _SINE_KEYS)
        before_step = _pick(_row(a_ident.steps, ident["step"]), _STEP_KEYS)
        before_step["step_v"] = plan.step_v
        model.pi.inverse()  # ModelError: no inverse (identify_pi guarantees one)
        design = make_shaper(plan.verify_shaper, model.dynamics.omega_n, model.dynamics.zeta)
        fig = result.figures
        fig["identification"] = {
            "omega_n_rad_s": float(model.dynamics.omega_n), "zeta": float(model.dynamics.zeta),
            "n_operators": int(model.pi.n_operators), "pi_fit_rms_um": model.provenance["pi_fit_rms_um"],
            "pi_fit_max_um": model.provenance["pi_fit_max_um"], "gain_um_per_v": float(model.gain_um_per_v),
            "output_range_um": list(model.output_range_um), "input_range_v": list(model.input_range_v),
            **extra,
            "shaper": {"name": design.name, "amplitudes": list(design.amplitudes), "times_s": list(design.times)},
        }
        if ident["sweep_run"] is not None:
            sweep_path = _local_run(ident["sweep_run"], None if runs_dir is None else Path(runs_dir))
            a_sweep = analyze_run(sweep_path, opt)
            result.analyses["sweep"] = a_sweep
            w, z = model.dynamics.omega_n, model.dynamics.zeta
            fig["identification"]["sweep"] = {"run": str(sweep_path), "points": 0, "peak_hz": None, "peak_db": None,
                                              "resonance_hz_from_step": w * math.sqrt(max(0.0, 1 - 2 * z * z))
                                              / (2 * math.pi)}
            if a_sweep.harmonic:
                h = a_sweep.harmonic[0]
                fig["identification"]["sweep"].update(peak_hz=h["peak"]["frequency_hz"],
                                                      peak_db=h["peak"]["magnitude_db"],
                                                      points=len(h["frequency_hz"]))
        candidate = save_model(model, workdir / "candidate.json")
        rig.send({"type": "reload_model", "path": str(candidate)})
        loaded = candidate
        ver = _verification_run(rig, plan, model)
        rig.wait_rest("after the verification run")
        ver_path = _local_run(ver["run"], None if runs_dir is None else Path(runs_dir))
        a_ver = analyze_run(ver_path, opt)
        result.analyses["verify"] = a_ver
        after_step = _pick(_row(a_ver.steps, ver["step"]), _STEP_KEYS)
        after_sine = _pick(_row(a_ver.sines, ver["sine"]), _SINE_KEYS)
        after = {**after_step, "hysteresis_percent": after_sine["hysteresis_reference_percent"]}
        fig["hysteresis"] = {"before_percent": before_sine["hysteresis_percent"],
                             "after_percent": after_sine["hysteresis_reference_percent"]}
        fig["steps"] = [{"role": "before", "impulses": 1, **before_step},
                        {"role": "after", "impulses": len(design.amplitudes), **after_step}]
        fig["sines"] = [{"role": "before", **before_sine}, {"role": "after", **after_sine}]
        fig["runs"] = {"identification": str(ident_path), "verification": str(ver_path)}
        if "sweep" in fig["identification"]:
            fig["runs"]["sweep"] = fig["identification"]["sweep"]["run"]
        result.reasons = _judge(after, thresholds)
        result.passed = not result.reasons
        if result.passed:
            verification = {"run": ver_path.name, "thresholds": dataclasses.asdict(thresholds),
                            "hysteresis_percent": after_sine["hysteresis_reference_percent"],
                            "step": {k: after_step[k] for k in ("shaper", "target_um", "overshoot_percent",
                                                                "settling_time_ms")}}
            final = dataclasses.replace(model, provenance={**model.provenance, "verification": verification})
            target = Path(out) if out is not None else default_model_path(str(st["rig"]), folder=model_dir)
            try:
                written = save_model(final, target)
            except OSError as err:
                raise ConfigError(f"the model passed verification but cannot be written to {target} "
                                  f"({err.strerror or err}); the previous model is restored") from None
            load_model(written)  # what was written reads back
            final_path, result.model = written, final
    finally:
        fig = result.figures
        fig["thresholds"] = dataclasses.asdict(thresholds)
        fig["passed"], fig["reasons"] = result.passed, list(result.reasons)
        fig["model"] = str(final_path) if final_path is not None else None
        fig["daemon_model"] = _restore(rig, saved, loaded, final_path, log)
        shutil.rmtree(workdir, ignore_errors=True)
    return result


def _restore(rig: _Rig, saved: dict[str, Any], loaded: Path | None, final_path: Path | None,
             log: Callable[[str], None]) -> str | None:
    """Disarm, load the written model (or the previous one back), restore shaper and compensation.

    Best effort (this runs on every exit path): returns the model path the daemon ends up with.
    """
    now = saved["model_path"]
    try:
        st = rig.status()
        if st["state"] == "armed":
            rig.send({"type": "disarm"})
        rig.wait_rest("restoring the daemon")
        if final_path is not None:
            rig.send({"type": "reload_model", "path": str(Path(final_path).resolve())})
            now = str(Path(final_path).resolve())
        elif loaded is not None:
            if saved["model_path"] is None:
                log("warning: the previous model has no path; the daemon keeps the rejected candidate until restart")
            else:
                rig.send({"type": "reload_model", "path": saved["model_path"]})
        sh = saved["shaper"]
        cmd: dict[str, Any] = {"type": "shaper", "name": sh["name"]}
        w, z = sh.get("omega_n_rad_s"), sh.get("zeta")
        w0, z0 = saved["model_dynamics"] if final_path is None else (None, None)
        if final_path is None and w is not None and z is not None and not (
                math.isclose(w, w0, rel_tol=1e-9) and math.isclose(z, z0, rel_tol=1e-9, abs_tol=1e-12)):
            cmd.update(omega_n_rad_s=w, zeta=z)  # the shaper had its own design mode: keep it
        rig.send(cmd)
        rig.send({"type": "hysteresis_compensation", "enabled": saved["hysteresis_compensation"]})
    except PiezoHilError as err:
        log(f"warning: restoring the daemon's settings failed: {err}")
    return now


# ------------------------------------------------------------------------------ report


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
                  f"| step final value (um) | {_fmt(b['final_um'], '.3f')} | {_fmt(a['final_um'], '.3f')} | | |"]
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
