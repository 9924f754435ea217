"""End-to-end tests of ``piezo-hil serve``: a real daemon on loopback, driven through Zenoh.

One daemon subprocess (real-time pacing) serves the module's main test; a second one is
stopped with SIGTERM; an in-process daemon covers the refused arm. Run files are read back
with the mcap library (``RunFile`` and ``mcap_ros2``) and compared with the telemetry
sample for sample.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.edges import telemetry as T
from piezo_hil.edges.modelfile import save_model
from piezo_hil.paths import config_path
from piezo_hil.edges.runfile import RunFile
from piezo_hil.testing import free_port, make_model
from tests.conftest import DaemonProcess as _DaemonProcess
from piezo_hil.service.zenoh_session import open_session

FS = 20_000.0
V_MIN, V_MAX, SLEW = -45.0, 45.0, 400_000.0  # configs/daemon_sim.toml


def write_config(tmp: Path, rig: str, extra: str = "") -> Path:
    """The shipped daemon config with a model made here (the shipped one may not exist yet)."""
    save_model(make_model(provenance={"tool": "tests/test_daemon.py"}), tmp / "model.json")
    text = config_path("daemon_sim.toml").read_text()
    text = text.replace('model = "model_sim.json"', 'model = "model.json"').replace('rig = "sim"', f'rig = "{rig}"')
    # this shared machine stalls for tens of ms under load: tolerate it (the overrun and
    # watchdog faults have their own deterministic tests in test_loop.py)
    text = text.replace("buffer_ms = 20.0", "buffer_ms = 500.0").replace("io_timeout_ms = 100.0", "io_timeout_ms = 2000.0")
    assert "buffer_ms = 500.0" in text and "io_timeout_ms = 2000.0" in text
    cfg = tmp / "daemon.toml"
    cfg.write_text(text + extra)
    return cfg


def DaemonProcess(config: Path, runs: Path, port: int, *extra: str) -> _DaemonProcess:
    """``piezo-hil serve`` on ``port`` with ``runs`` (the shared helper of tests/conftest.py)."""
    return _DaemonProcess(config, "--runs", str(runs), "--listen", f"tcp/127.0.0.1:{port}", *extra)


class Client:
    def __init__(self, port: int, rig: str) -> None:
        self.session = open_session(connect=[f"tcp/127.0.0.1:{port}"])
        self.rig = rig
        self.telemetry: list[bytes] = []
        self.statuses: list[dict] = []
        self._subs = [
            self.session.declare_subscriber(f"piezo/{rig}/telemetry",
                                            lambda s: self.telemetry.append(s.payload.to_bytes())),
            self.session.declare_subscriber(f"piezo/{rig}/status",
                                            lambda s: self.statuses.append(json.loads(s.payload.to_bytes()))),
        ]

    def send(self, command) -> dict:
        payload = command if isinstance(command, bytes) else json.dumps(command)
        replies = list(self.session.get(f"piezo/{self.rig}/cmd", payload=payload, timeout=10.0))
        assert len(replies) == 1, f"expected one reply, got {len(replies)}"
        assert replies[0].ok is not None, replies[0].err.payload.to_string()
        return json.loads(replies[0].ok.payload.to_bytes())

    def wait_for(self, predicate, timeout_s: float = 10.0, what: str = "condition"):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def telemetry_samples(payloads: list[bytes]) -> dict[int, tuple]:
    out = {}
    for p in payloads:
        b = T.decode_block(p)
        for i in range(len(b["flags"])):
            out[b["first_sample"] + i] = (b["reference_um"][i], b["shaped_um"][i], b["voltage_v"][i],
                                          b["deflection_um"][i], b["flags"][i])
    return out


def assert_limits(voltage: np.ndarray) -> None:
    assert voltage.min() >= V_MIN and voltage.max() <= V_MAX, f"voltage {voltage.min()}..{voltage.max()}"
    dv = np.abs(np.diff(voltage.astype(np.float64)))
    # float32 rounding of the recorded voltage (~4e-6 V at 45 V) on top of the per-sample bound
    assert dv.max() <= SLEW / FS + 1e-5, f"slew {dv.max()} V/sample > {SLEW / FS}"


# ----------------------------------------------------------------------------- the main scenario


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("daemon")
    port = free_port()
    rig = f"t{port}"
    daemon = DaemonProcess(write_config(tmp, rig), tmp / "runs", port)
    try:
        line = daemon.wait_serving()
        client = Client(port, rig)
        yield daemon, client, tmp / "runs", line
        client.close()
    finally:
        rc = daemon.stop()
        assert rc == 0, f"exit status {rc}: {''.join(daemon.stderr)}"


def test_daemon_serves_drives_records_and_telemetry_agrees_with_the_run(served):
    daemon, client, runs, line = served
    rig = client.rig
    assert f"piezo/{rig}/{{cmd,telemetry,status,alive}}" in line
    alive = list(client.session.liveliness().get(f"piezo/{rig}/alive", timeout=5.0))
    assert [str(r.ok.key_expr) for r in alive if r.ok] == [f"piezo/{rig}/alive"]

    first = client.send({"type": "status"})
    assert first["ok"] and first["state"] == "disarmed"
    arm = client.send({"type": "arm", "label": "e2e"})
    assert arm["ok"] and arm["state"] == "armed" and arm["sample"] >= first["sample"], arm
    step = client.send({"type": "step", "target_um": 10.0})
    assert step["ok"] and step["sample"] >= arm["sample"], step
    time.sleep(0.2)

    # bad commands: each gets an error naming the problem, and nothing changes
    before = client.send({"type": "status"})
    bad = [
        (b"{not json", "not valid JSON"),
        ({"type": "launch"}, "unknown command 'launch'"),
        ({"type": "step"}, "target_um: required field missing"),
        ({"type": "step", "target_um": 5, "speed": 1}, "speed: unknown field"),
        (b'{"type": "step", "target_um": NaN}', "NaN is not a finite number"),
        ({"type": "step", "target_um": 99.0}, "outside the model's identified output range [-15.0, 15.0]"),
        ({"type": "shaper", "name": "magic"}, "is not a shaper"),
        ({"type": "sine", "amplitude_um": 1, "frequency_hz": 1e6, "offset_um": 0, "cycles": 1}, "Nyquist"),
        (b"x" * 2_000_000, "exceeds commands.max_payload_bytes"),
    ]
    for payload, message in bad:
        reply = client.send(payload)
        assert reply["ok"] is False and message in reply["error"], (payload[:40], reply)
    after = client.send({"type": "status"})
    for field in ("state", "shaper", "hysteresis_compensation", "model"):
        assert after[field] == before[field], field
    assert after["reference"]["value_um"] == before["reference"]["value_um"] == 10.0
    refused = lambda s: s["loop"]["commands"]["invalid"] + s["loop"]["commands"]["refused"]  # noqa: E731
    assert refused(after) - refused(before) == len(bad)

    sine = client.send({"type": "sine", "amplitude_um": 5.0, "frequency_hz": 20.0, "offset_um": 5.0, "cycles": 2,
                        "preview": False})  # the program as asked: 2000 samples
    assert sine["ok"] and sine["end_sample"] - sine["sample"] == 2000
    assert client.send({"type": "shaper", "name": "zv"})["shaper"]["impulses"] == 2
    cut = client.send({"type": "run_start", "label": "second part"})
    assert cut["ok"] and cut["closed"] == arm["run"] and cut["run"] != arm["run"]
    assert client.send({"type": "hysteresis_compensation", "enabled": False})["ok"]
    client.send({"type": "step", "target_um": -6.0})
    time.sleep(0.2)
    disarm = client.send({"type": "disarm"})
    assert disarm["ok"] and disarm.get("ramp_end_sample", -1) > disarm["sample"], (disarm, client.send({"type": "status"}))
    end = disarm["ramp_end_sample"]
    client.wait_for(lambda: any(s["state"] == "disarmed" and not s["ramping"] and s["sample"] > end
                                for s in client.statuses), what="the ramp to 0 V")
    # telemetry of every sample up to a little past the run
    client.wait_for(lambda: max(T.peek_block(p)[0] for p in client.telemetry) > end + 200, what="telemetry")
    assert client.send({"type": "step", "target_um": 1.0})["ok"] is False  # disarmed

    # the two run files, read back with the mcap library
    one, two = RunFile(arm["run"]), RunFile(cut["run"])
    client.wait_for(lambda: Path(cut["run"]).exists() and not RunFile(cut["run"]).truncated, what="the run closed")
    s1, s2 = one.read_samples(), two.read_samples()
    assert not s1["truncated"] and not s2["truncated"]
    assert s1["first_sample"] == arm["sample"]
    assert s2["first_sample"] == s1["first_sample"] + len(s1["voltage_v"]) == cut["sample"], "runs cut without a gap"
    assert s2["first_sample"] + len(s2["voltage_v"]) == end
    assert one.info()["label"] == "e2e" and two.info()["label"] == "second part"
    assert one.config()["rig"] == rig and one.config()["limits"]["v_max"] == V_MAX
    assert one.models()["compensation"]["dynamics"]["omega_n_rad_s"] == 3092.0

    tel = telemetry_samples(client.telemetry)
    for run in (s1, s2):
        k0 = run["first_sample"]
        n = len(run["voltage_v"])
        got = np.array([tel[k] for k in range(k0, k0 + n)], dtype=object)  # KeyError = a missing sample
        for j, name in enumerate(("reference_um", "shaped_um", "voltage_v", "deflection_um")):
            np.testing.assert_array_equal(np.array(got[:, j], dtype=np.float32), run[name], err_msg=name)
        np.testing.assert_array_equal(np.array(got[:, 4], dtype=np.uint8), run["flags"])
        assert_limits(run["voltage_v"])
    both = np.concatenate([s1["voltage_v"], s2["voltage_v"]])
    assert_limits(both)
    assert both[-1] == 0.0 and abs(both).max() > 20.0
    k_step = step["sample"] - s1["first_sample"]
    assert np.all(s1["reference_um"][k_step:k_step + 1000] == 10.0)

    cmds = [c["command"] for c in one.commands()] + [c["command"] for c in two.commands()]
    types = [c.get("type", "raw") for c in cmds]
    for t in ("arm", "step", "sine", "shaper", "run_start", "hysteresis_compensation", "disarm"):
        assert t in types, t
    replies = [c["reply"] for c in one.commands()]
    assert sum(1 for r in replies if r["ok"] is False) >= len(bad), "refused commands are recorded too"
    assert {e["event"] for e in two.events()} >= {"hysteresis_compensation", "disarm", "ramp_end", "run_end"}
    # a run cut by run_start records the settings it inherited (the shaper changed in run one)
    (opened,) = [e for e in two.events() if e["event"] == "run_open"]
    assert opened["sample"] == cut["sample"] and opened["shaper"]["name"] == "zv", opened
    assert opened["hysteresis_compensation"] is True
    assert one.stats() and one.stats()[-1]["lost_samples"] == 0


def test_status_is_published_a_few_times_a_second(served):
    _, client, _, _ = served
    n0 = len(client.statuses)
    time.sleep(1.0)
    got = client.statuses[n0:]
    assert len(got) >= 2, "status.rate_hz = 5"
    s = got[-1]
    assert {"state", "shaper", "model", "loop", "run", "driver", "limits"} <= set(s)
    assert s["loop"]["pacing"] == "software" and s["loop"]["lost_samples"] >= 0


def test_a_flood_of_commands_is_answered_or_shed_with_a_counted_reason(served):
    _, client, _, _ = served
    before = client.send({"type": "status"})["loop"]["commands"]
    replies: list[dict] = []
    lock = threading.Lock()

    def on_reply(r):
        with lock:
            replies.append(json.loads(r.ok.payload.to_bytes()))

    n = 400
    for i in range(n):
        client.session.get(f"piezo/{client.rig}/cmd", on_reply, payload=json.dumps({"type": "status"}))
    client.wait_for(lambda: len(replies) >= n, what="a reply to every command")
    after = client.send({"type": "status"})["loop"]["commands"]
    ok = [r for r in replies if r["ok"]]
    shed = [r for r in replies if not r["ok"]]
    assert len(ok) + len(shed) == n and len(ok) >= 64  # the burst allowance is queue_size
    assert all(r["shed"] in ("rate_limit", "queue_full") and r["error"].startswith("shed: ") for r in shed)
    assert after["shed"] - before["shed"] == len(shed) and after["applied"] - before["applied"] >= len(ok)
    assert client.send({"type": "status"})["state"] == "disarmed"


# ----------------------------------------------------------------------------- shutdown


def test_sigterm_while_armed_ramps_down_closes_the_run_and_exits_0(tmp_path):
    port = free_port()
    rig = f"s{port}"
    daemon = DaemonProcess(write_config(tmp_path, rig), tmp_path / "runs", port, "--no-pace")
    try:
        daemon.wait_serving()
        client = Client(port, rig)
        arm = client.send({"type": "arm", "label": "killed"})
        assert arm["ok"], arm
        assert client.send({"type": "step", "target_um": 12.0})["ok"]
        time.sleep(0.3)
        client.close()
    finally:
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)
    assert "stopped at sample" in "".join(daemon.stdout)
    run = RunFile(arm["run"])
    assert not run.truncated and run.damage is None
    s = run.read_samples()
    assert len(s["voltage_v"]) > 1000 and s["voltage_v"][-1] == 0.0 and abs(s["voltage_v"]).max() > 20.0
    assert_limits(s["voltage_v"])
    assert run.events()[-1]["reason"] == "shutdown"
    # the run is also readable by the mcap library's own ROS 2 decoder
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(arm["run"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        firsts = [m.first_sample for _, _, _, m in reader.iter_decoded_messages(topics=["/samples"])]
    assert firsts[0] == arm["sample"] and np.all(np.diff(firsts) > 0)


# ----------------------------------------------------------------------------- refused arm, in process


def test_arm_is_refused_when_the_runs_folder_cannot_be_written(tmp_path):
    from piezo_hil.edges.config import load_config
    from piezo_hil.service.daemon import Daemon

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    port = free_port()
    rig = f"r{port}"
    cfg = load_config(write_config(tmp_path, rig), {"runs_dir": str(blocker / "runs"),
                                                   "zenoh.listen": [f"tcp/127.0.0.1:{port}"],
                                                   "pacing.enabled": False})
    daemon = Daemon.from_config(cfg)
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(daemon.serve(install_signals=False)), daemon=True)
    thread.start()
    client = None
    try:
        assert daemon.started.wait(60)
        client = Client(port, rig)
        reply = client.send({"type": "arm"})
        assert reply["ok"] is False and "runs folder" in reply["error"] and "cannot be created" in reply["error"]
        status = client.send({"type": "status"})
        assert status["state"] == "disarmed" and status["run"] is None and status["output_v"] == 0.0
    finally:
        if client is not None:
            client.close()
        daemon.stop()
        thread.join(30)
    assert rc == [0]
