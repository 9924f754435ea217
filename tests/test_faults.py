"""Faults injected into a real daemon on loopback, through the sim and the remote drivers.

Each fault: the output ramps to 0 V within ``safety.ramp_ms`` (checked sample by sample in
the run file, which the daemon closes when the ramp ends), the fault is published on
``status`` and recorded on ``/faults`` with its cause, the daemon keeps answering, and an
``arm`` succeeds once the cause is gone.

- sim driver, in-process daemon (its driver reachable): sensor dropout (NaN), samples
  flagged out of range (NaN), a deflection physically beyond ``sensor.range_um``, a stuck
  sensor, ``read_block`` and ``write_block`` raising;
- a loop stall beyond ``overrun.buffer_ms``: SIGSTOP of a daemon process;
- remote driver, daemon and ``piezo-hil plant`` processes: a sim fault injected in the plant
  over its ``ctl`` queryable, a plant that stops answering (``stall``), a plant killed with
  SIGKILL and restarted.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from piezo_hil.edges import telemetry as T
from tests.conftest import (
    BLOCK,
    FS,
    ROOT,
    DaemonProcess,
    InProcessDaemon,
    Observer,
    assert_limits,
    assert_ramped_to_zero,
    closed_run,
    daemon_config,
    free_port,
    wait_for,
)

V_MIN, V_MAX, SLEW = -45.0, 45.0, 400_000.0  # configs/daemon_sim.toml, daemon_remote.toml
RAMP_MS = 20.0
RAMP_N = int(RAMP_MS * FS / 1000)
SENSOR_MAX_UM = 12.5  # the in-process rig's sensor range ends here, inside the model's +-15 um
STUCK_SAMPLES = 200


def check_fault_run(run_path: str, kind: str, cause: str) -> dict:
    """The closed run: one fault of ``kind`` naming ``cause``, limits held, ramp to 0 V in time."""
    run = closed_run(run_path)
    faults = run.faults()
    assert faults, f"no fault recorded in {run_path}"
    fault = faults[0]
    assert fault["kind"] == kind and cause in fault["cause"], fault
    s = run.read_samples()
    assert not s["truncated"]
    assert_limits(s["voltage_v"], V_MIN, V_MAX, SLEW)
    zero_at = assert_ramped_to_zero(s, fault["sample"], RAMP_N)
    assert s["flags"][zero_at - s["first_sample"] - 1] & T.FLAG_FAULT
    assert run.events()[-1]["event"] == "run_end" and run.events()[-1]["reason"] == "fault"
    return fault


def arm_step(obs: Observer, label: str, target_um: float = 8.0) -> tuple[dict, dict]:
    arm = obs.send({"type": "arm", "label": label})
    assert arm["ok"], arm
    step = obs.send({"type": "step", "target_um": target_um})
    assert step["ok"], step
    # 50 ms of the step, so the output is far from 0 V when the fault comes
    wait_for(lambda: obs.send({"type": "status"})["sample"] > step["sample"] + 1000, what="the step")
    return arm, step


def rearm_and_disarm(obs: Observer, label: str) -> dict:
    """Re-arm after the cause is gone, move, then disarm and wait for 0 V (a clean rig for the next test)."""
    again = obs.send({"type": "arm", "label": label})
    assert again["ok"], again
    assert again["state"] == "armed"
    assert obs.send({"type": "step", "target_um": 3.0})["ok"]
    off = obs.send({"type": "disarm"})
    assert off["ok"], off
    wait_for(lambda: (lambda s: s["state"] == "disarmed" and not s["ramping"])(obs.send({"type": "status"})),
             what="the disarm ramp")
    return again


# ----------------------------------------------------------------------------- sim driver, in process


@pytest.fixture(scope="module")
def sim_rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults-sim")
    port = free_port()
    rig = f"fs{port}"
    cfg = daemon_config(tmp, rig, port, {
        "safety": {"ramp_ms": RAMP_MS},
        "sensor": {"range_um": [-100.0, SENSOR_MAX_UM], "max_invalid_samples": 20, "stuck_samples": STUCK_SAMPLES},
    })
    with InProcessDaemon(cfg) as d:
        obs = Observer(port, rig)
        try:
            yield d, obs
        finally:
            obs.close()
    assert d.rc == [0]


SIM_FAULTS = {
    # kind: (inject params, fault kind, cause)
    "sensor_dropout": ({"duration_samples": 400}, "sensor", "consecutive invalid sensor samples"),
    "sensor_out_of_range": ({"duration_samples": 400}, "sensor", "consecutive invalid sensor samples"),
    "sensor_stuck": ({"duration_samples": 2 * STUCK_SAMPLES}, "sensor", "sensor stuck"),
    "read_error": ({"duration_samples": 100}, "driver", "read_block failed"),
    "write_error": ({}, "driver", "write_block failed"),  # lasts until cleared
}


@pytest.mark.parametrize("kind", list(SIM_FAULTS))
def test_sim_driver_fault_ramps_to_zero_is_published_recorded_and_rearms(sim_rig, kind):
    d, obs = sim_rig
    params, fault_kind, cause = SIM_FAULTS[kind]
    arm, _ = arm_step(obs, f"fault-{kind}")
    start = d.daemon.loop.sample + 200
    mark = obs.mark()
    spec = d.driver.inject(kind, start_sample=start, **params)
    published = obs.wait_status(lambda s: s["state"] == "fault", what=f"the {kind} fault published", since=mark)
    assert published["fault"]["kind"] == fault_kind and cause in published["fault"]["cause"], published["fault"]
    assert published["fault"]["sample"] >= start
    if kind == "write_error":
        refused = obs.send({"type": "arm"})
        assert not refused["ok"] and "driver failed on the last block" in refused["error"], refused
        d.driver.clear_faults("write_error")
    fault = check_fault_run(arm["run"], fault_kind, cause)
    assert fault["sample"] == published["fault"]["sample"]
    # still serving, in the fault state, 0 V
    status = obs.send({"type": "status"})
    assert status["state"] == "fault" and status["output_v"] == 0.0 and status["fault"]["kind"] == fault_kind
    if spec.duration_samples is not None:
        wait_for(lambda: d.daemon.loop.sample > start + spec.duration_samples + BLOCK, what="the fault window")
    again = rearm_and_disarm(obs, f"after-{kind}")
    assert again["run"] != arm["run"]
    after = obs.send({"type": "status"})
    assert after["fault"] is None and after["last_fault"]["kind"] == fault_kind
    if kind == "write_error":  # the refused blocks are counted lost, indices stay contiguous
        assert after["loop"]["lost_samples"] >= BLOCK and after["loop"]["driver_errors"] >= 1


def test_deflection_beyond_the_sensor_range_faults(sim_rig):
    """Not NaN: real samples outside ``sensor.range_um`` (a 14 um step against a 12.5 um range)."""
    d, obs = sim_rig
    arm = obs.send({"type": "arm", "label": "beyond-range"})
    assert arm["ok"], arm
    mark = obs.mark()
    assert obs.send({"type": "step", "target_um": 14.0})["ok"]
    published = obs.wait_status(lambda s: s["state"] == "fault", what="the out-of-range fault", since=mark)
    assert f"outside [-100.0, {SENSOR_MAX_UM}] um" in published["fault"]["cause"]
    fault = check_fault_run(arm["run"], "sensor", f"outside [-100.0, {SENSOR_MAX_UM}] um")
    s = closed_run(arm["run"]).read_samples()
    i = fault["sample"] - s["first_sample"]
    beyond = s["deflection_um"][i - 2 * BLOCK:i + BLOCK] > SENSOR_MAX_UM
    assert beyond.sum() > 20, "the recorded deflection shows the samples beyond the range"
    assert (s["flags"][i - 2 * BLOCK:i + BLOCK][beyond] & T.FLAG_SENSOR_INVALID).all()
    # at 0 V the cantilever is back inside the range: the cause is gone
    wait_for(lambda: d.daemon.loop.status()["ramping"] is False, what="the ramp end")
    time.sleep(0.1)
    rearm_and_disarm(obs, "after-beyond-range")


# ----------------------------------------------------------------------------- a loop stall (SIGSTOP)


def test_loop_stall_beyond_the_buffer_faults_counts_lost_samples_and_rearms(tmp_path):
    port = free_port()
    rig = f"st{port}"
    buffer_ms = 300.0
    cfg = daemon_config(tmp_path, rig, port, {"safety": {"ramp_ms": RAMP_MS}, "overrun": {"buffer_ms": buffer_ms},
                                              "watchdog": {"io_timeout_ms": 5000.0}})
    daemon = DaemonProcess(cfg)
    obs = None
    try:
        daemon.wait_serving()
        obs = Observer(port, rig)
        arm, _ = arm_step(obs, "stalled")
        before = obs.send({"type": "status"})["loop"]
        mark = obs.mark()
        os.kill(daemon.pid, signal.SIGSTOP)
        time.sleep(1.0)  # > buffer_ms: the samples of the stall cannot be caught up
        os.kill(daemon.pid, signal.SIGCONT)
        published = obs.wait_status(lambda s: s["state"] == "fault", what="the overrun fault", since=mark)
        assert published["fault"]["kind"] == "overrun"
        fault = check_fault_run(arm["run"], "overrun", f"beyond overrun.buffer_ms = {buffer_ms}")
        loop = obs.send({"type": "status"})["loop"]
        lost = loop["lost_samples"] - before["lost_samples"]
        assert lost >= 0.7 * FS, loop  # ~1 s of samples not produced in time, counted
        assert loop["overruns"] > before["overruns"]
        s = closed_run(arm["run"]).read_samples()
        assert s["first_sample"] == arm["sample"] and len(s["voltage_v"]) > fault["sample"] - arm["sample"]
        rearm_and_disarm(obs, "after-stall")
    finally:
        if obs is not None:
            obs.close()
        if daemon.proc.poll() is None:
            os.kill(daemon.pid, signal.SIGCONT)
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)


# ----------------------------------------------------------------------------- remote driver


def start_plant(rig: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "piezo_hil.cli", "plant", "--rig", rig, "--listen", endpoint],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


class RemoteRig:
    def __init__(self, tmp) -> None:
        self.port = free_port()
        self.rig = f"fr{self.port}"
        self.plant_ep = f"tcp/127.0.0.1:{free_port()}"
        cfg = daemon_config(tmp, self.rig, self.port, {
            "safety": {"ramp_ms": RAMP_MS},
            # generous block timeout: a shared VM stalls; the stall test waits far longer
            "driver": {"options": {"rig": self.rig, "connect": [self.plant_ep], "open_timeout_s": 120.0,
                                   "block_timeout_ms": 300.0, "retry_timeout_ms": 5.0}},
        }, base="daemon_remote.toml")
        self.plant = start_plant(self.rig, self.plant_ep)
        self.daemon = DaemonProcess(cfg)
        self.daemon.wait_serving(180)
        self.obs = Observer(self.port, self.rig)
        from piezo_hil.service.zenoh_session import open_session

        self.ctl_session = open_session(connect=[self.plant_ep])

    def ctl(self, op: str, **fields) -> dict:
        key = f"piezo/{self.rig}/plant/ctl"
        replies = list(self.ctl_session.get(key, payload=json.dumps({"op": op, **fields}), timeout=10.0))
        assert replies and replies[0].ok is not None, f"no ctl reply to {op}"
        return json.loads(replies[0].ok.payload.to_bytes())

    def close(self) -> int:
        self.obs.close()
        self.ctl_session.close()
        rc = self.daemon.stop()
        if self.plant.poll() is None:
            self.plant.send_signal(signal.SIGTERM)
        try:
            self.plant.wait(30)
        except subprocess.TimeoutExpired:
            self.plant.kill()
            self.plant.wait()
        return rc


@pytest.fixture(scope="module")
def remote_rig(tmp_path_factory):
    r = RemoteRig(tmp_path_factory.mktemp("faults-remote"))
    try:
        yield r
    finally:
        rc = r.close()
    assert rc == 0, "".join(r.daemon.stderr)


def test_remote_plant_sensor_fault_injected_over_ctl(remote_rig):
    r = remote_rig
    arm, _ = arm_step(r.obs, "remote-dropout")
    mark = r.obs.mark()
    reply = r.ctl("inject", fault="sensor_dropout", duration_samples=400)
    assert reply["ok"], reply
    published = r.obs.wait_status(lambda s: s["state"] == "fault", what="the remote dropout fault", since=mark)
    assert published["fault"]["kind"] == "sensor"
    check_fault_run(arm["run"], "sensor", "consecutive invalid sensor samples")
    time.sleep(0.1)
    rearm_and_disarm(r.obs, "remote-after-dropout")


def test_remote_plant_that_stops_answering_faults_and_rearms_when_it_answers(remote_rig):
    r = remote_rig
    arm, _ = arm_step(r.obs, "remote-stall")
    mark = r.obs.mark()
    assert r.ctl("stall", enabled=True) == {"ok": True, "stalled": True}
    published = r.obs.wait_status(lambda s: s["state"] == "fault", what="the stalled-plant fault", since=mark)
    assert published["fault"]["kind"] == "driver" and "did not answer block" in published["fault"]["cause"]
    check_fault_run(arm["run"], "driver", "remote plant did not answer block")
    # still serving while the plant is silent; arming is refused with the cause
    status = r.obs.send({"type": "status"})
    assert status["state"] == "fault" and status["driver"]["ok"] is False
    refused = r.obs.send({"type": "arm"})
    assert not refused["ok"] and "did not answer block" in refused["error"], refused
    assert r.ctl("stall", enabled=False)["ok"]
    wait_for(lambda: r.obs.send({"type": "status"})["driver"]["ok"], what="the plant answering again")
    rearm_and_disarm(r.obs, "remote-after-stall")


def test_remote_plant_killed_then_restarted(remote_rig):
    r = remote_rig
    arm, _ = arm_step(r.obs, "remote-kill")
    mark = r.obs.mark()
    r.plant.kill()
    r.plant.wait(30)
    published = r.obs.wait_status(lambda s: s["state"] == "fault", what="the dead-plant fault", since=mark)
    assert published["fault"]["kind"] == "driver"
    check_fault_run(arm["run"], "driver", "remote plant")
    status = r.obs.send({"type": "status"})
    assert status["state"] == "fault" and status["output_v"] == 0.0
    wait_for(lambda: r.obs.send({"type": "status"})["driver"]["details"]["plant_alive"] is False,
             what="the plant's token to go")
    assert not r.obs.send({"type": "arm"})["ok"]
    r.plant = start_plant(r.rig, r.plant_ep)
    wait_for(lambda: (lambda s: s["driver"]["ok"] and s["driver"]["details"]["plant_restarts"] >= 1)(
        r.obs.send({"type": "status"})), timeout_s=120, what="a new stream on the restarted plant")
    rearm_and_disarm(r.obs, "remote-after-restart")
