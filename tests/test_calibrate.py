"""Tests of ``piezo-hil calibrate`` against a real daemon (``piezo-hil serve --no-pace``) on the sim.

One fresh daemon (the shipped config and model, a free loopback port, a unique rig, a temp
runs folder) serves the module. Calibration must write a model meeting the issue's bounds,
refuse to write one that fails tighter bounds (and put the previous model back), refuse an
armed daemon, and exit 2 with a clear message when no daemon answers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.apps.calibrate import CalibrationPlan
from piezo_hil.apps.calibrate import Thresholds
from piezo_hil.apps.calibrate import default_model_path
from piezo_hil.apps.calibrate import demag_path
from piezo_hil.cli import main
from piezo_hil.errors import ModelError
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.edges.modelfile import load_model
from piezo_hil.paths import config_path
from piezo_hil.testing import DaemonProcess, free_port


def Daemon(runs: Path, port: int, rig: str, model_dir: Path, truth: str = "") -> DaemonProcess:
    """``python -m piezo_hil.cli serve --no-pace`` on the shipped config, with a model folder holding the
    tests' temporary files; ``truth``: TOML tables appended (``[driver.options.<section>]``)."""
    config = runs.parent / "daemon.toml"
    config.write_text(config_path("daemon_sim.toml").read_text().replace(
        'model = "model_sim.json"', f'model = {json.dumps(str(config_path("model_sim.json")))}').replace(
        "[commands]\n", f"[commands]\nmodel_dir = {json.dumps(str(model_dir))}\n").replace(
        # a calibration runs about 40 s of loop time: on a loaded 2-core machine a single 0.1 to 0.4 s
        # stall of the unpaced driver would fault it (the watchdog has its own tests)
        "io_timeout_ms = 100.0", "io_timeout_ms = 2000.0") + truth)
    return DaemonProcess(config, "--no-pace", rig=rig, runs=runs, listen=f"tcp/127.0.0.1:{port}")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calibrate")
    port = free_port()
    d = Daemon(tmp / "runs", port, f"cal{port}", tmp_path_factory.getbasetemp())
    try:
        d.wait_serving()
        yield d
    finally:
        assert d.stop() == 0, "".join(d.stderr)


def status(d: DaemonProcess) -> dict:
    from piezo_hil.service.client import Client

    with Client(d.rig, d.endpoint) as c:
        return c.status()


def calibrate_cli(d: DaemonProcess, capsys, *extra: str) -> tuple[int, dict | None, str]:
    rc = main(["calibrate", "--rig", d.rig, "--connect", d.endpoint, "--json", *extra])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else None), err


