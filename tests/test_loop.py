"""Tests of the control loop with the simulated cantilever and no Zenoh.

The loop runs unpaced in a thread; commands go through ``submit`` as the daemon's would,
and a memory sink keeps every block, so each test checks the signals sample by sample.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

from drivers.sim import create as create_sim
from piezo_hil.edges import telemetry as T
from piezo_hil.edges.commands import parse_command
from piezo_hil.edges.config import config_from_dict
from piezo_hil.loop import ControlLoop, _idle_kernel, _idle_kernel_py, _sensor_kernel, _sensor_kernel_py
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.numerics.shaping import shaper
from piezo_hil.testing import MemorySink, make_model

FS = 20_000.0
N = 20


def make_loop(config: dict | None = None, model: CompensationModel | None = None, driver=None,
              sink: MemorySink | None = None) -> tuple[ControlLoop, MemorySink]:
    base = {"pacing": {"enabled": False}, "limits": {"v_min": -45.0, "v_max": 45.0}}
    cfg = config_from_dict({**base, **(config or {})})
    sink = sink or MemorySink()
    loop = ControlLoop(cfg, driver or create_sim({}), model or make_model(), sink)
    return loop, sink


@contextlib.contextmanager
def running(loop: ControlLoop):
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        yield loop
    finally:
        loop.request_stop("test done")
        thread.join(30)
        assert not thread.is_alive(), "the loop did not stop"


def send(loop: ControlLoop, obj) -> dict:
    import json

    return loop.submit(parse_command(json.dumps(obj).encode(), loop.command_limits), timeout_s=10)


def assert_contiguous(sig):
    s = sig["sample"]
    assert s[0] == 0 and np.all(np.diff(s) == 1), "sample indices must be contiguous from 0"


def assert_within_limits(sig, v_min=-45.0, v_max=45.0, slew=400_000.0):
    v = sig["voltage_v"]
    assert v.min() >= v_min and v.max() <= v_max, f"voltage {v.min()}..{v.max()} outside [{v_min}, {v_max}]"
    dv = np.abs(np.diff(np.concatenate(([0.0], v))))
    assert dv.max() <= slew / FS * (1 + 1e-12), f"slew {dv.max()} V/sample > {slew / FS}"


# ----------------------------------------------------------------------------- kernels


def test_idle_kernel_ramps_linearly_to_zero_numba_equals_python():
    for kern in (_idle_kernel, _idle_kernel_py):
        v, ref, sh, fl = np.empty(10), np.empty(10), np.empty(10), np.empty(10, np.uint8)
        kern(8.0, 0, 4, 1.5, 2.5, T.FLAG_FAULT, T.FLAG_RAMPING, ref, sh, v, fl)
        np.testing.assert_allclose(v, [6.0, 4.0, 2.0, 0.0, 0, 0, 0, 0, 0, 0])
        assert fl[:4].tolist() == [T.FLAG_FAULT | T.FLAG_RAMPING] * 4 and fl[4:].tolist() == [T.FLAG_FAULT] * 6
        assert np.all(ref == 1.5) and np.all(sh == 2.5)


def test_sensor_kernel_counts_runs_across_blocks():
    for kern in (_sensor_kernel, _sensor_kernel_py):
        state = np.array([0.0, 0.0, np.nan, 0.0])
        flags = np.zeros(4, np.uint8)
        assert kern(np.array([1.0, np.nan, np.nan, 200.0]), -100.0, 100.0, 30.0, 3.0, 0.0, state, 16, flags) == 0
        assert flags.tolist() == [0, 16, 16, 16] and state[0] == 3
        flags[:] = 0
        assert kern(np.array([np.nan, 2.0, 2.0, 2.0]), -100.0, 100.0, 30.0, 3.0, 3.0, state, 16, flags) == 1
        assert state[0] == 0 and state[3] == 4 and flags.tolist() == [16, 0, 0, 0]
        assert kern(np.array([2.0, 3.0]), -100.0, 100.0, 30.0, 3.0, 3.0, state, 16, flags[:2]) == 2  # 2.0 four times
        # a valid sample beyond the envelope wins over both, and is not an invalid sample
        flags[:] = 0
        assert kern(np.array([1.0, -30.5, 1.0, 2.0]), -100.0, 100.0, 30.0, 3.0, 0.0, state, 16, flags) == 3
        assert flags.tolist() == [0, 0, 0, 0]


# ----------------------------------------------------------------------------- the chain


def test_arm_is_bumpless_and_a_step_gives_the_expected_reference_and_shaped_signal():
    loop, sink = make_loop()
    with running(loop):
        arm = send(loop, {"type": "arm", "label": "step"})
        assert arm["ok"] and arm["state"] == "armed" and arm["reference_um"] == 0.0
        step = send(loop, {"type": "step", "target_um": 10.0})
        assert step["ok"] and step["sample"] > arm["sample"]
        k0 = step["sample"]
        sink.wait_for_sample(k0 + 2000)
    sig = sink.signals()
    assert_contiguous(sig)
    i0 = int(np.searchsorted(sig["sample"], k0))
    ia = int(np.searchsorted(sig["sample"], arm["sample"]))
    ref, shaped, volt = sig["reference_um"], sig["shaped_um"], sig["voltage_v"]
    assert np.all(ref[ia:i0] == 0.0) and np.all(ref[i0:i0 + 2000] == 10.0)
    assert np.all(np.abs(volt[ia:i0]) < 1e-9), "arming must not move the output"
    # ZVD design: three impulses 1 : 2K : K^2 at 0, T/2, T (independent formula)
    K = np.exp(-0.029 * np.pi / np.sqrt(1 - 0.029**2))
    period = 2 * np.pi / (3092.0 * np.sqrt(1 - 0.029**2))
    delay = int(np.ceil(period * FS))
    assert shaped[i0 - 1] == 0.0
    assert shaped[i0] == pytest.approx(10.0 / (1 + K) ** 2, abs=10.0 * 0.05)
    assert np.all(np.diff(shaped[i0:i0 + delay + 2]) >= -1e-12), "a ZVD-shaped step rises monotonically"
    np.testing.assert_allclose(shaped[i0 + delay + 1:i0 + 2000], 10.0, atol=1e-9)
    assert np.all(sig["flags"][ia:i0 + 2000] & T.FLAG_ARMED)
    assert_within_limits(sig)


def test_pi_inverse_output_reproduces_the_shaped_reference_through_the_model():
    model = make_model()
    loop, sink = make_loop(model=model)
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "sine", "amplitude_um": 6.0, "frequency_hz": 50.0, "offset_um": 2.0, "cycles": 2,
                         "preview": False})["sample"]
        sink.wait_for_sample(k0 + 1000)
    sig = sink.signals()
    j = np.arange(800)
    i0 = int(np.searchsorted(sig["sample"], k0))
    np.testing.assert_allclose(sig["reference_um"][i0:i0 + 800], 2.0 + 6.0 * np.sin(2 * np.pi * 50 * j / FS), atol=1e-12)
    # the direct model driven by the commanded voltage gives back the shaped reference
    armed = np.flatnonzero(sig["flags"] & T.FLAG_ARMED)
    end = armed[-1] + 1  # before the shutdown ramp
    assert not np.any(sig["flags"][:end] & (T.FLAG_VOLTAGE_CLAMPED | T.FLAG_SLEW_LIMITED))
    y = model.pi.run(sig["voltage_v"][:end])
    np.testing.assert_allclose(y, sig["shaped_um"][:end], atol=1e-9)


def test_linear_mode_uses_the_gain_and_the_limits_hold_sample_by_sample():
    model = make_model(gain_um_per_v=0.2)  # 15 um needs 75 V: beyond the 45 V limit
    loop, sink = make_loop(model=model, config={"compensation": {"hysteresis_compensation": False, "shaper": "none"}})
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": 15.0})["sample"]
        sink.wait_for_sample(k0 + 200)
        k1 = send(loop, {"type": "step", "target_um": 4.0})["sample"]
        sink.wait_for_sample(k1 + 200)
    sig = sink.signals()
    assert_within_limits(sig)
    i0 = int(np.searchsorted(sig["sample"], k0))
    i1 = int(np.searchsorted(sig["sample"], k1))
    v = sig["voltage_v"]
    assert v[i0] == pytest.approx(20.0) and sig["flags"][i0] & T.FLAG_SLEW_LIMITED  # 20 V per sample
    assert np.all(v[i0 + 2:i1] == 45.0) and np.all(sig["flags"][i0 + 2:i1] & T.FLAG_VOLTAGE_CLAMPED)
    np.testing.assert_allclose(v[i1 + 2:i1 + 200], 4.0 / 0.2)
    end = np.flatnonzero(sig["flags"] & T.FLAG_ARMED)[-1] + 1
    np.testing.assert_allclose(v[i1 + 2:end], sig["shaped_um"][i1 + 2:end] / 0.2)


def test_trajectory_is_followed_then_held():
    loop, sink = make_loop()
    with running(loop):
        send(loop, {"type": "arm"})
        reply = send(loop, {"type": "trajectory", "points_um": [0.0, 5.0, -5.0, 1.0], "sample_rate_hz": 1000.0,
                             "preview": False})
        assert reply["ok"] and reply["end_sample"] - reply["sample"] == 61
        sink.wait_for_sample(reply["end_sample"] + 100)
    sig = sink.signals()
    i0 = int(np.searchsorted(sig["sample"], reply["sample"]))
    expect = np.interp(np.arange(161) / FS, [0.0, 0.001, 0.002, 0.003], [0.0, 5.0, -5.0, 1.0])
    np.testing.assert_allclose(sig["reference_um"][i0:i0 + 161], expect, atol=1e-12)


# ----------------------------------------------------------------------------- commands


def test_bad_commands_change_nothing():
    loop, sink = make_loop()
    with running(loop):
        r = send(loop, {"type": "step", "target_um": 5.0})
        assert not r["ok"] and "refused in state 'disarmed': send arm first" in r["error"]
        send(loop, {"type": "arm"})
        before = loop.status()
        for bad in ({"type": "run_start", "label": "x"},):
            pass
        r = send(loop, {"type": "shaper", "name": "zv", "zeta": 0.5})
        assert r["ok"] is True  # the edge of the bound is accepted
        r = send(loop, {"type": "reload_model", "path": "/nonexistent/m.json"})
        assert not r["ok"] and "refused in state 'armed': disarm first" in r["error"]
        r = send(loop, {"type": "reload_model", "path": "configs/daemon_sim.json"})
        assert not r["ok"]
        after = loop.status()
        assert after["state"] == before["state"] == "armed"
        assert after["model"] == before["model"]
    recorded = [c["reply"]["ok"] for c in sink.commands]
    assert recorded.count(False) >= 3, "refused commands are recorded with their reply"


def test_queue_overflow_is_shed_with_a_counted_reason_and_timeouts_withdraw_the_command():
    loop, sink = make_loop({"commands": {"queue_size": 3}})
    step = parse_command(b'{"type": "status"}', loop.command_limits)
    pending = [loop.submit_nowait(step) for _ in range(5)]  # the loop is not running yet
    shed = [p.reply for p in pending if p.done()]
    assert len(shed) == 2 and all("shed: command queue full (3 waiting" in r["error"] for r in shed)
    # a command that times out is withdrawn: applying it later must not happen
    late = pending[0].wait(0.01)
    assert not late["ok"] and late["error"].startswith("timeout")
    with running(loop):
        assert pending[1].wait(10)["ok"] and pending[2].wait(10)["ok"]
        st = send(loop, {"type": "status"})
    assert st["loop"]["commands"]["shed"] == 2 and st["loop"]["commands"]["shed_reasons"] == {"queue_full": 2}
    assert st["loop"]["commands"]["timeouts"] == 1


def test_run_start_and_stop_cut_runs_without_a_gap():
    loop, sink = make_loop()
    with running(loop):
        send(loop, {"type": "arm", "label": "base"})
        a = send(loop, {"type": "run_start", "label": "zvd_test"})
        assert a["ok"] and a["closed"] == "mem://base/1" and a["run"] == "mem://zvd_test/2"
        b = send(loop, {"type": "run_stop"})
        assert b["ok"] and b["label"] == "base"
        d = send(loop, {"type": "disarm"})
        sink.wait_for_sample(d["ramp_end_sample"] + 100)
    runs = sink.runs
    assert [r["label"] for r in runs] == ["base", "zvd_test", "base"]
    assert runs[1]["first"] == runs[0]["last"] + 1 == a["sample"]
    assert runs[2]["first"] == runs[1]["last"] + 1 == b["sample"]
    assert runs[2]["last"] == d["ramp_end_sample"] - 1 + (d["ramp_end_sample"] % N and N - d["ramp_end_sample"] % N)
    assert runs[2]["reason"] == "disarm"
    assert runs[0]["models"]["compensation"]["pi"]["weights"][0] == 0.24


def test_arm_refused_when_recording_cannot_start():
    loop, sink = make_loop(sink=MemorySink(fail_open=True))
    with running(loop):
        r = send(loop, {"type": "arm"})
        assert not r["ok"] and "not writable" in r["error"]
        assert loop.status()["state"] == "disarmed"
    assert np.all(sink.signals()["voltage_v"] == 0.0)


# ----------------------------------------------------------------------------- faults


def test_sensor_dropout_faults_and_ramps_to_zero_within_the_configured_time():
    driver = create_sim({})
    loop, sink = make_loop(driver=driver, config={"safety": {"ramp_ms": 10.0}})
    ramp_n = 200
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": 12.0})["sample"]
        sink.wait_for_sample(k0 + 400)
        driver.inject("sensor_dropout", start_sample=loop.sample + 20_000, duration_samples=400)
        deadline = time.monotonic() + 10
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert loop.state == "fault"
        fault = sink.faults[0]
        sink.wait_for_sample(fault["sample"] + ramp_n + 1000)
        status = send(loop, {"type": "status"})
        assert status["state"] == "fault" and "consecutive invalid sensor samples" in status["fault"]["cause"]
        again = send(loop, {"type": "arm"})
        assert again["ok"], again  # the dropout is over: re-arm works
    sig = sink.signals()
    assert_within_limits(sig)
    i_f = int(np.searchsorted(sig["sample"], fault["sample"]))
    v = sig["voltage_v"]
    end = i_f + N + ramp_n  # the ramp starts at the next block and lasts ramp_ms
    assert abs(v[i_f]) > 10.0
    assert np.all(v[end:end + 500] == 0.0), "0 V within the configured ramp time"
    steps = np.diff(v[i_f + N - 1:end])
    assert np.all(steps <= 0) and np.ptp(steps) < 1e-9, "a linear ramp"
    assert np.all(sig["flags"][i_f + N:end] & T.FLAG_RAMPING) and np.all(sig["flags"][i_f + N:end] & T.FLAG_FAULT)
    assert np.all(sig["flags"][i_f:i_f + N] & T.FLAG_SENSOR_INVALID)


def test_write_error_keeps_indices_contiguous_counts_lost_samples_and_rearms():
    driver = create_sim({})
    loop, sink = make_loop(driver=driver)
    with running(loop):
        send(loop, {"type": "arm"})
        send(loop, {"type": "step", "target_um": 8.0})
        driver.inject("write_error", start_sample=loop.sample + 20_000)
        deadline = time.monotonic() + 10
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert sink.faults and sink.faults[0]["kind"] == "driver" and "write_block failed" in sink.faults[0]["cause"]
        time.sleep(0.02)  # the loop retries the refused block once per block period
        refused = send(loop, {"type": "arm"})
        assert not refused["ok"] and "refused" in refused["error"]
        driver.clear_faults("write_error")
        sink.wait_for_sample(sink.faults[0]["sample"] + 2000)
        assert send(loop, {"type": "arm"})["ok"]
        st = loop.stats()
    assert st["driver_errors"] >= 2 and st["lost_samples"] == N * st["driver_errors"]
    sig = sink.signals()
    assert_contiguous(sig)
    assert_within_limits(sig)


class StallingDriver:
    """The sim driver with one stall of ``stall_s`` in the block at ``at_sample`` (a VM stall)."""

    def __init__(self, stall_s: float, at_sample: int) -> None:
        self.inner = create_sim({})
        self.name, self.self_clocked = "stalling-sim", False
        self.stall_s, self.at = stall_s, at_sample

    def open(self, fs, n):
        self.inner.open(fs, n)

    def close(self):
        self.inner.close()

    def write_block(self, k, v):
        if k == self.at:
            time.sleep(self.stall_s)
        self.inner.write_block(k, v)

    def read_block(self, k, out):
        self.inner.read_block(k, out)

    def health(self):
        return self.inner.health()


@pytest.mark.parametrize("action", ["fault", "resync"])
def test_overrun_beyond_the_buffer_is_counted_and_handled_by_policy(action):
    cfg = {"pacing": {"enabled": True}, "overrun": {"buffer_ms": 5.0, "action": action},
           "watchdog": {"io_timeout_ms": 1000.0}}
    loop, sink = make_loop(cfg, driver=StallingDriver(0.05, 4000))
    with running(loop):
        send(loop, {"type": "arm"})
        sink.wait_for_sample(6000)
        st = loop.stats()
        state = loop.state
    assert st["overruns"] >= 1 and st["lost_samples"] >= 0.03 * FS, st
    assert state == ("fault" if action == "fault" else "armed")
    if action == "fault":
        assert sink.faults[0]["kind"] == "overrun" and "beyond overrun.buffer_ms = 5.0" in sink.faults[0]["cause"]
    else:
        assert any(e["event"] == "overrun" for e in sink.events)
    assert_contiguous(sink.signals())


def test_real_time_pacing_never_runs_ahead_of_the_clock():
    loop, sink = make_loop({"pacing": {"enabled": True}})
    with running(loop):
        sink.wait_for_sample(10 * N, timeout_s=30)  # past the start-up (kernels may compile)
        time.sleep(0.3)
        st = loop.stats()
    assert st["pacing"] == "software"
    # the clock starts after the first block, which runs at once
    assert st["sample"] <= st["elapsed_s"] * FS + 2 * N, "a paced loop cannot produce samples faster than real time"
    assert st["sample"] >= 10 * N
    assert st["lateness_us"]["p50"] is not None and st["worst_lateness_us"] >= 0.0


def test_stop_while_armed_ramps_to_zero_and_closes_the_run():
    loop, sink = make_loop()
    with running(loop):
        send(loop, {"type": "arm"})
        send(loop, {"type": "step", "target_um": 10.0})
        time.sleep(0.05)
    sig = sink.signals()
    assert sig["voltage_v"][-1] == 0.0 and abs(sig["voltage_v"]).max() > 10.0
    assert sink.runs[-1]["reason"] == "shutdown" and sink.runs[-1]["last"] == sig["sample"][-1]
    assert_within_limits(sig)


def test_config_errors_fail_before_the_loop_runs():
    from piezo_hil.errors import ConfigError

    cfg = config_from_dict({"compensation": {"shaper": "nope"}})
    with pytest.raises(ConfigError, match="compensation.shaper: unknown shaper name 'nope'"):
        ControlLoop(cfg, create_sim({}), make_model())


def test_status_reports_state_shaper_model_and_stats():
    loop, sink = make_loop()
    with running(loop):
        st = send(loop, {"type": "status"})
        sh = send(loop, {"type": "shaper", "name": "zv"})
        st2 = send(loop, {"type": "status"})
    assert st["ok"] and st["state"] == "disarmed" and st["shaper"]["name"] == "zvd"
    expected = shaper("zv", 3092.0, 0.029)
    assert sh["shaper"]["impulses"] == 2 and sh["shaper"]["duration_s"] == pytest.approx(expected.duration)
    assert st2["shaper"]["name"] == "zv"
    assert st["model"]["output_range_um"] == [-15.0, 15.0] and st["limits"]["v_max"] == 45.0
    assert st["loop"]["lost_samples"] == 0 and st["driver"]["name"] == "sim"
    rec = [c for c in sink.commands if c["command"]["type"] == "status"][0]
    assert set(rec["reply"]) == {"ok", "sample", "state"}, "status replies are recorded abbreviated"


class PreparingSink(MemorySink):
    """A sink that creates runs ahead of the loop, as the daemon's does."""

    def __init__(self) -> None:
        super().__init__()
        self.prepared: list[dict] = []
        self.discarded: list[dict] = []
        self.threads: list[str] = []

    def prepare_run(self, label, models):
        self.threads.append(threading.current_thread().name)
        token = {"label": label, "n": len(self.prepared) + 1}
        self.prepared.append(token)
        return token

    def open_run(self, label, first_sample, models, prepared=None):
        assert prepared is not None, "the loop must use the prepared run"
        self.runs.append({"label": label, "first": first_sample, "last": None, "models": models})
        return f"mem://{label}/{prepared['n']}"

    def discard_run(self, prepared):
        self.discarded.append(prepared)


