"""The client: Client class and ``piezo-hil send / status / runs``.

Against a small real Zenoh responder in this process (queryable, token, status and
telemetry publishers), and once end to end against a real ``piezo-hil serve`` with the
remote driver and a ``piezo-hil plant`` process (configs/daemon_remote.toml).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from piezo_hil import cli
from piezo_hil.edges import telemetry
from piezo_hil.service.client import Client
from piezo_hil.service.client import DaemonUnreachable
from piezo_hil.cli.client import parse_fields
from piezo_hil.edges.config import config_from_dict
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import CommandError
from piezo_hil.edges.modelfile import save_model
from piezo_hil.paths import config_path
from piezo_hil.testing import DaemonProcess, make_model
from piezo_hil.testing import free_port as _free_port
from piezo_hil.service.zenoh_session import open_session

ROOT = Path(__file__).resolve().parent.parent


class Responder:
    """A tiny daemon stand-in: answers ``cmd`` by rule, holds ``alive``, publishes ``status``."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.session = open_session(listen=[self.endpoint])
        self.received: list[bytes] = []
        self.sample = 1000
        self._queryable = self.session.declare_queryable(f"piezo/{rig}/cmd", self._on_query)
        self._status = self.session.declare_publisher(f"piezo/{rig}/status")
        self.telemetry = self.session.declare_publisher(f"piezo/{rig}/telemetry")
        self._token = self.session.liveliness().declare_token(f"piezo/{rig}/alive")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_status, daemon=True)
        self._thread.start()

    def _on_query(self, query) -> None:
        raw = query.payload.to_bytes()
        self.received.append(raw)
        try:
            cmd = json.loads(raw)
        except ValueError as exc:
            query.reply(query.key_expr, json.dumps({"ok": False, "error": f"payload: not valid JSON ({exc})"}))
            return
        kind = cmd.get("type")
        if kind == "silent":
            return  # never answers: the client must time out
        if kind == "error_reply":
            query.reply_err(json.dumps({"ok": False, "error": "refused via reply_err"}))
            return
        if kind in ("arm", "disarm", "step", "shaper", "status"):
            reply = {"ok": True, "sample": self.sample, "echo": cmd}
            if kind == "status":
                reply.update(state="disarmed", rig=self.rig)
        else:
            reply = {"ok": False, "error": f"type: unknown command {kind!r}"}
        query.reply(query.key_expr, json.dumps(reply))

    def _publish_status(self) -> None:
        n = 0
        while not self._stop.wait(0.02):
            n += 1
            self._status.put(json.dumps({"state": "disarmed", "n": n}))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._token.undeclare()
        self.session.close()


@pytest.fixture
def daemon(request):
    r = Responder(f"c{os.getpid()}_{request.node.name[-20:]}".replace("[", "_").replace("]", "_").replace("-", "_"))
    yield r
    r.close()


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------- parsing


def test_parse_fields_json_values_else_strings():
    fields = parse_fields(["target_um=5", "x=-1.5e-3", "enabled=true", "off=false", "name=zvd", "label=run 1",
                           "points_um=[0, 1.5, 3]", 'quoted="5"', "none=null", "eq=a=b", "empty="])
    assert fields == {"target_um": 5, "x": -1.5e-3, "enabled": True, "off": False, "name": "zvd",
                      "label": "run 1", "points_um": [0, 1.5, 3], "quoted": "5", "none": None, "eq": "a=b",
                      "empty": ""}
    assert isinstance(fields["target_um"], int) and isinstance(fields["enabled"], bool)


@pytest.mark.parametrize("bad", ["target_um", "=5"])
def test_parse_fields_refuses(bad):
    with pytest.raises(CommandError, match=r"expected key=value"):
        parse_fields([bad])


def test_a_reply_with_a_key_given_twice_is_refused():
    """Issue 9, finding 12: {"ok": false, "ok": true} must not read as a success."""
    from piezo_hil.service.client import _as_reply

    reply = _as_reply(b'{"ok": false, "ok": true}')
    assert reply == {"ok": False, "error": "reply refused: duplicate key 'ok' in a JSON object; each key may appear once"}


# --------------------------------------------------------------------------- Client class


