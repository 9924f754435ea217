"""``piezo-hil learn``: learn the feed-forward of a repeated motion on the rig, and store it with the model.

Through a running daemon (like ``calibrate``: Zenoh commands, the finished run files read back):

1. The daemon's status gives the model file (read here: its sha256 and its contents, which must
   be the loaded model), the loop rate, the shaper (rebuilt here: its taps) and the chain.
2. The target is the path at the loop rate with the preview's lead-in and settling holds
   (:func:`~piezo_hil.stages.reference.trajectory_program`): a ``--points`` file, or a sine
   (faded in and out over 4 periods of the model's mode, as the daemon's previewed sine is).
   Trial 0 plays the preview-inverted path, what ``"preview": true`` would play.
3. Each trial is a run of its own (``run_start`` label ``learn-NAME-k``): a step to the input's
   first value and a rest, the input as a ``trajectory`` at ``dt = 1 / fs`` with
   ``"preview": false``, then ``run_stop``. Trial 0 is played once before (in the run
   ``learn-NAME``), so that every trial starts from the state the motion leaves the actuator in. The deflection is read from the run file from the
   trajectory's start sample (its reply's ``sample``) on; its error against the target
   updates the input (:func:`~piezo_hil.numerics.learning.ilc_update`).
4. It stops after ``iterations`` updates, or early when a trial is more than :data:`DIVERGED` times
   worse than the best (learning diverges; a trial a little worse, at the noise, goes on); the best
   input is written next to the model file (:mod:`piezo_hil.edges.learnedfile`), atomically.

An input that would leave the model's output range, or whose voltage (the model's compensator
run on it) would leave the limiter's range or slew, is never sent: learning stops with a
:class:`CommandError` saying where. So does a trial the limiter or the sensor flagged, a fault
or a disarm. The daemon is disarmed at the end.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from piezo_hil.apps.rig import Rig, local_run
from piezo_hil.errors import CommandError, ConfigError, PiezoHilError
from piezo_hil.flags import FLAG_NAMES, FLAG_REFERENCE_LIMITED, FLAG_SENSOR_INVALID, FLAG_SLEW_LIMITED
from piezo_hil.flags import FLAG_VOLTAGE_CLAMPED

__all__ = ["LearnPlan", "Learned", "learn", "points_spec", "sine_spec"]

_LIMITED = FLAG_VOLTAGE_CLAMPED | FLAG_SLEW_LIMITED | FLAG_REFERENCE_LIMITED
DIVERGED = 1.25
"""A trial this many times the best trial's rms error stops the learning (diverging); below, it goes on."""
_APPROACH_S = 0.02  # the voltage check approaches the input's first value from rest over this