def test_runs_are_prepared_off_the_loop_thread_and_discarded_when_unused():
    driver = create_sim({})
    loop, sink = make_loop(driver=driver, sink=PreparingSink())
    with running(loop):
        arm = send(loop, {"type": "arm", "label": "a"})
        assert arm.get("run") == "mem://a/1", arm
        assert send(loop, {"type": "arm"})["note"] == "already armed"  # nothing prepared
        cut = send(loop, {"type": "run_start", "label": "b"})
        assert cut["run"] == "mem://b/2"
        d = send(loop, {"type": "disarm"})
        sink.wait_for_sample(d["ramp_end_sample"] + 100)
        driver.inject("sensor_dropout", start_sample=loop.sample + 20_000, duration_samples=100_000)
        sink.wait_for_sample(loop.sample + 21_000)
        refused = send(loop, {"type": "arm", "label": "c"})
        assert not refused["ok"] and "sensor" in refused["error"]
    assert [p["label"] for p in sink.prepared] == ["a", "b", "c"]
    assert sink.discarded == [sink.prepared[2]], "the refused arm's run is discarded"
    assert all(name != "loop" for name in sink.threads) and "MainThread" in sink.threads


def test_at_most_max_per_block_commands_are_applied_per_block():
    loop, sink = make_loop({"commands": {"max_per_block": 2}})
    status = parse_command(b'{"type": "status"}', loop.command_limits)
    pending = [loop.submit_nowait(status) for _ in range(5)]
    with running(loop):
        samples = [p.wait(10)["sample"] for p in pending]
    assert samples == [0, 0, N, N, 2 * N]