def test_client_command_status_alive(daemon):
    with Client(daemon.rig, daemon.endpoint) as c:
        assert c.alive()
        reply = c.command({"type": "step", "target_um": 5.0})
        assert reply == {"ok": True, "sample": 1000, "echo": {"type": "step", "target_um": 5.0}}
        assert json.loads(daemon.received[-1]) == {"type": "step", "target_um": 5.0}
        assert c.command({"type": "warp"}) == {"ok": False, "error": "type: unknown command 'warp'"}
        assert c.command('{"type": "arm"}')["ok"] is True                   # already-JSON text
        assert c.command(b"{not json")["error"].startswith("payload: not valid JSON")
        assert c.command({"type": "error_reply"}) == {"ok": False, "error": "refused via reply_err"}
        status = c.status()
        assert status["state"] == "disarmed" and status["rig"] == daemon.rig
        with pytest.raises(DaemonUnreachable, match=rf"no daemon answered on piezo/{daemon.rig}/cmd within 0.3 s"):
            c.command({"type": "silent"}, timeout=0.3)
        with pytest.raises(ValueError):
            c.command({"type": "step", "target_um": float("nan")})  # never sent: not JSON


def test_client_without_daemon():
    port = _free_port()
    with pytest.raises(DaemonUnreachable, match=rf"no daemon reachable at \['tcp/127.0.0.1:{port}'\] "
                                                r"\(Unable to connect .*\): is `piezo-hil serve --rig nobody`"):
        Client("nobody", f"tcp/127.0.0.1:{port}")
    other = Responder("other")
    try:
        with Client("nobody", other.endpoint) as c:  # connected, but no daemon serves that rig
            assert c.alive(timeout=0.2) is False
            assert c.wait_alive(timeout=0.2) is False
            with pytest.raises(DaemonUnreachable, match=r"piezo/nobody/cmd within 0.5 s \(connect=\['tcp/127.0.0.1:"):
                c.command({"type": "arm"}, timeout=0.5)
    finally:
        other.close()


def test_subscribe_status_and_telemetry(daemon):
    statuses: queue.Queue = queue.Queue()
    blocks: queue.Queue = queue.Queue()
    with Client(daemon.rig, daemon.endpoint) as c:
        s1 = c.subscribe_status(statuses.put)
        s2 = c.subscribe_telemetry(blocks.put)
        bad = c.subscribe_telemetry(lambda b: 1 / 0)
        first = statuses.get(timeout=5)
        assert first["state"] == "disarmed" and statuses.get(timeout=5)["n"] > first["n"]
        n = 20
        ref = np.linspace(0, 1, n)
        payload = telemetry.encode_block(4000, 20000.0, ref, ref * 2, ref * 3, ref * 4, np.arange(n) % 3)
        time.sleep(0.05)  # let the subscribers' declarations reach the publisher
        daemon.telemetry.put(payload)
        b = blocks.get(timeout=5)
        assert b["first_sample"] == 4000 and b["sample_rate_hz"] == 20000.0
        np.testing.assert_allclose(b["deflection_um"], ref * 4, rtol=1e-6)
        np.testing.assert_array_equal(b["flags"], np.arange(n) % 3)
        assert _wait(lambda: bad.errors == 1) and isinstance(bad.last_error, ZeroDivisionError)
        for s in (s1, s2, bad):
            s.close()


