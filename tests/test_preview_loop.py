"""The preview option through the loop (edges/commands.py, loop/handlers.py): reply, status, telemetry."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.numerics.preview import LinearChain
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
    assert on["end_sample"] - on["sample"] == off["end_sample"] - off["sample"] + info["ramp_samples"]
    sig = sink.signals()
    for reply, program in ((on, sine_program(5.0, 50.0, 1.0, 3, FS, preview=chain, range_um=model.output_range_um)),
                           (off, sine_program(5.0, 50.0, 1.0, 3, FS))):
        i0 = int(np.searchsorted(sig["sample"], reply["sample"]))
        n = program.n_samples
        want = np.array([program.value_at(j) for j in range(n)])
        np.testing.assert_allclose(sig["reference_um"][i0:i0 + n], want, atol=1e-12)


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
    err = sig["deflection_um"][i0 + j] - 7.5 * np.sin(2 * np.pi * 150.0 * j / FS)
    rms_percent = 100 * np.sqrt(np.mean(err ** 2)) / 15.0
    assert rms_percent < 1.5, rms_percent  # issue 12's target (39 % without preview on the paper's chain)