class ClockedDriver(StallingDriver):
    """The sim behind a sample clock of its own: read_block returns when the block's last
    sample has been acquired (as a DAQ board's does)."""

    def __init__(self) -> None:
        super().__init__(0.0, -1)
        self.name = "clocked-sim"
        self.self_clocked = False  # learnt at open, as the remote driver does

    def open(self, fs, n):
        super().open(fs, n)
        self.self_clocked = True
        self.fs, self.t0, self.k0 = fs, None, 0

    def read_block(self, k, out):
        if self.t0 is None:
            self.t0, self.k0 = time.monotonic(), k
        due = self.t0 + (k - self.k0 + len(out)) / self.fs
        while time.monotonic() < due:
            time.sleep(max(0.0, min(due - time.monotonic(), 0.0005)))
        super().read_block(k, out)


def test_a_self_clocked_driver_paces_the_loop():
    loop, sink = make_loop({"pacing": {"enabled": False}}, driver=ClockedDriver())
    with running(loop):
        sink.wait_for_sample(10 * N, timeout_s=30)
        send(loop, {"type": "arm"})
        time.sleep(0.3)
        st = loop.stats()
    assert st["pacing"] == "driver", "the driver's clock, whatever pacing.enabled says"
    assert st["sample"] <= st["elapsed_s"] * FS + 3 * N, "the loop cannot outrun the driver's clock"
    assert st["lateness_us"]["p50"] is not None