def test_calibrate_on_a_fresh_daemon_writes_a_model_meeting_the_bounds(daemon, tmp_path, capsys):
    before = status(daemon)
    shipped = str(config_path("model_sim.json"))
    assert before["model"]["path"] == shipped and before["state"] == "disarmed"
    out = tmp_path / "model.json"
    # the paper's model (classical PI) with the bound it meets (about 2 %); the default (asymmetric PI,
    # creep, 0.5 %) is tested on a truth it has never seen below
    rc, fig, err = calibrate_cli(daemon, capsys, "--out", str(out), "--report", str(tmp_path / "report"),
                                 "--classical", "--max-static-error", "3")
    assert rc == 0, err
    assert fig["passed"] is True and fig["reasons"] == []

    # the bounds, measured on the rig by the analysis of the verification run
    after_step = fig["steps"][1]
    assert after_step["shaper"] == "zvd" and after_step["hysteresis_compensation"] is True
    assert after_step["impulses"] == 3 and after_step["target_um"] == 15.0
    assert fig["hysteresis"]["after_percent"] < 2.0, fig["hysteresis"]
    assert after_step["overshoot_percent"] < 1.0, after_step
    assert after_step["settling_time_ms"] < 5.0, after_step
    # accuracy where users look: the end of the hold against the target, the sine against its reference
    assert abs(after_step["final_error_percent"]) < 3.0, after_step
    assert after_step["final_error_um"] == pytest.approx(after_step["hold_final_um"] - 15.0, abs=1e-9)
    assert after_step["final_error_percent"] == pytest.approx(
        100 * after_step["final_error_um"] / abs(15.0 - after_step["start_um"]), rel=1e-9)
    after_sine = fig["sines"][1]
    assert 0 < after_sine["tracking_rms_percent"] < after_sine["tracking_peak_percent"] < 10.0, after_sine
    assert fig["thresholds"]["static_error_percent"] == 3.0
    # the staircase: 33, 66, 97, 33 and -95 % of the identified range, each hold's end against its target
    lo, hi = fig["identification"]["output_range_um"]
    stairs = fig["staircase"]
    assert [h["target_um"] for h in stairs] == pytest.approx([0.33 * hi, 0.66 * hi, 0.97 * hi, 0.33 * hi, 0.95 * lo])
    for h in stairs:
        assert h["error_um"] == pytest.approx(h["hold_final_um"] - h["target_um"], abs=1e-12)
        assert h["error_percent"] == pytest.approx(100 * h["error_um"] / abs(h["target_um"]), rel=1e-12)
        assert abs(h["error_percent"]) < 3.0, h
    # the creep, identified from the 40 V step held 20 s (the truth: 0.185 % from 0.09 s to 60 s)
    creep = fig["identification"]["creep"]
    assert creep["hold_s"] > 19.9 and creep["horizon_s"] == 60.0
    assert abs(creep["drift_percent"] - 0.185) < 0.03 and creep["drift_std_percent"] < 0.03, creep
    # and the uncompensated figures are the actuator's own (18.6 % loop, ~51 % overshoot, tens of ms)
    before_step, before_sine = fig["steps"][0], fig["sines"][0]
    assert before_step["shaper"] == "none" and before_step["hysteresis_compensation"] is False
    assert before_sine["hysteresis_compensation"] is False
    assert 15.0 < fig["hysteresis"]["before_percent"] < 22.0
    assert 40.0 < before_step["overshoot_percent"] < 60.0 and before_step["settling_time_ms"] > 20.0

    # the identification recovers the simulated plant's D(s) (configs/sim_cantilever.toml: 3092 rad/s, 0.029)
    ident = fig["identification"]
    assert ident["n_operators"] == 15
    assert abs(ident["omega_n_rad_s"] - 3092.0) < 0.005 * 3092.0, ident
    assert abs(ident["zeta"] - 0.029) < 0.05 * 0.029, ident

    # the model file: what was verified, loaded by the daemon, provenance from the recording
    model = load_model(out)
    assert model.pi.n_operators == 15 and model.asymmetric is None and model.creep is not None
    assert math.isclose(model.dynamics.omega_n, ident["omega_n_rad_s"], rel_tol=1e-12)
    prov = model.provenance
    assert prov["tool"] == "piezo_hil.calibrate" and prov["run"] == Path(fig["runs"]["identification"]).name
    assert prov["verification"]["step"]["overshoot_percent"] == after_step["overshoot_percent"]
    assert [h["error_um"] for h in prov["verification"]["staircase"]] == [h["error_um"] for h in stairs]
    assert prov["previous_model"] == shipped
    now = status(daemon)
    assert now["model"]["path"] == str(out.resolve()) == fig["daemon_model"]
    assert now["state"] == "disarmed"
    assert now["shaper"]["name"] == before["shaper"]["name"]
    assert now["hysteresis_compensation"] == before["hysteresis_compensation"]

    # `piezo-hil analyze` on the same runs reports the same figures
    for role, run in fig["runs"].items():
        assert main(["analyze", run, "--json", "--no-progress"]) == 0
        analysed = json.loads(capsys.readouterr().out)
        for row in fig["steps"] + fig["sines"]:
            if row["role"] != ("before" if role == "identification" else "after"):
                continue
            kind = "steps" if "overshoot_percent" in row else "sines"
            match = [r for r in analysed[kind] if r["start_sample"] == row["start_sample"]]
            assert len(match) == 1, (role, row)
            for key in ("overshoot_percent", "settling_time_ms", "hysteresis_percent",
                        "hysteresis_reference_percent", "final_error_percent", "tracking_peak_percent",
                        "tracking_rms_percent"):
                if key in row:
                    assert match[0][key] == row[key], (role, key)

    # the same identification as the demo's (offline, on a fresh simulated cantilever)
    from piezo_hil.apps.demo import identify_simulated

    demo_model, _ = identify_simulated(20_000.0, seed=1)
    u = 40.0 * np.sin(2 * np.pi * np.arange(40_000) / 20_000.0)
    gap = np.max(np.abs(model.pi.run(u) - demo_model.pi.run(u)))
    assert gap < 0.02, f"calibrated and demo PI models differ by {gap:.4f} um over the 40 V loop"
    assert abs(model.dynamics.omega_n / demo_model.dynamics.omega_n - 1) < 1e-3
    assert abs(model.dynamics.zeta / demo_model.dynamics.zeta - 1) < 1e-2

    report = (tmp_path / "report" / "calibration.md").read_text()
    assert "PASSED" in report and "calibration_steps.png" in report and "calibration_hysteresis.png" in report
    assert "step error at the end of the hold vs target (% of the step)" in report
    assert "staircase step 5: error at the end of its hold vs target" in report and "Creep (" in report
    assert "sine max error vs reference (% of its range)" in report
    assert (tmp_path / "report" / "calibration_steps.png").stat().st_size > 1000


