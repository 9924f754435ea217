"""Tests of ``piezo-hil learn`` and the ``replay`` command against a real daemon (``serve --no-pace``) on the sim.

The module's daemon runs the shipped config with a copy of the shipped model in a temporary
folder (the learned inputs go next to it), and a truth the model was not identified on: the
mode 3 % stiffer, 1.1 times its damping, the amplifier's lag 5 % slower. Its limits are +-35 V
(so a path can ask more than the amplifier may give) and its longest trajectory 100,000 samples.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.apps.rig import Rig, local_run
from piezo_hil.cli import main
from piezo_hil.edges.learnedfile import learned_path, load_learned
from piezo_hil.edges.runfile import RunFile
from piezo_hil.paths import config_path
from piezo_hil.service.client import Client
from piezo_hil.testing import DaemonProcess, free_port

#: the shipped truth is 3092.0 rad/s, zeta 0.029, lag 0.3954801 ms (configs/sim_cantilever.toml)
CHANGED_TRUTH = """
[driver.options.dynamics]
omega_n_rad_s = 3184.76
zeta = 0.0319
[driver.options.amplifier]
time_constant_s = 4.152541e-4
"""
MAX_SAMPLES = 100_000


def daemon_config(tmp: Path, truth: str = CHANGED_TRUTH) -> Path:
    shutil.copy(config_path("model_sim.json"), tmp / "model.json")
    text = config_path("daemon_sim.toml").read_text()
    for old, new in (('model = "model_sim.json"', f"model = {json.dumps(str(tmp / 'model.json'))}"),
                     ("io_timeout_ms = 100.0", "io_timeout_ms = 2000.0"),  # a loaded machine stalls the unpaced sim
                     ("v_min = -45.0", "v_min = -35.0"), ("v_max = 45.0", "v_max = 35.0"),
                     ("max_trajectory_samples = 1200000", f"max_trajectory_samples = {MAX_SAMPLES}")):
        assert old in text, old
        text = text.replace(old, new)
    config = tmp / "daemon.toml"
    config.write_text(text + truth)
    return config


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("learn")
    port = free_port()
    d = DaemonProcess(daemon_config(tmp), "--no-pace", rig=f"learn{port}", runs=tmp / "runs",
                      listen=f"tcp/127.0.0.1:{port}")
    d.model = tmp / "model.json"
    try:
        d.wait_serving()
        yield d
    finally:
        assert d.stop() == 0, "".join(d.stderr)


@pytest.fixture(scope="module")
def learned(daemon):
    """``piezo-hil learn s50`` on the 50 Hz, 7.5 um sine: its JSON figures (learned once for the module)."""
    rc, fig, err = learn_cli(daemon, "s50", "--sine-hz", "50", "--amplitude-um", "7.5")
    assert rc == 0, err
    return fig


def learn_cli(d: DaemonProcess, *args: str) -> tuple[int, dict | None, str]:
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["learn", *args, "--rig", d.rig, "--connect", d.endpoint, "--json", "--timeout", "10"])
    return rc, (json.loads(out.getvalue()) if out.getvalue().strip() else None), err.getvalue()


def send(d: DaemonProcess, cmd: dict) -> dict:
    with Client(d.rig, d.endpoint) as c:
        return c.command(cmd, 10.0)


def replay_error_percent(d: DaemonProcess, name: str) -> float:
    """Replay ``name`` twice (as the trials ran: after the same motion), the second one's rms error
    against the stored target in % of its range, measured from the recorded run."""
    learned = load_learned(learned_path(d.model, name), MAX_SAMPLES)
    u, target = learned.input_um, learned.target_um
    with Client(d.rig, d.endpoint) as c:
        rig = Rig(c, 10.0, lambda line: None)
        rig.send({"type": "arm", "label": "replay"})
        try:
            for _ in range(2):
                rig.motion({"type": "step", "target_um": float(u[0])}, 0.02, "the step to the start")
                reply = rig.motion({"type": "replay", "name": name}, 0.01, "replay")
                assert reply["end_sample"] - reply["sample"] == u.size, reply
                assert reply["reference"]["preview"] == {"enabled": False}, reply
        finally:
            run = rig.send({"type": "disarm"})["run"]
            rig.wait_rest("disarm")
    k0 = int(reply["sample"])
    data = RunFile(local_run(run, None)).read_samples(k0, k0 + u.size)
    e = target - np.asarray(data["deflection_um"], dtype=np.float64)
    return 100.0 * float(np.sqrt(np.mean(e ** 2))) / float(np.ptp(target))


def test_learning_beats_the_preview_on_a_truth_off_the_model_and_replays_within_noise(daemon, learned):
    rows = learned["iterations"]
    first, best = rows[0]["rms_error_percent"], learned["best_rms_error_percent"]
    # measured: the preview's trial 0.151 %, learned 0.053 % (0.35 x; the rest: the sensor's 0.033 % noise and
    # the mode's ringing above the band, which learning leaves alone by design); doing nothing keeps 1.0 x
    assert first > 0.12, rows
    assert best < 0.6 * first, rows
    assert len(rows) >= 3 and learned["best_iteration"] >= 2, rows
    assert [r["run"].split("_")[-1] for r in rows] == [f"learn-s50-{k}.mcap" for k in range(len(rows))]
    # the file next to the model, bound to its bytes, read back by the edge module
    path = learned_path(daemon.model, "s50")
    assert learned["file"] == str(path) and path.parent.name == "model.learned"
    got = load_learned(path, MAX_SAMPLES)
    assert got.meta.model_sha256 == hashlib.sha256(daemon.model.read_bytes()).hexdigest() == learned["model_sha256"]
    assert got.meta.sample_rate_hz == 20000.0 and got.meta.shaper["name"] == "zvd" and got.meta.chain["name"] == "full"
    assert got.meta.best_iteration == learned["best_iteration"]
    assert [r.rms_error_percent for r in got.meta.iterations] == [r["rms_error_percent"] for r in rows]
    assert got.input_um.size == learned["samples"] == got.target_um.size
    lead = got.meta.lead_samples
    assert np.all(got.target_um[:lead] == got.target_um[0]) and np.ptp(got.target_um) == pytest.approx(15.0, abs=1e-3)
    # within the band the error is mostly gone: measured 0.022 um -> 0.0011-0.0022 um below the pass edge (185 Hz;
    # the spread from run to run is where the commands land in the sim's noise and history); doing nothing: 1.0 x
    below = [in_band_rms_um(daemon, rows[k]["run"], got.target_um, learned["band_hz"][0])
             for k in (0, learned["best_iteration"])]
    assert below[1] < 0.25 * below[0], below
    # open-loop, as in the gripper: the daemon plays it, and the recorded error is the last trial's, within noise
    replayed = replay_error_percent(daemon, "s50")
    assert abs(replayed - best) < 0.1 * best, (replayed, best)


def in_band_rms_um(d: DaemonProcess, run: str, target: np.ndarray, below_hz: float) -> float:
    """The rms (um) of a recorded trial's error against ``target``, its content below ``below_hz`` only."""
    rf = RunFile(d.runs / run)
    k0 = next(c["reply"]["sample"] for c in rf.commands() if c["command"]["type"] == "trajectory")
    e = target - np.asarray(rf.read_samples(k0, k0 + target.size)["deflection_um"], dtype=np.float64)
    spec = np.fft.rfft(e)
    spec[np.fft.rfftfreq(e.size, 1.0 / 20000.0) >= below_hz] = 0.0
    return float(np.sqrt(np.mean(np.fft.irfft(spec, e.size) ** 2)))