# ----------------------------------------------------------------------------- reload_model (issue 9, findings 7, 8)


def _model_file(folder, name: str = "m.json", **changes):
    import dataclasses

    from piezo_hil.edges.modelfile import save_model

    folder.mkdir(parents=True, exist_ok=True)
    return save_model(dataclasses.replace(make_model(), **changes), folder / name)


def test_reload_model_is_refused_while_armed_before_the_file_is_read_and_bounded_in_size(tmp_path, monkeypatch):
    """Finding 7: the armed check comes first, the file size is bounded, parsing happens on the
    caller's thread, and a state change while the file is read is caught when applied."""
    import piezo_hil.loop.handlers as loop_module

    reads: list[str] = []
    real_load = loop_module.load_model

    def spy(path, **kw):
        reads.append(threading.current_thread().name)
        return real_load(path, **kw)

    monkeypatch.setattr(loop_module, "load_model", spy)
    path = _model_file(tmp_path, gain_um_per_v=0.3)
    loop, sink = make_loop({"commands": {"model_dir": str(tmp_path), "max_model_bytes": 4096}})
    loop_thread = threading.Thread(target=loop.run, name="the-loop", daemon=True)
    loop_thread.start()
    try:
        assert send(loop, {"type": "arm"})["ok"]
        r = send(loop, {"type": "reload_model", "path": str(path)})
        assert r == {"ok": False, "error": "reload_model: refused in state 'armed': disarm first"}
        assert reads == [], "the file was read although the loop was armed"
        d = send(loop, {"type": "disarm"})
        sink.wait_for_sample(d["ramp_end_sample"] + 2 * N)
        # too large: refused naming the bound
        big = tmp_path / "big.json"
        big.write_text(path.read_text()[:-1] + ', "pad": "' + "x" * 5000 + '"}')
        r = send(loop, {"type": "reload_model", "path": str(big)})
        assert r["ok"] is False and r["error"] == (f"reload_model: model file {big}: larger than "
                                                   "commands.max_model_bytes = 4096 bytes")
        assert loop.model.gain_um_per_v == 0.375
        # the loop arms while the file is being read: the reload is refused when applied
        def arm_meanwhile(p, **kw):
            model = spy(p, **kw)
            assert send(loop, {"type": "arm"})["ok"]
            return model

        monkeypatch.setattr(loop_module, "load_model", arm_meanwhile)
        r = send(loop, {"type": "reload_model", "path": str(path)})
        assert r["ok"] is False and "refused in state 'armed': disarm first" in r["error"] and "sample" in r
        assert loop.model.gain_um_per_v == 0.375
        assert reads and "the-loop" not in reads, reads  # parsed on the submitting thread
        d = send(loop, {"type": "disarm"})
        sink.wait_for_sample(d["ramp_end_sample"] + 2 * N)
        monkeypatch.setattr(loop_module, "load_model", spy)
        assert send(loop, {"type": "reload_model", "path": str(path)})["ok"]
        assert loop.model.gain_um_per_v == 0.3
    finally:
        loop.request_stop("test done")
        loop_thread.join(30)