@dataclass(frozen=True)
class LearnPlan:
    """How to learn: ``iterations`` updates (1..20) with ``gain`` in (0, 1]; ``rest_s`` held at the
    input's first value before each trial, ``settle_s`` recorded after its end."""

    iterations: int = 6
    gain: float = 0.7
    rest_s: float = 0.02
    settle_s: float = 0.01

    def __post_init__(self) -> None:
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or not 1 <= self.iterations <= 20:
            raise ConfigError(f"iterations = {self.iterations!r} is outside [1, 20]")
        if not (math.isfinite(self.gain) and 0.0 < self.gain <= 1.0):
            raise ConfigError(f"gain = {self.gain!r} is outside (0, 1]")
        for name in ("rest_s", "settle_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ConfigError(f"{name} = {v!r} s is outside [0, 10] s")


@dataclass
class Learned:
    """What ``learn`` did: the figures (JSON-ready), the written file, the best input and its target."""

    figures: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    input_um: np.ndarray | None = None
    target_um: np.ndarray | None = None


def points_spec(file: str | Path) -> dict[str, Any]:
    """A path from a JSON file ``{"points_um": [...], "dt_s": ... | "sample_rate_hz": ...}`` (checked
    against the rig by :func:`learn`, as the trajectory command is)."""
    from piezo_hil.edges import strictjson

    try:
        data = strictjson.loads(Path(file).read_text())
    except OSError as err:
        raise ConfigError(f"--points {file}: cannot read ({err.strerror or err})") from None
    except (ValueError, RecursionError) as err:
        raise ConfigError(f"--points {file}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--points {file}: must be a JSON object with points_um and dt_s or sample_rate_hz, "
                          f"got {type(data).__name__}")
    extra = sorted(set(data) - {"points_um", "dt_s", "sample_rate_hz"})
    if extra:
        raise ConfigError(f"--points {file}: unknown field {extra[0]!r}; the fields are points_um, dt_s, sample_rate_hz")
    return {"kind": "points", "file": str(file), **data}


def sine_spec(amplitude_um: float, frequency_hz: float, offset_um: float = 0.0, cycles: float | None = None) -> dict:
    """A sine path (checked by :func:`learn` as the sine command is), faded in and out over
    ``max(4 periods of the mode, 2 / (pass_hz - f))`` (its spectrum stays inside the learning band);
    ``cycles`` default ``max(4, ceil(f / 10), ceil(4 fade f))``."""
    return {"kind": "sine", "amplitude_um": amplitude_um, "frequency_hz": frequency_hz, "offset_um": offset_um,
            "cycles": cycles}


def learn(client, name: str, spec: dict[str, Any], plan: LearnPlan | None = None, *,
          runs_dir: str | Path | None = None, timeout_s: float = 5.0,
          log: Callable[[str], None] | None = None) -> Learned:
    """Learn the input that makes the rig follow ``spec``, through a disarmed daemon, and store it.

    Parameters
    ----------
    client : piezo_hil.client.Client
        Connected to the daemon (disarmed, not in fault).
    name : str
        The learned input's name (a plain file name, :func:`~piezo_hil.edges.learnedfile.check_name`).
    spec : dict
        :func:`points_spec` or :func:`sine_spec`.
    plan : LearnPlan, optional
    runs_dir : path, optional
        The daemon's runs folder seen from here (default: the paths it reports).
    timeout_s : float
        Per-command reply timeout (s).
    log : callable, optional
        Progress lines.

    Returns
    -------
    Learned
        ``figures``: ``iterations`` (``iteration``, ``rms_error_percent``, ``max_error_percent`` of the
        target's range, ``run``), ``best_iteration``, ``file``, ``model_sha256``, ...

    Raises
    ------
    CommandError
        The daemon is armed or faulted, refused a command, faulted or disarmed during a trial, its
        sensor gave no deflection, the limiter acted, or an input would leave the bounds.
    ConfigError, RecordingError, ModelError
        A bad path, a model file or run file that cannot be read, a learned file that cannot be written.
    """
    from piezo_hil.edges import learnedfile as lf
    from piezo_hil.numerics.learning import error_percent, ilc_update

    plan = plan or LearnPlan()
    log = log or (lambda line: None)
    lf.check_name(name)
    if len(f"learn-{name}-{plan.iterations}") > 64:
        raise CommandError(f"name = {name!r}: at most {64 - len(f'learn--{plan.iterations}')} characters (the "
                           "runs are labelled learn-NAME-k, 64 characters at most)")
    rig = Rig(client, timeout_s, log)
    st = rig.free_status("learn")
    here = _RigModel(st)
    out = lf.learned_path(here.model_path, name)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create {out.parent} for the learned input ({err.strerror or err})") from None
    target, u, path_desc = here.program(spec)
    span = float(np.ptp(target))
    log(f"daemon {st['rig']}: model {Path(here.model_path).name} ({here.sha[:8]}), {here.fs:g} Hz, shaper "
        f"{st['shaper']['name']}, chain {st['chain']['name']}; {u.size} samples a trial "
        f"({path_desc['lead_samples']} of lead-in and of settling), learning below {here.band[0]:.0f} Hz")
    rows: list[dict[str, Any]] = []
    best: tuple[float, int, np.ndarray] | None = None
    stopped = None
    armed = False
    try:
        for k in range(plan.iterations + 1):
            here.check_input(u, f"iteration {k}")
            if not armed:
                try:
                    rig.send({"type": "arm", "label": f"learn-{name}"})
                except CommandError as err:
                    if "sensor" not in str(err):
                        raise
                    raise CommandError(f"{err}: learning needs the rig's sensor") from None
                armed = True
                # trial 0 starts from where the motion leaves the actuator, as every later trial does (after
                # arming its hysteresis and creep hold another state: a static offset learning would chase)
                _play(rig, u, here.fs, plan, f"learn-{name}: the warm-up")
            y, run = _trial(rig, f"learn-{name}-{k}", u, here.fs, plan, runs_dir)
            e = target - y
            rms, peak = error_percent(e, span)
            rows.append({"iteration": k, "rms_error_percent": rms, "max_error_percent": peak, "run": run.name})
            log(f"trial {k}: rms error {rms:.4f} %, max {peak:.4f} % of the target's range ({run.name})")
            if best is not None and rms > DIVERGED * best[0]:
                stopped = f"trial {k} ({rms:.4f} %) is more than {DIVERGED:g} x trial {best[1]} ({best[0]:.4f} %)"
                log(f"stopped: {stopped}; keeping trial {best[1]}")
                break
            if best is None or rms < best[0]:
                best = (rms, k, u)
            if k < plan.iterations:
                u = np.round(ilc_update(u, e, here.chain, here.band, plan.gain), 9)
    finally:
        if armed:
            _disarm(rig, log)
    assert best is not None
    now = rig.status()
    for key in ("model", "sample_rate_hz", "shaper", "chain", "hysteresis_compensation"):
        if now[key] != st[key]:
            raise CommandError(f"the daemon's {key} changed while learning ({st[key]} -> {now[key]}): nothing written")
    meta = {"format": lf.FORMAT, "version": lf.VERSION, "name": name, "model_sha256": here.sha,
            "model_file": Path(here.model_path).name, "sample_rate_hz": here.fs, "shaper": st["shaper"],
            "chain": st["chain"], "hysteresis_compensation": bool(st["hysteresis_compensation"]), "gain": plan.gain,
            "path": {k: v for k, v in path_desc.items() if k != "lead_samples"},
            "lead_samples": int(path_desc["lead_samples"]), "iterations": rows, "best_iteration": best[1],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    written = lf.save_learned(out, best[2], target, meta)
    lf.load_learned(written, max(u.size, 2))  # what was written reads back
    log(f"learned input written to {written}")
    fig = {"name": name, "file": str(written), "model": here.model_path, "model_sha256": here.sha,
           "sample_rate_hz": here.fs, "shaper": st["shaper"]["name"], "chain": st["chain"]["name"],
           "samples": int(u.size), "lead_samples": int(path_desc["lead_samples"]), "band_hz": list(here.band),
           "path": meta["path"], "gain": plan.gain, "iterations": rows, "best_iteration": best[1],
           "best_rms_error_percent": best[0], "first_rms_error_percent": rows[0]["rms_error_percent"],
           "stopped": stopped}
    return Learned(fig, written, best[2], target)


class _RigModel:
    """The daemon's model, shaper and chain as seen from here, and the checks of an input against them."""

    def __init__(self, st: dict[str, Any]) -> None:
        from piezo_hil.edges import learnedfile as lf
        from piezo_hil.edges import strictjson
        from piezo_hil.edges.modelfile import model_from_dict
        from piezo_hil.loop.stats import model_info
        from piezo_hil.numerics.preview import LinearChain, preview_band

        self.model_path = (st.get("model") or {}).get("path")
        if self.model_path is None:
            raise CommandError("the daemon's model has no file: a learned input is stored next to it; load one "
                               "(reload_model)")
        try:
            raw = Path(self.model_path).read_bytes()
        except OSError as err:
            raise CommandError(f"cannot read the daemon's model file {self.model_path} here ({err.strerror or err}): "
                               "learn reads it, run it on the daemon's machine") from None
        self.model = model_from_dict(strictjson.loads(raw), source=f"model file {self.model_path}")
        if _json(model_info(self.model, self.model_path)) != st["model"]:
            raise CommandError(f"the model file {self.model_path} no longer holds the model the daemon loaded: "
                               "reload_model it first")
        self.sha = lf.model_sha256(raw)
        self.fs = float(st["sample_rate_hz"])
        self.stage = _daemon_shaper(st, self.model, self.fs)
        dyn = self.model.dynamics
        self.chain = LinearChain(dyn.omega_n, dyn.zeta, self.model.amplifier_lag_s or 0.0, self.fs,
                                 self.stage.delays, self.stage.weights)
        self.band = preview_band(self.chain)
        self.key = (st["chain"]["name"], bool(st["hysteresis_compensation"]))
        lim = st["limits"]
        self.v_range = (float(lim["v_min"]), float(lim["v_max"]))
        self.max_step_v = float(lim["slew_v_per_s"]) / self.fs
        self.range_um = tuple(float(x) for x in lim["reference_range_um"])
        if list(self._compensator().stages) != list(st["chain"]["stages"]):
            raise CommandError(f"the daemon's chain {st['chain']} is not the one its model gives here")

    def _compensator(self):
        from piezo_hil.loop.models import build_chains

        return build_chains(self.model, self.fs).compensators[self.key]

    def program(self, spec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The target (holds included) and trial 0's input (the preview's), validated like the commands."""
        from piezo_hil.edges.commands import CommandLimits, parse_command
        from piezo_hil.numerics.preview import smoothstep
        from piezo_hil.stages.reference import PREVIEW_RAMP_PERIODS, trajectory_program

        dyn = self.model.dynamics
        limits = CommandLimits.for_model(self.range_um, dyn.omega_n, dyn.zeta, self.fs)
        desc = {k: v for k, v in spec.items() if k not in ("points_um",)}
        if spec.get("kind") == "sine":
            for key in ("frequency_hz", "amplitude_um", "offset_um"):
                if not _number(spec.get(key)):
                    raise CommandError(f"--sine-hz: {key} = {spec.get(key)!r} must be a finite number")
            f, pass_hz = float(spec["frequency_hz"]), self.band[0]
            if not f < pass_hz:
                raise CommandError(f"--sine-hz {spec.get('frequency_hz')} Hz: at or above the learning band's pass edge "
                                   f"{pass_hz:.4g} Hz (three quarters of the preview band, below half the model's "
                                   f"mode {self.chain.mode_hz:.4g} Hz): it cannot be learned")
            # the fades are slow enough that the faded sine stays inside the band (followable and learnable)
            fade_s = max(PREVIEW_RAMP_PERIODS / self.chain.mode_hz, 2.0 / (pass_hz - f))
            if spec.get("cycles") is None:
                spec = {**spec, "cycles": float(max(4, math.ceil(f / 10.0), math.ceil(4.0 * fade_s * f)))}
                desc["cycles"] = spec["cycles"]
            cmd = {"type": "sine", "preview": False, **{k: v for k, v in spec.items() if k != "kind"}}
            try:
                s = parse_command(json.dumps(cmd), limits)
            except CommandError as err:
                raise CommandError(f"--sine-hz: {str(err).removeprefix('sine: ')}") from None
            n = int(round(s.cycles * self.fs / s.frequency_hz))
            ramp = max(1, min(int(round(fade_s * self.fs)), n // 4))
            j = np.arange(n + 1)
            env = smoothstep(j / ramp) * smoothstep((n - j) / ramp)
            points = s.offset_um + s.amplitude_um * env * np.sin(2.0 * np.pi * s.frequency_hz * j / self.fs)
            dt = 1.0 / self.fs
            desc["fade_samples"] = ramp
        else:
            cmd = {"type": "trajectory", "preview": True, **{k: v for k, v in spec.items() if k not in ("kind", "file")}}
            try:
                t = parse_command(json.dumps(cmd), limits)
            except CommandError as err:
                raise CommandError(f"--points {spec.get('file')}: {str(err).removeprefix('trajectory: ')}") from None
            points, dt = np.asarray(t.points_um, dtype=np.float64), t.dt
            desc.update(points=len(t.points_um), dt_s=dt)
        if not np.ptp(points) > 0:
            raise CommandError("the path does not move: nothing to learn")
        prog = trajectory_program(points, dt, self.fs, preview=self.chain, range_um=self.range_um)
        m = prog.n_samples
        desc["lead_samples"] = int(prog.description["preview"]["lead_samples"])
        return prog.table[:m].copy(), np.round(prog.table[m:], 9), desc

    def check_input(self, u: np.ndarray, what: str) -> None:
        """Refuse an input outside the output range, or whose predicted voltage leaves the limiter's bounds."""
        from piezo_hil.numerics.preview import smoothstep
        from piezo_hil.stages import ShaperStage

        lo, hi = self.range_um
        out = np.flatnonzero((u < lo) | (u > hi))
        if out.size:
            i = int(out[0])
            raise CommandError(f"{what}: the input reaches {u[i]:.6g} um at sample {i}, outside the model's "
                               f"identified output range [{lo:g}, {hi:g}] um; not sent (lower the amplitude)")
        n0 = int(round(_APPROACH_S * self.fs))
        x = np.concatenate([u[0] * smoothstep(np.arange(n0) / n0), u])  # from rest, as after arm
        stage = ShaperStage(self.stage.shaper, self.fs)
        shaped, volt = np.empty_like(x), np.empty_like(x)
        stage.process(x, shaped)
        self._compensator().process(shaped, volt)
        v = volt[n0:]
        vlo, vhi = self.v_range
        out = np.flatnonzero((v < vlo) | (v > vhi))
        if out.size:
            i = int(out[0])
            raise CommandError(f"{what}: the model's compensator asks {v[i]:.4g} V at sample {i}, outside the limits "
                               f"[{vlo:g}, {vhi:g}] V; not sent (the limiter would clip it)")
        step = np.abs(np.diff(volt[n0 - 1:]))
        out = np.flatnonzero(step > self.max_step_v)
        if out.size:
            i = int(out[0])
            raise CommandError(f"{what}: the model's compensator steps {step[i]:.4g} V at sample {i}, more than the "
                               f"slew limit's {self.max_step_v:.4g} V per sample; not sent")


def _daemon_shaper(st: dict[str, Any], model, fs: float):
    """The daemon's shaper stage rebuilt here (its taps), checked against the status."""
    from piezo_hil.loop.stats import shaper_info
    from piezo_hil.numerics.shaping import SHAPERS
    from piezo_hil.numerics.shaping import shaper as make_shaper
    from piezo_hil.stages import ShaperStage

    s = st["shaper"]
    spec = SHAPERS.get(s["name"])
    options = {k: v for k, v in (s.get("design") or {}).items() if spec is not None and k in spec.options}
    if "zeta_band" in options:
        options["zeta_band"] = tuple(options["zeta_band"])
    try:
        stage = ShaperStage(make_shaper(s["name"], float(s["omega_n_rad_s"]), float(s["zeta"]), **options), fs)
    except PiezoHilError as err:
        raise CommandError(f"cannot rebuild the daemon's shaper {s['name']!r} here: {err}") from None
    if _json(shaper_info(stage.shaper, stage)) != s:
        raise CommandError(f"the daemon's shaper {s} is not the one rebuilt here: learn needs its taps")
    return stage


def _play(rig: Rig, u: np.ndarray, fs: float, plan: LearnPlan, what: str) -> dict[str, Any]:
    """A step to the input's first value, a rest, the input as a trajectory (preview off), the settling."""
    rig.motion({"type": "step", "target_um": float(u[0])}, plan.rest_s, f"{what}: the step to the input's start")
    return rig.motion({"type": "trajectory", "points_um": u.tolist(), "dt_s": 1.0 / fs, "preview": False},
                      plan.settle_s, what)


def _trial(rig: Rig, label: str, u: np.ndarray, fs: float, plan: LearnPlan,
           runs_dir: str | Path | None) -> tuple[np.ndarray, Path]:
    """One trial in a run of its own: the deflection from the trajectory's first sample, and the run file."""
    from piezo_hil.edges.runfile import RunFile

    rig.send({"type": "run_start", "label": label})
    reply = _play(rig, u, fs, plan, label)
    closed = rig.send({"type": "run_stop"})["closed"]
    path = local_run(closed, None if runs_dir is None else Path(runs_dir))
    k0 = int(reply["sample"])
    data = RunFile(path).read_samples(k0, k0 + u.size)
    y = np.asarray(data["deflection_um"], dtype=np.float64)
    if data["first_sample"] != k0 or y.size != u.size:
        raise CommandError(f"{label}: {path.name} holds {y.size} of the trial's {u.size} samples from sample {k0}")
    flags = data["flags"]
    bad = np.flatnonzero((flags & FLAG_SENSOR_INVALID) | ~np.isfinite(y))
    if bad.size:
        raise CommandError(f"{label}: no valid deflection at sample {k0 + int(bad[0])} ({bad.size} samples): "
                           "learning needs the rig's sensor")
    hit = np.flatnonzero(flags & _LIMITED)
    if hit.size:
        names = [n for b, n in FLAG_NAMES.items() if b & _LIMITED & int(np.bitwise_or.reduce(flags[hit]))]
        raise CommandError(f"{label}: the limits acted ({', '.join(names)}) from sample {k0 + int(hit[0])}: the trial "
                           "is not the input asked for, nothing is learned from it")
    return y, path


def _disarm(rig: Rig, log: Callable[[str], None]) -> None:
    try:
        if rig.status()["state"] == "armed":
            rig.send({"type": "disarm"})
        rig.wait_rest("disarming after learning")
    except PiezoHilError as err:
        log(f"warning: disarming failed: {err}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _json(value: Any) -> Any:
    return json.loads(json.dumps(value))