def tamper(daemon, name: str, **change) -> None:
    """Write learned input ``name``: the module's one with arrays or meta changed, without save_learned's checks."""
    src = load_learned(learned_path(daemon.model, "s50"), MAX_SAMPLES)
    arrays = {"input_um": src.input_um, "target_um": src.target_um}
    meta = src.meta.model_dump(mode="json")
    for key, value in change.items():
        if key in arrays:
            arrays[key] = value(arrays[key])
        else:
            meta[key] = value
    with open(learned_path(daemon.model, name), "wb") as f:
        np.savez(f, **arrays, meta=np.array(json.dumps(meta)))


def test_replay_refuses_bad_names_missing_and_tampered_files(daemon, learned):
    assert send(daemon, {"type": "arm"})["ok"]
    try:
        for bad in ("../x", "a/b", "..", "/etc/passwd"):
            reply = send(daemon, {"type": "replay", "name": bad})
            assert not reply["ok"] and "must be a plain file name" in reply["error"], reply
        reply = send(daemon, {"type": "replay", "name": "nope"})
        assert not reply["ok"] and "no learned input 'nope'" in reply["error"] and "piezo-hil learn" in reply["error"]
        tamper(daemon, "nan", input_um=lambda u: np.where(np.arange(u.size) == 1500, np.nan, u))
        tamper(daemon, "long", input_um=lambda u: np.zeros(MAX_SAMPLES + 1), target_um=lambda u: np.zeros(MAX_SAMPLES + 1))
        tamper(daemon, "rate", sample_rate_hz=10000.0)
        tamper(daemon, "wide", input_um=lambda u: u * 3.0)
        expected = {
            "nan": "input_um[1500] = nan must be finite",
            "long": f"input_um has {MAX_SAMPLES + 1} samples, outside [2, {MAX_SAMPLES}] (commands.max_trajectory_samples)",
            "rate": "'rate' was learned at sample_rate_hz = 10000 Hz, the loop runs at 20000 Hz: learn again",
            "wide": "um is outside the model's identified output range",
        }
        for name, message in expected.items():
            reply = send(daemon, {"type": "replay", "name": name})
            assert not reply["ok"] and message in reply["error"], (name, reply)
        st = send(daemon, {"type": "status"})
        assert st["state"] == "armed" and st["reference"]["kind"] == "hold", st["reference"]  # nothing was played
    finally:
        send(daemon, {"type": "disarm"})