#: issue 11's rehearsal of another actuator: 7x the asymmetry, 10x the creep, other dynamics and lag
UNSEEN = """
[driver.options.hysteresis]
quadratic_per_um = 0.0105
[driver.options.creep]
fractions = [0.01, 0.01]
time_constants_s = [1.0, 20.0]
[driver.options.dynamics]
omega_n_rad_s = 8000.0
zeta = 0.05
[driver.options.amplifier]
time_constant_s = 2.0e-4
"""


def test_calibrate_identifies_everything_on_a_truth_it_has_never_seen(tmp_path, capsys):
    """The defaults (asymmetric PI, lag, creep; the daemon's full chain) on the rehearsal truth, started
    from the shipped model: < 0.5 % static error at the end of every hold, < 0.3 % max sine error."""
    port = free_port()
    d = Daemon(tmp_path / "runs", port, f"calnew{port}", tmp_path, truth=UNSEEN)
    try:
        d.wait_serving()
        out = tmp_path / "model.json"
        rc, fig, err = calibrate_cli(d, capsys, "--out", str(out), "--timeout", "20")
        assert rc == 0, err
        assert fig["passed"] is True and fig["thresholds"]["static_error_percent"] == 0.5
        ident = fig["identification"]
        assert abs(ident["omega_n_rad_s"] / 8000.0 - 1) < 0.01 and abs(ident["zeta"] / 0.05 - 1) < 0.05, ident
        # the lag refitted through the hysteresis (the linear fit alone says about 0.24 ms)
        assert abs(ident["amplifier_lag_s"] / 2.0e-4 - 1) < 0.05 and ident["amplifier_lag_std_s"] < 1e-5, ident
        assert abs(ident["asymmetric"]["poly"][0] / 0.0105 - 1) < 0.05, ident["asymmetric"]
        # the truth's creep from 0.05 s to 60 s: 1.90 % of the step
        assert abs(ident["creep"]["drift_percent"] - 1.90) < 0.1, ident["creep"]
        holds = [fig["steps"][1]] + fig["staircase"]
        assert len(fig["staircase"]) == 5
        for h in fig["staircase"]:
            assert abs(h["error_um"]) < max(0.005 * abs(h["target_um"]), 0.01), fig["staircase"]
        assert abs(holds[0]["final_error_um"]) < 0.005 * 15.0, holds[0]
        assert fig["sines"][1]["tracking_peak_percent"] < 0.3, fig["sines"][1]
        model = load_model(out)
        assert model.asymmetric is not None and model.creep is not None
        assert model.amplifier_lag_s == ident["amplifier_lag_s"] == model.provenance["lag_refit"]["amplifier_lag_s"]
        assert status(d)["model"]["path"] == str(out.resolve())
    finally:
        assert d.stop() == 0, "".join(d.stderr)