def test_reload_model_reads_only_the_model_folder_and_reveals_nothing(tmp_path):
    """Finding 8: no file content in any error, one message for missing / unreadable / not a
    file, and no path outside commands.model_dir (symlinks resolved)."""
    import os

    folder = tmp_path / "models"
    _model_file(folder, "good.json", gain_um_per_v=0.3)
    outside = _model_file(tmp_path / "elsewhere", "outside.json")
    (folder / "secret.json").write_text('{"db_password": "hunter2", "format": "hunter3"}')
    (folder / "dir.json").mkdir()
    (folder / "dangling.json").symlink_to(folder / "nowhere.json")
    (folder / "link.json").symlink_to(outside)
    os.mkfifo(folder / "fifo.json")  # opening it for reading would block: refused without opening it so
    loop, sink = make_loop({"commands": {"model_dir": str(folder)}})
    with running(loop):
        r = send(loop, {"type": "reload_model", "path": str(folder / "secret.json")})
        assert r["ok"] is False and "hunter" not in r["error"] and "db_password" not in r["error"], r
        assert "a field that is not part of the model format" in r["error"]
        errors = {}
        for name in ("missing.json", "dir.json", "dangling.json", "fifo.json"):
            r = send(loop, {"type": "reload_model", "path": str(folder / name)})
            errors[name] = r["error"].replace(name, "X")
        assert set(errors.values()) == {f"reload_model: cannot read model file {folder / 'X'}"}, errors
        for path in (str(outside), str(folder / "link.json"), str(folder / ".." / "elsewhere" / "outside.json"),
                     "../elsewhere/outside.json"):
            r = send(loop, {"type": "reload_model", "path": path})
            assert r["ok"] is False and r["error"] == (
                f"reload_model: path = {path!r} is outside commands.model_dir = {str(folder)!r} (symlinks "
                "resolved); reload_model reads model files from there only"), r
        assert loop.model.gain_um_per_v == 0.375
        r = send(loop, {"type": "reload_model", "path": "good.json"})  # relative: from the model folder
        assert r["ok"] and r["model"]["path"] == str(folder / "good.json") and r["model"]["gain_um_per_v"] == 0.3
        assert loop.status()["limits"]["model_dir"] == str(folder)
    assert not any("hunter" in repr(c) for c in sink.commands)


