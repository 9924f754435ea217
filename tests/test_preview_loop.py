"""The preview option through the loop (edges/commands.py, loop/handlers.py): reply, status, telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.numerics.preview import LinearChain, smoothstep
from piezo_hil.stages.reference import sine_program
from tests.test_loop import FS, make_loop, running, send

SLOW_OK = {"watchdog": {"io_timeout_ms": 60_000.0}}  # a loaded machine must not fault the first block


def test_a_sine_is_previewed_by_default_and_not_when_asked():
    loop, sink = make_loop(SLOW_OK)
    with running(loop):
        send(loop, {"type": "arm"})
        stage, model = loop._comp.shaper_stage, loop.model
        on = send(loop, {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 50.0, "offset_um": 1.0, "cycles": 3})
        assert on.get("ok"), on
        status = send(loop, {"type": "status"})
        sink.wait_for_sample(on["end_sample"] + 200)
        off = send(loop, {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 50.0, "offset_um": 1.0, "cycles": 3,
                          "preview": False})
        sink.wait_for_sample(off["end_sample"] + 200)
    chain = LinearChain(model.dynamics.omega_n, model.dynamics.zeta, model.amplifier_lag_s or 0.0, FS,
                        stage.delays, stage.weights)
    g = chain.response(50.0)[0]
    info = on["reference"]["preview"]
    assert info["enabled"] and info["advance_ms"] == pytest.approx(-1e3 * np.angle(g) / (2 * np.pi * 50.0))
    assert status["reference"]["preview"] == info
    assert off["reference"]["preview"] == {"enabled": False}
    assert on["end_sample"] - on["sample"] == (off["end_sample"] - off["sample"] + info["ramp_samples"]
                                               + math.ceil(info["fade_delay_samples"]))
    sig = sink.signals()
    for reply, program in ((on, sine_program(5.0, 50.0, 1.0, 3, FS, preview=chain, range_um=model.output_range_um)),
                           (off, sine_program(5.0, 50.0, 1.0, 3, FS))):
        i0 = int(np.searchsorted(sig["sample"], reply["sample"]))
        n = program.n_samples
        want = np.array([program.value_at(j) for j in range(n)])
        np.testing.assert_allclose(sig["reference_um"][i0:i0 + n], want, atol=1e-12)
    # with preview the reference is the sine as asked (faded in and out, as the chain passes the fade)
    i0, n = int(np.searchsorted(sig["sample"], on["sample"])), on["end_sample"] - on["sample"]
    j, ramp, d = np.arange(n), info["ramp_samples"], info["fade_delay_samples"]
    m = int(round(3 * FS / 50.0))
    s = 1.0 + smoothstep((j - d) / ramp) * 5.0 * np.sin(2 * np.pi * 50.0 * j / FS)
    want = 1.0 + smoothstep((m + ramp + d - j) / ramp) * (s - 1.0)
    np.testing.assert_allclose(sig["reference_um"][i0:i0 + n], want, rtol=0, atol=1e-9)
    assert np.max(np.abs(sig["shaped_um"][i0:i0 + n] - want)) > 0.5  # the shaper got the pre-compensated sine


def test_a_trajectory_preview_out_of_range_is_refused_naming_the_path():
    loop, _ = make_loop(SLOW_OK)
    points = [15.0 * (-1) ** i for i in range(40)]
    with running(loop):
        send(loop, {"type": "arm"})
        refused = send(loop, {"type": "trajectory", "points_um": points, "dt_s": 0.004})
        plain = send(loop, {"type": "trajectory", "points_um": points, "dt_s": 0.004, "preview": False})
        smooth = send(loop, {"type": "trajectory", "points_um": [0.0, 2.0, 2.0, -1.0, -1.0], "dt_s": 0.01})
    assert not refused["ok"] and "points_um: with preview the pre-compensated reference reaches" in refused["error"]
    assert plain["ok"] and plain["reference"]["preview"] == {"enabled": False}
    assert smooth["ok"] and smooth["reference"]["preview"]["lead_samples"] > 0


def test_a_preview_prepared_for_a_shaper_that_changed_since_is_refused():
    from piezo_hil.edges.commands import parse_command
    from piezo_hil.loop.inbox import PendingCommand

    loop, _ = make_loop(SLOW_OK)
    with running(loop):
        send(loop, {"type": "arm"})
        cmd = parse_command(b'{"type": "sine", "amplitude_um": 2, "frequency_hz": 20, "cycles": 2}', loop.command_limits)
        prepared = loop._prepare(cmd)  # as submit does, on this thread, against the shaper active now
        assert send(loop, {"type": "shaper", "name": "zvdd"})["ok"]
        pending = PendingCommand(cmd, prepared)
        assert loop._inbox.put(pending)
        reply = pending.wait(10)
        again = send(loop, {"type": "sine", "amplitude_um": 2, "frequency_hz": 20, "cycles": 2})
    assert not reply["ok"] and "the shaper changed while the preview was computed" in reply["error"]
    assert again["ok"] and again["reference"]["preview"]["enabled"]


def test_through_the_daemons_loop_a_previewed_150_hz_sine_is_followed_in_time_on_the_sim():
    from piezo_hil.edges.modelfile import load_model
    from tests.conftest import ROOT

    model = load_model(ROOT / "configs" / "model_sim.json")  # its lag refitted through the hysteresis: 0.395 ms
    loop, sink = make_loop(SLOW_OK, model=model)
    with running(loop):
        send(loop, {"type": "arm"})
        reply = send(loop, {"type": "sine", "amplitude_um": 7.5, "frequency_hz": 150.0, "cycles": 9})
        assert reply["ok"], reply
        sink.wait_for_sample(reply["end_sample"] + 100)
    sig = sink.signals()
    i0 = int(np.searchsorted(sig["sample"], reply["sample"]))
    n = int(round(9 * FS / 150.0))
    j = np.arange(n // 2, n)
    np.testing.assert_allclose(sig["reference_um"][i0 + j], 7.5 * np.sin(2 * np.pi * 150.0 * j / FS), atol=1e-9)
    err = sig["deflection_um"][i0 + j] - sig["reference_um"][i0 + j]  # against the telemetry's reference
    rms_percent = 100 * np.sqrt(np.mean(err ** 2)) / 15.0
    assert rms_percent < 1.5, rms_percent  # issue 12's target (39 % without preview on the paper's chain)


def test_a_recorded_previewed_sine_tracks_its_reference_in_the_analysis(tmp_path):
    """Through the daemon (real Zenoh, real MCAP read back): ``reference_um`` is the sine as asked,
    ``shaped_um`` the shaper's output of the pre-compensated one, and ``piezo-hil analyze``'s tracking
    error against the reference is issue 12's small one at 50 Hz on the full chain."""
    import time

    from piezo_hil.analysis.session import analyze_run
    from piezo_hil.edges.runfile import RunFile
    from tests.conftest import DaemonProcess, daemon_config, free_port

    port = free_port()
    rig = f"preview{port}"
    cfg = daemon_config(tmp_path, rig, port)  # the shipped model: its lag refitted through the hysteresis
    proc = DaemonProcess(cfg, "--no-pace", rig=rig, listen=f"tcp/127.0.0.1:{port}")
    try:
        with proc.client() as c:
            assert c.wait_alive(timeout=90.0), "the daemon did not come up"
            assert c.command({"type": "arm", "label": "preview"}, timeout=10.0)["ok"]
            sine = c.command({"type": "sine", "amplitude_um": 7.5, "frequency_hz": 50.0, "cycles": 10}, timeout=10.0)
            assert sine["ok"] and sine["reference"]["preview"]["enabled"], sine
            deadline = time.monotonic() + 60.0
            while c.status(timeout=10.0)["sample"] < sine["end_sample"] + 400:
                assert time.monotonic() < deadline, "the loop did not reach the sine's end"
                time.sleep(0.02)
            assert c.command({"type": "disarm"}, timeout=10.0)["ok"]
    finally:
        assert proc.stop(60) == 0, "".join(proc.stderr)
    (run,) = (tmp_path / "runs").glob("*.mcap")
    info = sine["reference"]["preview"]
    n = int(round(10 * FS / 50.0))
    k0 = sine["sample"]
    data = RunFile(run).read_samples(k0, k0 + n + info["ramp_samples"] + 100)
    j = np.arange(data["reference_um"].size)
    final = 0.0  # whole cycles: the sine ends at its offset
    s = smoothstep((j - info["fade_delay_samples"]) / info["ramp_samples"]) * 7.5 * np.sin(2 * np.pi * 50.0 * j / FS)
    want = final + smoothstep((n + info["ramp_samples"] + info["fade_delay_samples"] - j) / info["ramp_samples"]) * s
    np.testing.assert_allclose(data["reference_um"], want, rtol=0, atol=2e-6)  # the target, in time (float32)
    steady = slice(info["ramp_samples"] + 100, n)
    assert np.max(np.abs(data["shaped_um"][steady] - data["reference_um"][steady])) > 1.0  # the shaper got r_pre
    err = data["deflection_um"][n // 2:n] - data["reference_um"][n // 2:n]
    assert 100 * np.sqrt(np.mean(err ** 2)) / 15.0 < 0.5  # as tests/test_demo_tracking.py measures it
    res = analyze_run(run)
    (row,) = [r for r in res.sines if r["start_sample"] == k0]
    assert row["tracking_rms_percent"] < 0.5 and row["phase_deg"] == pytest.approx(0.0, abs=1.0), row
    assert res.health["fault_count"] == 0