def test_a_model_failing_verification_is_not_written_and_the_previous_model_returns(daemon, tmp_path, capsys):
    before = status(daemon)
    out = tmp_path / "never.json"
    # the 3-impulse shaper alone lasts one damped period (2.03 ms): 0.5 ms cannot be met
    rc, fig, err = calibrate_cli(daemon, capsys, "--out", str(out), "--max-settling-ms", "0.5",
                                 "--max-overshoot", "0.001", "--sweep", "12", "--creep-hold-s", "0")
    assert rc == 1, err
    sweep = fig["identification"]["sweep"]  # a coarse grid (ratio 1.52): the peak within a grid step
    assert sweep["points"] == 12 and abs(math.log(sweep["peak_hz"] / sweep["resonance_hz_from_step"])) < 0.42, sweep
    assert "calibrate-sweep" in sweep["run"]
    assert not out.exists()
    assert fig["passed"] is False and fig["model"] is None
    assert any("not below 0.5 ms (--max-settling-ms)" in r for r in fig["reasons"]), fig["reasons"]
    assert any("not below 0.001 % (--max-overshoot)" in r for r in fig["reasons"]), fig["reasons"]
    assert not any("hysteresis" in r for r in fig["reasons"])
    assert "verification failed, no model written" in err and "--max-settling-ms" in err
    now = status(daemon)
    assert now["model"]["path"] == before["model"]["path"] == fig["daemon_model"]
    assert now["model"]["omega_n_rad_s"] == before["model"]["omega_n_rad_s"]
    assert now["shaper"] == before["shaper"] and now["hysteresis_compensation"] == before["hysteresis_compensation"]
    assert now["state"] == "disarmed"


def test_a_static_error_above_its_bound_fails_the_calibration_and_keeps_the_old_model(daemon, tmp_path, capsys):
    before = status(daemon)
    out = tmp_path / "never.json"
    # the classical PI leaves the shipped truth's 15 um ZVD step and the staircase 1 to 2 % off their targets
    rc, fig, err = calibrate_cli(daemon, capsys, "--out", str(out), "--classical", "--creep-hold-s", "0")
    assert rc == 1, err
    step = fig["steps"][1]
    assert abs(step["final_error_percent"]) >= 0.5, step
    assert fig["passed"] is False and fig["model"] is None and not out.exists()
    assert fig["thresholds"]["static_error_percent"] == 0.5 and fig["thresholds"]["static_error_floor_um"] == 0.01
    assert all("static error" in r and "not below 0.5 % of the target or 0.01 um" in r and "; --max-static-error)" in r
               for r in fig["reasons"]), fig["reasons"]  # the other bounds (defaults) pass
    assert fig["reasons"][0].startswith("zvd step to 15.000 um: static error ")
    assert f"{step['final_error_um']:+.4f} um ({100 * step['final_error_um'] / 15.0:+.3f} % of the target)" in \
        fig["reasons"][0]
    failed = [h for h in fig["staircase"] if abs(h["error_um"]) >= max(0.005 * abs(h["target_um"]), 0.01)]
    assert len(fig["reasons"]) == 1 + len(failed) and len(failed) >= 3, fig["staircase"]
    assert "--max-static-error" in err
    now = status(daemon)
    assert now["model"]["path"] == before["model"]["path"] == fig["daemon_model"]


def test_a_model_that_cannot_be_written_is_not_left_loaded(daemon, tmp_path, capsys):
    before = status(daemon)
    (tmp_path / "file").write_text("not a folder")
    out = tmp_path / "file" / "model.json"
    rc, fig, err = calibrate_cli(daemon, capsys, "--out", str(out), "--classical", "--max-static-error", "3",
                                 "--creep-hold-s", "0")
    assert rc == 1 and fig["passed"] is False
    assert f"the model passed verification but cannot be written to {out}" in fig["error"]
    now = status(daemon)
    assert now["model"]["path"] == before["model"]["path"] and now["state"] == "disarmed"


def test_an_armed_daemon_is_refused_untouched(daemon, capsys):
    from piezo_hil.service.client import Client

    with Client(daemon.rig, daemon.endpoint) as c:
        assert c.command({"type": "arm", "label": "someone"})["ok"]
        try:
            armed = c.status()
            rc, fig, err = calibrate_cli(daemon, capsys, "--out", "/nonexistent/x.json")
            assert rc == 1 and fig["passed"] is False and fig["model"] is None
            assert "the daemon is armed: calibrate needs the rig to itself; disarm it first" in fig["error"]
            assert "disarm it first" in err
            now = c.status()
            assert now["state"] == "armed" and now["run"]["path"] == armed["run"]["path"]
        finally:
            c.command({"type": "disarm"})