def test_reload_model_without_a_model_folder_reads_nothing_but_the_configured_model_comes_back(tmp_path):
    path = _model_file(tmp_path / "a", "start.json")
    other = _model_file(tmp_path / "a", "other.json", gain_um_per_v=0.3)
    cfg = config_from_dict({"pacing": {"enabled": False}, "commands": {"model_dir": str(tmp_path / "b")}})
    loop = ControlLoop(cfg, create_sim({}), make_model(), MemorySink(), model_path=str(path))
    with running(loop):
        assert "is outside commands.model_dir" in send(loop, {"type": "reload_model", "path": str(other)})["error"]
        assert send(loop, {"type": "reload_model", "path": str(path)})["ok"]  # the daemon's own model
    loop, _ = make_loop()  # no model file and no folder configured
    with running(loop):
        r = send(loop, {"type": "reload_model", "path": str(path)})
        assert r["error"] == ("reload_model: path: no model folder is configured (commands.model_dir, or model); "
                              "reload_model reads no file")


# ----------------------------------------------------------------------------- bumpless switching (issue 9, finding 6)


def _resonance_amplitude(y: np.ndarray, f_hz: float) -> float:
    """Amplitude (um) of the component of ``y`` at ``f_hz``: least squares with an affine trend."""
    t = np.arange(y.shape[0]) / FS
    basis = np.column_stack([np.sin(2 * np.pi * f_hz * t), np.cos(2 * np.pi * f_hz * t), np.ones_like(t), t])
    c = np.linalg.lstsq(basis, y, rcond=None)[0]
    return float(np.hypot(c[0], c[1]))


def _max_inverse_slope_v_per_um(model: CompensationModel, hysteresis: bool) -> float:
    """The compensator's steepest slope: 1 / (smallest partial sum of the PI weights), or 1 / gain."""
    return 1.0 / float(np.min(np.cumsum(model.pi.weights))) if hysteresis else 1.0 / model.gain_um_per_v


@pytest.mark.parametrize("before, after", [(False, True), (True, False)], ids=["on", "off"])
def test_switching_hysteresis_compensation_while_armed_is_bumpless(before, after):
    """Holding 0 um after a 15 um sine, switching the PI inverse gave a 6.83 V step in one sample
    and 0.87 um of ringing at the resonance. Now the voltage moves no faster than the transfer's
    fade allows, the resonance stays quiet, and the compensator's state is the actuator's."""
    from piezo_hil.edges.modelfile import load_model
    from piezo_hil.paths import config_path

    model = load_model(config_path("model_sim.json"))
    loop, sink = make_loop({"compensation": {"hysteresis_compensation": before, "shaper": "zvd", "chain": "paper"}}, model=model)
    with running(loop):
        send(loop, {"type": "arm"})
        sine = send(loop, {"type": "sine", "amplitude_um": 14.5, "frequency_hz": 5.0, "cycles": 1.25, "preview": False})  # in the range
        sink.wait_for_sample(sine["end_sample"] + 4000)
        hold = send(loop, {"type": "step", "target_um": 0.0})
        sink.wait_for_sample(hold["sample"] + 4000)
        switch = send(loop, {"type": "hysteresis_compensation", "enabled": after})
        n = 400  # compensation.transfer_ms = 20 ms
        sink.wait_for_sample(switch["sample"] + n + 2000)
    sig = sink.signals()
    i = int(np.searchsorted(sig["sample"], switch["sample"]))
    v, y, shaped = sig["voltage_v"], sig["deflection_um"], sig["shaped_um"]
    assert np.all(np.diff(v[i - 2000:i]) == 0.0)  # holding: the voltage was constant before the switch
    # what the new compensator must be asked for to keep the voltage, minus the reference
    now_um = model.pi.run(v[:i])[-1] if after else v[i - 1] * model.gain_um_per_v
    offset = now_um - shaped[i - 1]
    assert 1.0 < abs(offset) < 5.0  # the remanence the two compensators disagree about
    # the fastest the fade moves the compensator's input, through its steepest slope
    fade_v = np.pi / 2 * abs(offset) / n * _max_inverse_slope_v_per_um(model, after)
    steps = np.abs(np.diff(v[i - 1:i + n + 2000]))
    assert steps.max() <= 1.05 * fade_v, f"{steps.max():.3f} V in one sample, the fade allows {fade_v:.3f} V"
    assert fade_v < 400_000.0 / FS / 100  # well below the slew limit (20 V per sample)
    f_n = model.dynamics.omega_n / (2 * np.pi)
    during, after_fade = _resonance_amplitude(y[i:i + n], f_n), _resonance_amplitude(y[i + n:i + 2 * n], f_n)
    assert during < 0.05 and after_fade < 0.01, (during, after_fade)
    # the compensator's state is carried: from the switch on, the compensator's input (the shaped
    # signal, fade included) is what it asked of the actuator
    end = i + n + 2000
    if after:
        np.testing.assert_allclose(model.pi.run(v[:end])[i:], shaped[i:end], atol=1e-9)
    else:
        np.testing.assert_allclose(v[i:end] * model.gain_um_per_v, shaped[i:end], atol=1e-9)
    np.testing.assert_allclose(shaped[i + n:end], 0.0, atol=1e-12)  # the fade is over: the reference again
    assert switch["transfer_samples"] == n and switch["transfer_offset_um"] == pytest.approx(offset, abs=1e-9)


