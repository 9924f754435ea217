"""The calibration: identify, verify, write and load the model (or restore the previous one)."""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

from piezo_hil.apps.calibrate.experiments import _identification_run, _identify, _verification_run
from piezo_hil.apps.calibrate.plan import Calibration, CalibrationPlan, Thresholds, default_model_path
from piezo_hil.apps.calibrate.plan import _SINE_KEYS, _STEP_KEYS, _judge, _pick, _row, hold_error
from piezo_hil.apps.rig import local_run, Rig
from piezo_hil.errors import CommandError, ConfigError, ModelError, PiezoHilError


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
        Verification bounds (default: 2 %, 1 %, 5 ms, 3 % static error).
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
    if plan.sweep_points and plan.sweep_v > max(plan.amplitude_v, plan.step_v):
        raise ModelError(f"sweep_v = {plan.sweep_v:g} V must not exceed the identification amplitude "
                         f"{max(plan.amplitude_v, plan.step_v):g} V")
    thresholds = thresholds or Thresholds()
    log = log or (lambda line: None)
    rig = Rig(client, timeout_s, log)
    st = rig.free_status("calibrate")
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
        # the identification runs uncompensated through a linear model of the loaded model's gain
        # over the plan's whole voltage range: what the loop commands is exactly ref / gain, and
        # the previous model's range (an asymmetric actuator's reaches less on one side, a model
        # identified over less is smaller) no longer bounds the amplitude
        boot = save_model(_identification_model(st, plan), workdir / "identification.json")
        rig.send({"type": "reload_model", "path": str(boot)})
        loaded = boot
        ident = _identification_run(rig, plan, rig.status())
        rig.wait_rest("after the identification run")
        ident_path = local_run(ident["run"], None if runs_dir is None else Path(runs_dir))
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
            "amplifier_lag_s": model.amplifier_lag_s,
            "amplifier_lag_std_s": model.provenance["lag_refit"]["std"]["amplifier_lag_s"],
            "hysteresis_model": model.provenance.get("hysteresis_model"),
            "asymmetric": None if model.asymmetric is None else {"poly": list(model.asymmetric.poly),
                                                                 "q_range": list(model.asymmetric.q_range)},
            "creep": model.provenance.get("creep"),
        }
        if ident["sweep_run"] is not None:
            sweep_path = local_run(ident["sweep_run"], None if runs_dir is None else Path(runs_dir))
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
        ver_path = local_run(ver["run"], None if runs_dir is None else Path(runs_dir))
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
        holds = [hold_error(after_step, f"{after_step['shaper']} step")]
        stairs = [hold_error(_row(a_ver.steps, k), f"staircase step {i + 1}") for i, k in enumerate(ver["staircase"])]
        fig["staircase"] = stairs
        result.reasons = _judge(after, holds + stairs, thresholds)
        result.passed = not result.reasons
        if result.passed:
            verification = {"run": ver_path.name, "thresholds": dataclasses.asdict(thresholds),
                            "hysteresis_percent": after_sine["hysteresis_reference_percent"],
                            "step": {k: after_step[k] for k in ("shaper", "target_um", "overshoot_percent",
                                                                "settling_time_ms", "final_error_percent")},
                            "staircase": [{k: h[k] for k in ("target_um", "error_um", "error_percent")}
                                          for h in stairs],
                            "sine_tracking_peak_percent": after_sine["tracking_peak_percent"]}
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


def _identification_model(st: dict[str, Any], plan: CalibrationPlan):
    """A linear model (one operator, the loaded model's gain and dynamics) over 1.02 x the plan's voltages."""
    from piezo_hil.edges.modelfile import CompensationModel
    from piezo_hil.numerics.dynamics import SecondOrder
    from piezo_hil.numerics.hysteresis import PIModel

    gain = float(st["model"]["gain_um_per_v"])
    v = 1.02 * max(plan.amplitude_v, plan.step_v)
    return CompensationModel(pi=PIModel([0.0], [gain]),
                             dynamics=SecondOrder(float(st["model"]["omega_n_rad_s"]), float(st["model"]["zeta"])),
                             input_range_v=(-v, v), output_range_um=(-v * gain, v * gain), gain_um_per_v=gain,
                             provenance={"tool": "piezo_hil.calibrate", "purpose": "the identification run: U = "
                                         "reference / gain_um_per_v", "previous_model": st["model"].get("path")})


def _restore(rig: Rig, saved: dict[str, Any], loaded: Path | None, final_path: Path | None,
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