def test_replay_is_refused_once_the_model_changed(daemon, learned):
    original = daemon.model.read_bytes()
    sha = hashlib.sha256(original).hexdigest()
    try:
        # the same model in other bytes, reloaded: another sha256
        daemon.model.write_bytes(original.replace(b"{", b"{ ", 1))
        assert send(daemon, {"type": "reload_model", "path": str(daemon.model)})["ok"]
        assert send(daemon, {"type": "arm"})["ok"]
        reply = send(daemon, {"type": "replay", "name": "s50"})
        new = hashlib.sha256(daemon.model.read_bytes()).hexdigest()
        assert not reply["ok"] and f"learned with model {sha[:8]}, loaded {new[:8]}: learn again" in reply["error"]
        # another model written over the file, not reloaded: the file no longer holds what is loaded
        data = json.loads(original)
        data["dynamics"]["zeta"] *= 1.1
        daemon.model.write_text(json.dumps(data))
        reply = send(daemon, {"type": "replay", "name": "s50"})
        assert not reply["ok"] and "no longer holds the loaded model" in reply["error"], reply
    finally:
        send(daemon, {"type": "disarm"})
        daemon.model.write_bytes(original)
        Rig(Client(daemon.rig, daemon.endpoint), 10.0, print).wait_rest("disarm")
        assert send(daemon, {"type": "reload_model", "path": str(daemon.model)})["ok"]


def test_learn_takes_a_points_file(daemon, learned, tmp_path):
    points = tmp_path / "path.json"
    points.write_text(json.dumps({"points_um": [0.0, 5.0, -5.0, 2.0, 0.0], "sample_rate_hz": 40.0}))
    rc, fig, err = learn_cli(daemon, "pts", "--points", str(points), "--iterations", "1", "--gain", "1")
    assert rc == 0, err
    assert fig["path"] == {"kind": "points", "file": str(points), "sample_rate_hz": 40.0, "points": 5, "dt_s": 0.025}
    assert len(fig["iterations"]) in (1, 2) and fig["gain"] == 1.0
    got = load_learned(learned_path(daemon.model, "pts"), MAX_SAMPLES)
    lead = got.meta.lead_samples
    assert got.target_um[lead + 500] == pytest.approx(5.0) and got.target_um.size == 2 * lead + 2001


def test_learn_refuses_inputs_beyond_the_limits_and_bad_paths(daemon, learned, tmp_path):
    # 14 um asks about 37 V of the amplifier, beyond this daemon's 35 V: refused before anything is sent
    points = tmp_path / "far.json"
    points.write_text(json.dumps({"points_um": [0.0, 14.0, 0.0], "dt_s": 0.1}))
    before = send(daemon, {"type": "status"})["sample"]
    rc, fig, err = learn_cli(daemon, "far", "--points", str(points))
    assert rc == 1 and "outside the limits [-35, 35] V; not sent" in err, err
    assert not learned_path(daemon.model, "far").exists()
    runs = list((daemon.runs).glob("*learn-far*"))
    assert runs == [], runs  # never armed
    assert send(daemon, {"type": "status"})["state"] == "disarmed" and before > 0
    # a bad file names the field, the value and the bound
    points.write_text(json.dumps({"points_um": [0.0, 99.0], "dt_s": 0.1}))
    rc, _, err = learn_cli(daemon, "bad", "--points", str(points))
    assert rc == 1 and "points_um[1] = 99.0 um is outside the model's identified output range" in err, err
    points.write_text(json.dumps({"points_um": [0.0, 1.0], "dt_s": 0.1, "preview": False}))
    rc, _, err = learn_cli(daemon, "bad", "--points", str(points))
    assert rc == 2 and "unknown field 'preview'" in err, err
    points.write_text(json.dumps({"points_um": [0.0, 1.0], "dt_s": 1e-6}))
    rc, _, err = learn_cli(daemon, "bad", "--points", str(points))
    assert rc == 1 and "dt_s = 1e-06 s: points closer than the loop's sample period" in err, err
    rc, _, err = learn_cli(daemon, "nan", "--sine-hz", "nan", "--amplitude-um", "1")
    assert rc == 1 and "frequency_hz = nan must be a finite number" in err, err
    rc, _, err = learn_cli(daemon, "hi", "--sine-hz", "200", "--amplitude-um", "1")
    assert rc == 1 and "at or above the learning band's pass edge" in err, err
    rc, _, err = learn_cli(daemon, "big", "--sine-hz", "50", "--amplitude-um", "15")
    assert rc == 1 and "leaves the model's identified output range" in err, err