def test_switching_the_shaper_while_moving_is_bumpless():
    """zvd -> zvdd mid-sine gave a 3.7 V step (the shapers' outputs differ by their delays)."""
    from piezo_hil.edges.modelfile import load_model
    from piezo_hil.paths import config_path

    model = load_model(config_path("model_sim.json"))
    loop, sink = make_loop({"compensation": {"shaper": "zvd"}}, model=model)
    with running(loop):
        send(loop, {"type": "arm"})
        sine = send(loop, {"type": "sine", "amplitude_um": 14.0, "frequency_hz": 20.0, "cycles": 40})
        sink.wait_for_sample(sine["sample"] + 2000)
        switch = send(loop, {"type": "shaper", "name": "zvdd"})
        sink.wait_for_sample(switch["sample"] + 1000)
        assert switch["sample"] + 1000 < sine["end_sample"]
    sig = sink.signals()
    i = int(np.searchsorted(sig["sample"], switch["sample"]))
    v = sig["voltage_v"]
    usual = np.abs(np.diff(v[i - 2000:i])).max()  # the sine's per-sample change
    steps = np.abs(np.diff(v[i - 1:i + 1000]))
    assert steps.max() <= 1.1 * usual + 0.05, (steps.max(), usual)


# ----------------------------------------------------------------------------- shaper bounds, non-finite faults (issue 9)


def submit_unchecked(loop: ControlLoop, obj) -> dict:
    """A command past the parser's rig bounds (as a client of another build could send): the loop checks again."""
    import json

    return loop.submit(parse_command(json.dumps(obj).encode()), timeout_s=10)


def assert_finite_and_armed(loop, sink, k0):
    sink.wait_for_sample(k0 + 4000)
    assert loop.state == "armed" and not sink.faults, sink.faults
    sig = sink.signals()
    for name in ("shaped_um", "voltage_v", "deflection_um"):
        assert np.all(np.isfinite(sig[name])), name
    assert np.abs(sig["deflection_um"]).max() < 15.0 * 1.2
    assert_within_limits(sig)


@pytest.mark.parametrize("omega", [1e-300, 1e-15, 0.001, 1e-6, 1e300])
def test_a_shaper_outside_its_band_is_refused_and_the_output_stays_finite(omega):
    """Finding 1 (1e-300: delays overflowed, the kernel read outside its ring, NaN and rail-to-rail
    swings) and finding 2 (0.001: a 1 GB history filled on the loop thread; 1e-6: MemoryError)."""
    loop, sink = make_loop()
    with running(loop):
        send(loop, {"type": "arm"})
        send(loop, {"type": "step", "target_um": 5.0})
        r = submit_unchecked(loop, {"type": "shaper", "name": "zvd", "omega_n_rad_s": omega})
        assert not r["ok"] and f"omega_n_rad_s = {omega!r} rad/s is outside [773, 12368] rad/s" in r["error"], r
        assert "internal error" not in r["error"]
        k0 = loop.sample
        with pytest.raises(Exception, match="omega_n_rad_s"):  # the parser with the rig's limits says the same
            send(loop, {"type": "shaper", "name": "zvd", "omega_n_rad_s": omega})
        assert_finite_and_armed(loop, sink, k0)
        assert loop.status()["shaper"]["name"] == "zvd" and loop.status()["shaper"]["omega_n_rad_s"] == 3092.0


def test_a_shaper_longer_than_the_configured_history_is_refused():
    loop, sink = make_loop({"compensation": {"max_shaper_delay_ms": 2.5}})  # zvd lasts 2.03 ms, zvdd 3.05 ms
    assert loop._shaper_stage.history == 52
    with running(loop):
        send(loop, {"type": "arm"})
        r = send(loop, {"type": "shaper", "name": "zvdd"})
        assert not r["ok"] and ("shaper 'zvdd' at omega_n_rad_s = 3092.0, zeta = 0.029 lasts 3.049 ms, more than "
                                "compensation.max_shaper_delay_ms = 2.5 ms") in r["error"], r
        assert send(loop, {"type": "shaper", "name": "zv"})["ok"]
        assert_finite_and_armed(loop, sink, loop.sample)


def test_an_out_of_band_shaper_in_the_config_is_refused_at_start():
    from piezo_hil.errors import ConfigError

    for comp, match in (({"omega_n_rad_s": 1e-300}, r"omega_n_rad_s = 1e-300 rad/s is outside \[773, 12368\]"),
                        ({"zeta": 0.9}, r"zeta = 0.9 is outside \[0, 0.5\]"),
                        ({"max_shaper_delay_ms": 1.0}, r"lasts 2.033 ms, more than compensation.max_shaper_delay_ms")):
        with pytest.raises(ConfigError, match="compensation.shaper: .*" + match):
            ControlLoop(config_from_dict({"compensation": comp}), create_sim({}), make_model())


def test_shaper_stages_are_built_off_the_loop_thread(monkeypatch):
    """Finding 2: designing the shaper and allocating its history ran on the loop thread."""
    import piezo_hil.stages.shaper as mod

    built: list[str] = []
    init = mod.ShaperStage.__init__

    def recording_init(self, *args, **kwargs):
        built.append(threading.current_thread().name)
        init(self, *args, **kwargs)

    monkeypatch.setattr(mod.ShaperStage, "__init__", recording_init)
    loop, sink = make_loop()
    thread = threading.Thread(target=loop.run, daemon=True, name="the-loop")
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not loop.running and time.monotonic() < deadline:
            time.sleep(0.001)
        del built[:]  # the start-up's (the kernels' warm-up): from now on, only commands build stages
        for name in ("zv", "ei", "3hump_ei", "none"):
            assert send(loop, {"type": "shaper", "name": name})["ok"]  # disarmed
        send(loop, {"type": "arm"})
        send(loop, {"type": "step", "target_um": 5.0})
        for name in ("zvdd", "mzv", "zvd"):
            assert send(loop, {"type": "shaper", "name": name, "omega_n_rad_s": 3000.0})["ok"]  # armed
        k0 = loop.sample
    finally:
        loop.request_stop("test done")
        thread.join(30)
    assert built == ["MainThread"] * 7, f"stages built on the loop thread: {built}"
    sig = sink.signals()
    i0 = int(np.searchsorted(sig["sample"], k0))
    np.testing.assert_allclose(sig["shaped_um"][i0 - 200:i0], 5.0, atol=1e-9)  # the switches were bumpless