def test_a_model_file_the_daemon_could_not_load_is_refused_before_any_experiment(daemon, capsys):
    before = status(daemon)
    rc, fig, err = calibrate_cli(daemon, capsys, "--out", "/nonexistent/x.json")
    assert rc == 1 and fig["passed"] is False and fig["model"] is None
    assert (f"--out /nonexistent/x.json is outside the daemon's model folder {before['limits']['model_dir']} "
            "(commands.model_dir)") in fig["error"]
    now = status(daemon)
    assert now["sample"] > before["sample"] and now["run"] is None and now["model"] == before["model"]


def test_no_daemon_is_a_clear_error_exit_2(capsys):
    port = free_port()
    rc = main(["calibrate", "--rig", f"nobody{port}", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5",
               "--json"])
    out, err = capsys.readouterr()
    assert rc == 2 and json.loads(out)["passed"] is False
    assert f"no daemon reachable at ['tcp/127.0.0.1:{port}']" in err


def test_bad_arguments_exit_2(capsys):
    assert main(["calibrate", "--shaper", "magic", "--timeout", "0.1"]) == 2
    assert "--shaper 'magic' is not a shaper" in capsys.readouterr().err
    assert main(["calibrate", "--operators", "1", "--timeout", "0.1"]) == 2
    assert "n_operators = 1 must be an integer in [2, 200]" in capsys.readouterr().err


# ----------------------------------------------------------------------------- pieces


def test_demag_path_starts_and_ends_at_rest_with_one_full_cycle():
    p = demag_path(40.0, 20.0, 40, 5e-4)
    assert len(p) == 4001 and p[0] == 0.0 and p[-1] == 0.0
    t = np.arange(len(p)) * 5e-4
    first = t <= 0.05
    assert math.isclose(p[first].max(), 40.0, rel_tol=1e-12) and math.isclose(p[first].min(), -40.0, rel_tol=1e-12)
    envelope = 40.0 * np.clip((2.0 - t) / (2.0 - 0.05), 0.0, 1.0)
    assert np.all(np.abs(p) <= envelope + 1e-12)


def test_demag_path_erases_any_earlier_history_of_play_operators():
    """From any state reachable inside +-A, the operators end within A / cycles of zero."""
    r = np.linspace(0.0, 37.0, 15)
    model = PIModel(r, np.full(15, 0.03))
    rng = np.random.default_rng(3)
    path = demag_path(40.0, 20.0, 40, 5e-4)
    for _ in range(5):
        history = rng.uniform(-40.0, 40.0, 30)
        z = model.final_state(history)
        assert np.max(np.abs(z)) > 1.0  # a real remanence to erase
        end = model.final_state(path, z)
        assert np.max(np.abs(end)) <= 40.0 / 40, end


def test_plan_and_thresholds_validate():
    with pytest.raises(ModelError, match=r"amplitude_v = -1.0 must be finite and > 0"):
        CalibrationPlan(amplitude_v=-1.0)
    with pytest.raises(ModelError, match=r"step_record_s = 0.2 s must be <= step_hold_s = 0.12 s"):
        CalibrationPlan(step_record_s=0.2)
    with pytest.raises(ModelError, match=r"sweep_points = 2 must be 0"):
        CalibrationPlan(sweep_points=2)
    with pytest.raises(ModelError, match=r"thresholds.settling_ms = 0.0 must be finite and > 0"):
        Thresholds(settling_ms=0.0)
    with pytest.raises(ModelError, match=r"thresholds.static_error_percent = -1 must be finite and > 0"):
        Thresholds(static_error_percent=-1)
    with pytest.raises(ModelError, match=r"creep_hold_s = 5 must be 0 \(no creep model\) or in \[10, 600\] s"):
        CalibrationPlan(creep_hold_s=5)
    with pytest.raises(ModelError, match=r"staircase = \(0.5, 0\): each target"):
        CalibrationPlan(staircase=(0.5, 0))
    assert CalibrationPlan().identification_hold_s == 20.0 and CalibrationPlan(creep_hold_s=0).identification_hold_s == 0.12
    with pytest.raises(ModelError, match=r"cycles 1 >= 2"):
        demag_path(1.0, 20.0, 1)