@pytest.mark.parametrize("args, message", [
    (["../x", "--sine-hz", "50", "--amplitude-um", "1"], "must be a plain file name"),
    (["x", "--sine-hz", "50", "--amplitude-um", "1", "--iterations", "0"], "iterations = 0 is outside [1, 20]"),
    (["x", "--sine-hz", "50", "--amplitude-um", "1", "--iterations", "21"], "iterations = 21 is outside [1, 20]"),
    (["x", "--sine-hz", "50", "--amplitude-um", "1", "--gain", "0"], "gain = 0.0 is outside (0, 1]"),
    (["x", "--sine-hz", "50", "--amplitude-um", "1", "--gain", "1.01"], "gain = 1.01 is outside (0, 1]"),
    (["x"], "give the path"),
    (["x", "--sine-hz", "50"], "--sine-hz needs --amplitude-um"),
])
def test_bad_arguments_exit_2(daemon, args, message):
    rc, fig, err = learn_cli(daemon, *args)
    assert rc == 2 and message in err, err


def test_an_armed_daemon_is_refused_untouched(daemon, learned):
    assert send(daemon, {"type": "arm", "label": "someone-else"})["ok"]
    try:
        rc, fig, err = learn_cli(daemon, "x", "--sine-hz", "50", "--amplitude-um", "1")
        assert rc == 1 and "learn needs the rig to itself" in err and fig["file"] is None, err
        assert send(daemon, {"type": "status"})["state"] == "armed"
    finally:
        send(daemon, {"type": "disarm"})


def test_a_disarm_during_learning_stops_it_and_nothing_is_written(daemon, learned):
    import threading
    import time

    def disarm_once_a_trial_runs() -> None:
        with Client(daemon.rig, daemon.endpoint) as c:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                run = c.status().get("run") or {}
                if "learn-cut-1" in str(run.get("path")):  # trial 1 is running
                    c.command({"type": "disarm"}, 10.0)
                    return
                time.sleep(0.005)

    t = threading.Thread(target=disarm_once_a_trial_runs)
    t.start()
    rc, fig, err = learn_cli(daemon, "cut", "--sine-hz", "50", "--amplitude-um", "7.5")
    t.join(60.0)
    assert rc == 1 and "disarm" in err, err  # "the daemon left the armed state (disarmed)", "cancelled by disarm", ...
    assert not learned_path(daemon.model, "cut").exists()
    assert send(daemon, {"type": "status"})["state"] == "disarmed"


def test_no_daemon_exits_2():
    rc = main(["learn", "x", "--sine-hz", "50", "--amplitude-um", "1", "--rig", "nobody",
               "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"])
    assert rc == 2


def test_learning_needs_the_sensor(tmp_path):
    """A sensor that drops samples (the final gripper has none): refused, nothing written."""
    from tests.conftest import InProcessDaemon

    port = free_port()
    config = daemon_config(tmp_path, truth="")
    with InProcessDaemon(config, {"rig": f"nosensor{port}", "runs_dir": str(tmp_path / "runs"),
                                  "pacing": {"enabled": False},
                                  "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}}) as d:
        d.driver.inject("sensor_dropout", probability=0.002)  # a few samples a trial, never 20 in a row
        d.rig, d.endpoint = f"nosensor{port}", f"tcp/127.0.0.1:{port}"
        rc, fig, err = learn_cli(d, "s", "--sine-hz", "50", "--amplitude-um", "7.5", "--iterations", "1")
        assert rc == 1 and "learning needs the rig's sensor" in err, err
        assert not learned_path(tmp_path / "model.json", "s").exists()