def test_a_non_finite_chain_output_faults_and_ramps_to_zero_from_that_block():
    """A nan anywhere in the chain: on main the limiter held the last voltage and the loop stayed armed."""
    loop, sink = make_loop({"safety": {"ramp_ms": 10.0}})
    ramp_n = 200
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": 12.0})["sample"]
        sink.wait_for_sample(k0 + 400)
        loop._shaper_stage.kernel_args[1][0] = np.nan  # a stage gone wrong (the first tap's weight)
        deadline = time.monotonic() + 10
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert loop.state == "fault"
        fault = sink.faults[0]
        sink.wait_for_sample(fault["sample"] + ramp_n + 1000)
    assert fault["kind"] == "non_finite" and fault["cause"].startswith("shaped reference = nan at sample "), fault
    assert f"the output ramps to 0 V from sample {fault['sample']}" in fault["cause"]
    sig = sink.signals()
    assert_within_limits(sig)
    for name in ("reference_um", "shaped_um", "voltage_v", "deflection_um"):
        assert np.all(np.isfinite(sig[name])), name
    i_f = int(np.searchsorted(sig["sample"], fault["sample"]))
    v = sig["voltage_v"]
    assert abs(v[i_f - 1]) > 10.0 and fault["voltage_v"] == v[i_f - 1]
    steps = np.diff(v[i_f - 1:i_f + ramp_n])
    assert np.all(steps < 0) and np.ptp(steps) < 1e-9, "a linear ramp from the faulty block's first sample"
    assert np.all(v[i_f + ramp_n - 1:i_f + ramp_n + 500] == 0.0), "0 V within the configured ramp time"
    assert np.all(sig["flags"][i_f:i_f + ramp_n] & T.FLAG_RAMPING) and np.all(sig["flags"][i_f:] & T.FLAG_FAULT)
    np.testing.assert_array_equal(sig["shaped_um"][i_f:], sig["reference_um"][i_f:])


def test_a_path_that_excites_the_resonance_faults_at_the_deflection_envelope():
    """Issue 9: a trajectory switching +-15 um every half resonance period with shaper none was accepted
    and drove the deflection past +-100 um, each out-of-range run too short for the invalid-sample count."""
    loop, sink = make_loop({"safety": {"ramp_ms": 10.0}})
    limit = 2.0 * max(abs(x) for x in loop.model.output_range_um)
    half = round(FS * np.pi / loop.model.dynamics.omega_n) / FS  # half a resonance period, on the sample grid
    points = [15.0 * (-1) ** i for i in range(400)]
    with running(loop):
        send(loop, {"type": "arm"})
        send(loop, {"type": "shaper", "name": "none"})
        k0 = send(loop, {"type": "trajectory", "points_um": points, "dt_s": half, "preview": False})["sample"]
        deadline = time.monotonic() + 20
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert loop.state == "fault"
        fault = sink.faults[0]
        sink.wait_for_sample(fault["sample"] + 2000)
    assert fault["kind"] == "deflection_limit", fault
    assert f"sensor.limit_um = {limit:.4g} um" in fault["cause"]
    sig = sink.signals()
    assert_within_limits(sig)
    i_f = int(np.searchsorted(sig["sample"], fault["sample"]))
    assert fault["sample"] > k0
    first = int(np.argmax(np.abs(sig["deflection_um"]) > limit))
    assert i_f <= first < i_f + N, "it faults in the block that crossed"
    assert np.max(np.abs(sig["deflection_um"])) < 100.0, "stopped well inside the sensor's range"
    assert np.all(sig["voltage_v"][-500:] == 0.0)


# ----------------------------------------------------------------------------- robust and si shapers (issue 12)


def test_robust_is_designed_with_the_model_lag_and_reported_in_the_reply_and_status():
    import dataclasses

    from piezo_hil.numerics import shaper_robust

    model = dataclasses.replace(make_model(), amplifier_lag_s=0.395e-3)
    loop, sink = make_loop({"compensation": {"shaper": "zvd"}}, model=model)
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = loop.sample
        r = send(loop, {"type": "shaper", "name": "robust", "vibration_percent": 2.0})
        assert r["ok"], r
        info = r["shaper"]
        expected = shaper("robust", 3092.0, 0.029, lag_s=0.395e-3, vibration_percent=2.0)
        assert info["name"] == "robust" and info["duration_s"] == pytest.approx(expected.duration)
        assert info["design"]["lag_s"] == 0.395e-3 and info["design"]["vibration_percent"] == 2.0
        assert info["design"]["residual_percent"] == pytest.approx(expected.residual_percent)
        assert info["design"]["settle_s"] == pytest.approx(expected.settle_s)
        assert loop.status()["shaper"]["design"] == info["design"]
        # the same model and options again: the memoised design, no second optimisation
        misses = shaper_robust._robust_normalised.cache_info().misses
        assert send(loop, {"type": "shaper", "name": "robust", "vibration_percent": 2.0})["ok"]
        assert shaper_robust._robust_normalised.cache_info().misses == misses
        assert_finite_and_armed(loop, sink, k0)


def test_an_infeasible_or_too_long_robust_design_is_refused_and_the_loop_goes_on():
    loop, sink = make_loop({"compensation": {"shaper": "zvd", "max_shaper_delay_ms": 2.5}})
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = loop.sample
        r = send(loop, {"type": "shaper", "name": "robust", "omega_band_percent": 50, "vibration_percent": 0.1})
        assert not r["ok"] and "robust: no design within 4 periods" in r["error"], r
        r = send(loop, {"type": "shaper", "name": "robust", "omega_band_percent": 30})
        assert not r["ok"] and "more than compensation.max_shaper_delay_ms = 2.5 ms" in r["error"], r
        assert send(loop, {"type": "shaper", "name": "si", "omega_band_percent": 5, "vibration_percent": 5})["ok"]
        assert loop.status()["shaper"]["name"] == "si"
        assert_finite_and_armed(loop, sink, k0)