def test_default_model_path_is_timestamped_in_configs():
    p = default_model_path("lab1", when=0.0)
    assert p == config_path("model_lab1_19700101T000000Z.json")


# ----------------------------------------------------------------------------- reload_model, as calibrate uses it


def _loop(shaper_name: str, model_dir: Path, model=None):
    from drivers.sim import create as create_sim
    from piezo_hil.edges.config import config_from_dict
    from piezo_hil.loop import ControlLoop

    cfg = config_from_dict({"pacing": {"enabled": False}, "compensation": {"shaper": shaper_name},
                            "commands": {"model_dir": str(model_dir)}})
    return ControlLoop(cfg, create_sim({}), model or load_model(config_path("model_sim.json")))


def _send(loop, obj) -> dict:
    from piezo_hil.edges.commands import parse_command

    return loop.submit(parse_command(json.dumps(obj), loop.command_limits), timeout_s=10)


def _wait(loop, k: int) -> None:
    deadline = time.monotonic() + 10
    while loop.sample < k:
        assert time.monotonic() < deadline, f"the loop did not reach sample {k}"
        time.sleep(0.002)


@pytest.fixture
def running_loop(tmp_path):
    loops = []

    def start(shaper_name: str = "zvd", model=None):
        loop = _loop(shaper_name, tmp_path, model)  # reload_model reads the test's files
        thread = threading.Thread(target=loop.run, daemon=True)
        thread.start()
        loops.append((loop, thread))
        return loop

    yield start
    for loop, thread in loops:
        loop.request_stop("test done")
        thread.join(30)


def test_a_refused_reload_changes_nothing(running_loop, tmp_path):
    from piezo_hil.numerics.dynamics import SecondOrder
    from piezo_hil.edges.modelfile import save_model

    loop = running_loop("ei")  # the EI family is designed for zeta <= 0.15
    shipped = load_model(config_path("model_sim.json"))
    path = save_model(dataclasses.replace(shipped, dynamics=SecondOrder(3092.0, 0.2)), tmp_path / "zeta.json")
    before = loop.status()
    reply = _send(loop, {"type": "reload_model", "path": str(path)})
    assert reply["ok"] is False and "zeta = 0.2 is outside [0, 0.15]" in reply["error"]
    after = loop.status()
    assert after["model"] == before["model"] and after["shaper"] == before["shaper"]


def test_reload_at_rest_keeps_the_tracked_remanence_and_the_next_arm_is_bumpless(running_loop, tmp_path):
    from piezo_hil.edges.modelfile import save_model

    # without the creep elements, which keep moving the tracked output at rest (they relax): this is
    # about the play operators' state
    shipped = dataclasses.replace(load_model(config_path("model_sim.json")), creep=None)
    loop = running_loop(model=shipped)
    _send(loop, {"type": "arm"})
    step = _send(loop, {"type": "step", "target_um": 10.0})
    _wait(loop, step["sample"] + 2000)
    _send(loop, {"type": "disarm"})
    _wait(loop, loop.sample + 1000)
    z = loop._tracker.state
    remanence = loop._tracker.output()
    assert loop.status()["output_v"] == 0.0 and abs(remanence) > 0.5  # at 0 V, not at 0 um
    # the same thresholds (a recalibration over the same range): the state carries over exactly
    path = save_model(dataclasses.replace(shipped, gain_um_per_v=0.38), tmp_path / "same_r.json")
    assert _send(loop, {"type": "reload_model", "path": str(path)})["ok"]
    np.testing.assert_array_equal(loop._tracker.state, z)
    arm = _send(loop, {"type": "arm"})
    assert arm["reference_um"] == pytest.approx(remanence, abs=1e-12)
    _wait(loop, arm["sample"] + 200)
    assert abs(loop.status()["output_v"]) < 1e-9  # holding the remanent position needs 0 V