def _wait(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not predicate():
        time.sleep(0.01)
    return predicate()


# --------------------------------------------------------------------------- CLI


def test_send_ok_prints_reply_and_exits_0(daemon, capsys):
    rc, out, _ = _cli(capsys, "send", "--rig", daemon.rig, "--connect", daemon.endpoint, "step", "target_um=5")
    assert rc == 0
    assert json.loads(out) == {"ok": True, "sample": 1000, "echo": {"type": "step", "target_um": 5}}
    rc, out, _ = _cli(capsys, "send", "--rig", daemon.rig, "--connect", daemon.endpoint, "shaper", "name=zvd")
    assert rc == 0 and json.loads(out)["echo"] == {"type": "shaper", "name": "zvd"}
    rc, out, _ = _cli(capsys, "send", "--rig", daemon.rig, "--connect", daemon.endpoint, "arm")
    assert rc == 0 and json.loads(daemon.received[-1]) == {"type": "arm"}


def test_send_json_forms(daemon, capsys):
    base = ("send", "--rig", daemon.rig, "--connect", daemon.endpoint)
    rc, out, _ = _cli(capsys, *base, "--json", '{"type": "step", "target_um": 2.5}')
    assert rc == 0 and json.loads(daemon.received[-1]) == {"type": "step", "target_um": 2.5}
    rc, out, _ = _cli(capsys, *base, '{"type": "disarm"}')
    assert rc == 0 and json.loads(daemon.received[-1]) == {"type": "disarm"}
    n = len(daemon.received)
    for argv, match in [((*base, "--json", "[1]"), "a command is a JSON object, got list"),
                        ((*base, "--json", "{oops"), "--json: not valid JSON"),
                        ((*base, "--json", "{}", "arm"), "either --json or TYPE"),
                        ((*base, "arm", "target"), "field 'target': expected key=value"),
                        ((*base, "--json", '{"type": "status", "type": "arm"}'), "duplicate key 'type'"),
                        ((*base, "step", "target_um=1", "target_um=9"), "field 'target_um' given twice"),
                        (base, "missing the command")]:
        rc, out, err = _cli(capsys, *argv)
        assert rc == 2 and match in err and out == ""
    assert len(daemon.received) == n  # nothing was sent


def test_send_refused_exits_1(daemon, capsys):
    rc, out, _ = _cli(capsys, "send", "--rig", daemon.rig, "--connect", daemon.endpoint, "warp", "factor=9")
    assert rc == 1
    assert json.loads(out) == {"ok": False, "error": "type: unknown command 'warp'"}


def test_send_no_daemon_exits_2(capsys):
    port = _free_port()
    rc, out, err = _cli(capsys, "send", "--rig", "nobody", "--connect", f"tcp/127.0.0.1:{port}",
                        "--timeout", "0.5", "arm")
    assert rc == 2 and out == ""
    assert f"no daemon reachable at ['tcp/127.0.0.1:{port}']" in err and "running there?" in err


def test_status_once_and_watch(daemon, capsys):
    rc, out, _ = _cli(capsys, "status", "--rig", daemon.rig, "--connect", daemon.endpoint)
    assert rc == 0 and json.loads(out)["state"] == "disarmed"
    rc, out, _ = _cli(capsys, "status", "--rig", daemon.rig, "--connect", daemon.endpoint, "--watch", "--count", "3")
    lines = out.strip().splitlines()
    assert rc == 0 and len(lines) == 3
    ns = [json.loads(line)["n"] for line in lines]
    assert ns == sorted(ns) and len(set(ns)) == 3


def test_status_no_daemon_exits_2(capsys):
    port = _free_port()
    rc, _, err = _cli(capsys, "status", "--rig", "nobody", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.3")
    assert rc == 2 and "no daemon reachable" in err
    rc, _, err = _cli(capsys, "status", "--rig", "nobody", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.3",
                      "--watch")
    assert rc == 2 and "no daemon reachable" in err
    other = Responder("other")  # reachable, but no daemon serves that rig
    try:
        rc, _, err = _cli(capsys, "status", "--rig", "nobody", "--connect", other.endpoint, "--timeout", "0.3")
        assert rc == 2 and "no daemon answered" in err
        rc, _, err = _cli(capsys, "status", "--rig", "nobody", "--connect", other.endpoint, "--timeout", "0.3",
                          "--watch")
        assert rc == 2 and "no daemon alive on piezo/nobody/alive" in err
    finally:
        other.close()


def test_runs_empty_folder(tmp_path, capsys):
    rc, out, _ = _cli(capsys, "runs", "--runs", str(tmp_path / "none"))
    assert rc == 0 and out.strip() == f"no runs in {tmp_path / 'none'}"
    rc, out, _ = _cli(capsys, "runs", "--runs", str(tmp_path), "--json")
    assert rc == 0 and json.loads(out) == []


def test_send_subprocess_console_flow(daemon):
    """The console entry point as a user runs it (a separate process)."""
    proc = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "send", "--rig", daemon.rig, "--connect",
                           daemon.endpoint, "step", "target_um=7.5"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["echo"] == {"type": "step", "target_um": 7.5}


# --------------------------------------------------------------------------- the shipped remote config


def test_daemon_remote_config_loads_and_builds_its_driver():
    path = config_path("daemon_remote.toml")
    data = tomllib.loads(path.read_text())
    data.pop("model")
    cfg = config_from_dict(data, source=str(path))
    assert cfg.driver.name == "remote"
    drv = load_driver(cfg.driver.name, cfg.driver.options)
    assert drv.options.rig == cfg.rig
    assert drv.options.block_timeout_ms < cfg.watchdog.io_timeout_ms


# --------------------------------------------------------------------------- end to end


def test_cli_against_real_daemon_with_remote_plant(tmp_path, capsys):
    rig = f"e2e{os.getpid()}"
    plant_ep = f"tcp/127.0.0.1:{_free_port()}"
    daemon_ep = f"tcp/127.0.0.1:{_free_port()}"
    save_model(make_model(provenance={"tool": "tests/test_client.py"}), tmp_path / "model.json")
    text = config_path("daemon_remote.toml").read_text()
    text = (text.replace('model = "model_sim.json"', 'model = "model.json"')
                .replace('rig = "sim"', f'rig = "{rig}"')
                .replace('"tcp/127.0.0.1:7448"', f'"{plant_ep}"')
                .replace("open_timeout_s = 10.0", "open_timeout_s = 120.0")
                # this test is about the client and the remote path, not real time on a shared VM:
                # a stall beyond the buffer must not fault the loop between two commands
                .replace('action = "fault"', 'action = "resync"'))
    assert text.count(rig) == 2 and plant_ep in text and 'action = "resync"' in text
    (tmp_path / "daemon.toml").write_text(text)
    runs = tmp_path / "runs"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    plant = subprocess.Popen([sys.executable, "-m", "piezo_hil.cli", "plant", "--rig", rig, "--listen", plant_ep],
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    serve = DaemonProcess(tmp_path / "daemon.toml", runs=runs, listen=daemon_ep, cwd=ROOT)
    base = ("--rig", rig, "--connect", daemon_ep)
    try:
        serve.wait_serving(180)
        rc, out, _ = _cli(capsys, "status", *base)
        status = json.loads(out)
        assert rc == 0 and status["state"] == "disarmed" and status["driver"]["name"] == "remote"
        rc, out, _ = _cli(capsys, "send", *base, "arm", "label=remote-e2e")
        assert rc == 0, out
        rc, out, _ = _cli(capsys, "send", *base, "step", "target_um=5")
        assert rc == 0, out
        step_sample = json.loads(out)["sample"]
        rc, out, _ = _cli(capsys, "send", *base, "step", "target_um=99")
        assert rc == 1 and "target_um" in json.loads(out)["error"]
        with Client(rig, daemon_ep) as c:
            assert _wait(lambda: c.status()["sample"] > step_sample + 20_000 // 10, 30)  # 100 ms of the step
            # driver health is polled every watchdog.health_interval_ms: wait for a poll after the step
            assert _wait(lambda: c.status()["driver"]["details"]["blocks"] > (step_sample + 2000) // 20, 30)
            details = c.status()["driver"]["details"]
        assert details["plant_alive"] is True and details["lost_blocks"] == 0
        rc, out, _ = _cli(capsys, "send", *base, "disarm")
        assert rc == 0, out

        def finished() -> bool:
            listed = json.loads(_cli(capsys, "runs", "--runs", str(runs), "--json")[1])
            return len(listed) == 1 and not listed[0].get("truncated", True) and listed[0]["sample_count"] > 0

        assert _wait(finished, 30), _cli(capsys, "runs", "--runs", str(runs), "--json")[1]
        rc, out, _ = _cli(capsys, "runs", "--runs", str(runs))
        assert rc == 0 and "remote-e2e" in out and "complete" in out
    finally:
        if plant.poll() is None:
            plant.send_signal(signal.SIGTERM)
        serve.stop(30, check=False)  # one SIGTERM: a second one during shutdown would find the default handler
        try:
            plant.wait(30)
        except subprocess.TimeoutExpired:
            plant.kill()
            plant.wait()
    assert serve.proc.returncode == 0, "".join(serve.stderr)
    assert plant.returncode == 0, plant.stderr.read()