def test_carried_play_state_matches_the_operators_run_on_the_same_history():
    from piezo_hil.loop import _carry_play_state

    rng = np.random.default_rng(7)
    history = np.concatenate([[0.0], rng.uniform(-40.0, 40.0, 25), [0.0]])
    r_old = np.linspace(0.0, 37.3, 15)
    r_new = np.array([0.0, 1.0, 4.0, 9.0, 14.0, 22.0, 30.0, 36.0, 39.0, 45.0])
    z_old = PIModel(r_old, np.full(15, 0.03)).final_state(history)
    np.testing.assert_array_equal(_carry_play_state(r_old, z_old, r_old), z_old)
    new = PIModel(r_new, np.full(10, 0.05))
    truth = new.final_state(history)
    carried = _carry_play_state(r_old, z_old, r_new)
    inside = r_new <= r_old[-1]
    # a 1-Lipschitz function interpolated between samples spaced d apart errs by at most d / 2
    assert np.max(np.abs(carried[inside] - truth[inside])) <= np.diff(r_old).max() / 2 + 1e-12
    new.inverse_state(carried)  # reachable: a matched compensator exists


# ----------------------------------------------------------------------------- credentials (issue 9, finding 14)


@pytest.fixture
def clean_env(monkeypatch):
    for name in ("PIEZO_HIL_USER", "PIEZO_HIL_PASSWORD", "PIEZO_HIL_PASSWORD_FILE"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_calibrate_reaches_a_secured_daemon_with_user_and_password_file(tmp_path, capsys, clean_env):
    from piezo_hil.service.client import Client
    from tests.conftest import DaemonProcess, daemon_config

    (tmp_path / "users.txt").write_text("operator:s3cret-op\n")
    (tmp_path / "users.txt").chmod(0o600)
    (tmp_path / "operator.pw").write_text("s3cret-op\n")
    (tmp_path / "wrong.pw").write_text("guess\n")
    for name in ("operator.pw", "wrong.pw"):  # a password file others may read is refused
        (tmp_path / name).chmod(0o600)
    port = free_port()
    rig, endpoint = f"calsec{port}", f"tcp/127.0.0.1:{port}"
    cfg = daemon_config(tmp_path, rig, port, {"security": {"enabled": True, "operators": ["operator"],
                                                           "dictionary_file": str(tmp_path / "users.txt")}})
    d = DaemonProcess(cfg, "--no-pace")
    try:
        d.wait_serving()
        base = ["calibrate", "--rig", rig, "--connect", endpoint, "--timeout", "2", "--json"]
        # a wrong password: an authentication failure, not "is the daemon running?"
        assert main([*base, "--user", "operator", "--password-file", str(tmp_path / "wrong.pw")]) == 2
        err = capsys.readouterr().err
        assert "authentication failed" in err and "user 'operator'" in err and "running there" not in err, err
        # no credentials: the message says which options a secured daemon needs
        assert main(base) == 2
        assert "refuses sessions without --user/--password-file" in capsys.readouterr().err
        # the right ones, from the options and from the environment like the client's: calibrate reaches
        # the daemon, which it finds armed and leaves alone
        with Client(rig, endpoint, user="operator", password="s3cret-op") as c:
            assert c.command({"type": "arm", "label": "someone"}, 10.0)["ok"]
            try:
                assert main([*base, "--user", "operator", "--password-file", str(tmp_path / "operator.pw")]) == 1
                assert "the daemon is armed" in capsys.readouterr().err
                clean_env.setenv("PIEZO_HIL_USER", "operator")
                clean_env.setenv("PIEZO_HIL_PASSWORD_FILE", str(tmp_path / "operator.pw"))
                assert main(base) == 1
                assert "the daemon is armed" in capsys.readouterr().err
                clean_env.delenv("PIEZO_HIL_PASSWORD_FILE")
                assert main(base) == 2  # a user without a password is a usage error, like the client's
                assert "user 'operator' has no password" in capsys.readouterr().err
            finally:
                c.command({"type": "disarm"}, 10.0)
    finally:
        assert d.stop() == 0, "".join(d.stderr)
