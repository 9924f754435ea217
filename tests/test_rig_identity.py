"""One rig, one daemon, and clients that never link daemons (issue 9, findings 5 and 9).

Real daemons (``python -m piezo_hil.cli serve``) and real Zenoh sessions on loopback:

- a second ``serve`` for a rig already alive on the network it joins refuses to start;
- a running daemon that sees another session's token for its rig faults to 0 V, says why,
  and refuses ``arm`` while that token is alive;
- rig names are names: a wildcard or a key separator is refused by every client and the
  daemon config;
- a client session opens no listening socket, and a client connected to two daemons does
  not link them (issue 9's scenario: ``status --connect A --connect B``, then
  ``send --connect A arm`` armed both).
"""

from __future__ import annotations

import json
import os
import queue
import time
from pathlib import Path

import pytest

from piezo_hil import cli
from piezo_hil.service.client import Client
from piezo_hil.edges.config import config_from_dict
from piezo_hil.errors import CommandError, ConfigError
from piezo_hil.service.zenoh_session import open_session
from tests.conftest import DaemonProcess, Observer, daemon_config, free_port, wait_for
from tests.test_faults import arm_step, check_fault_run


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _exit_or_serving(proc: DaemonProcess, timeout_s: float = 90.0) -> int:
    """The exit status of a daemon expected to refuse; fails if it starts serving instead."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = proc.lines.get(timeout=0.2)
        except queue.Empty:
            if proc.proc.poll() is not None:
                return proc.proc.wait()
            continue
        if "serving" in line:
            proc.stop()
            raise AssertionError(f"the second daemon started serving: {line}")
    proc.kill()
    raise AssertionError("the second daemon neither served nor exited")


# ----------------------------------------------------------------------------- finding 5


def test_a_second_daemon_for_a_served_rig_refuses_to_start(tmp_path):
    pa, pb = free_port(), free_port()
    rig = f"dup{pa}"
    first = DaemonProcess(daemon_config(tmp_path, rig, pa))
    try:
        first.wait_serving()
        (tmp_path / "b").mkdir()
        second = DaemonProcess(daemon_config(tmp_path / "b", rig, pb,
                                             {"zenoh": {"connect": [f"tcp/127.0.0.1:{pa}"]}}))
        rc = _exit_or_serving(second)
        err = "".join(second.stderr)
        assert rc == 1, err
        assert f"rig '{rig}' is already served on this network: the liveliness token piezo/{rig}/alive" in err
        assert "stop that daemon or choose another --rig" in err
        assert not (tmp_path / "b" / "runs").exists() or not any((tmp_path / "b" / "runs").iterdir())
        with Client(rig, f"tcp/127.0.0.1:{pa}") as c:  # the first one never noticed
            status = c.status()
        assert status["state"] == "disarmed" and status["last_fault"] is None
    finally:
        assert first.stop() == 0, "".join(first.stderr)


def test_a_running_daemon_faults_to_0V_while_another_session_claims_its_rig(tmp_path):
    port = free_port()
    rig = f"claim{port}"
    daemon = DaemonProcess(daemon_config(tmp_path, rig, port))
    try:
        daemon.wait_serving()
        obs = Observer(port, rig)
        try:
            arm, _ = arm_step(obs, "claimed", target_um=8.0)
            assert abs(obs.send({"type": "status"})["output_v"]) > 5.0
            intruder = open_session(None, [f"tcp/127.0.0.1:{port}"], "client")
            token = intruder.liveliness().declare_token(f"piezo/{rig}/alive")  # a second "daemon" for the rig
            try:
                faulted = obs.wait_status(lambda s: s["state"] == "fault" and not s["ramping"], what="the fault")
                assert faulted["output_v"] == 0.0
                assert faulted["fault"]["kind"] == "duplicate_rig"
                assert f"piezo/{rig}/alive" in faulted["fault"]["cause"]
                assert "a second daemon for rig" in faulted["fault"]["cause"]
                check_fault_run(arm["run"], "duplicate_rig", "a second daemon for rig")
                refused = obs.send({"type": "arm"})
                assert refused["ok"] is False and "a second daemon for rig" in refused["error"], refused
                assert obs.send({"type": "disarm"})["ok"]  # acknowledged, but the rig stays in fault
                wait_for(lambda: obs.send({"type": "status"})["state"] == "fault", what="the fault to stand")
            finally:
                token.undeclare()
                intruder.close()
            wait_for(lambda: obs.send({"type": "arm", "label": "after"})["ok"], what="arm once the token is gone")
            assert obs.send({"type": "disarm"})["ok"]
        finally:
            obs.close()
    finally:
        assert daemon.stop() == 0, "".join(daemon.stderr)
    assert "fault: another session declared the liveliness token" in "".join(daemon.stderr)


@pytest.mark.parametrize("rig", ["*", "**", "a/b", "sim/*", "$*", "a?b", "a#b", "", "-x", "x" * 65])
def test_rig_names_are_never_wildcards(capsys, rig):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(CommandError, match="is not a rig name"):
        Client(rig, endpoint)
    for argv in (("send", f"--rig={rig}", "--connect", endpoint, "status"),
                 ("status", f"--rig={rig}", "--connect", endpoint),
                 ("calibrate", f"--rig={rig}", "--connect", endpoint, "--timeout", "0.2")):
        rc, out, err = _cli(capsys, *argv)
        assert rc != 0 and f"rig {rig!r} is not a rig name" in err, (argv, err)
    with pytest.raises(ConfigError, match=r"rig: String should match pattern"):
        config_from_dict({"rig": rig})


# ----------------------------------------------------------------------------- finding 9


def _listening_sockets() -> set[tuple[str, str]]:
    """(table, local address) of every TCP socket this process listens on and every UDP socket it has."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes and (table.startswith("udp") or f[3] == "0A"):  # 0A: LISTEN
                found.add((table, f[1]))
    return found


def _port_hex(port: int) -> str:
    return f"{port:04X}"


def test_a_client_session_listens_nowhere_unless_asked():
    port = free_port()
    daemon = open_session(listen=[f"tcp/127.0.0.1:{port}"])  # stands in for a daemon: listens where told
    try:
        before = _listening_sockets()
        assert {addr.split(":")[1] for _, addr in before} >= {_port_hex(port)}
        with Client("sim", f"tcp/127.0.0.1:{port}") as c:
            assert list(c._session.info.peers_zid()) == [daemon.zid()]
            assert _listening_sockets() == before, "the client session opened a listening socket"
        own = free_port()
        with Client("sim", (), f"tcp/127.0.0.1:{own}"):  # asked to listen: there, and only there
            assert _listening_sockets() - before == {("tcp", f"0100007F:{_port_hex(own)}")}
        peer = open_session(connect=[f"tcp/127.0.0.1:{port}"])  # a peer (plant, driver) without listen
        try:
            assert _listening_sockets() == before, "a peer session without listen endpoints opened one"
        finally:
            peer.close()
    finally:
        daemon.close()


def test_a_client_connected_to_two_daemons_does_not_link_them(tmp_path, capsys):
    pa, pb = free_port(), free_port()
    rig = f"twin{pa}"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = DaemonProcess(daemon_config(tmp_path / "a", rig, pa))
    b = DaemonProcess(daemon_config(tmp_path / "b", rig, pb))
    ea, eb = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    try:
        a.wait_serving()
        b.wait_serving()
        rc, out, err = _cli(capsys, "status", "--rig", rig, "--connect", ea, "--connect", eb)
        assert rc == 0, err
        time.sleep(1.0)  # time enough for Zenoh to link the daemons, if anything told them of each other
        rc, out, err = _cli(capsys, "send", "--rig", rig, "--connect", ea, "arm", "label=only-a")
        assert rc == 0 and json.loads(out)["state"] == "armed", (out, err)
        with Client(rig, ea) as ca, Client(rig, eb) as cb:
            sa, sb = ca.status(), cb.status()
        assert sa["state"] == "armed" and sa["fault"] is None
        assert sb["state"] == "disarmed" and sb["run"] is None and sb["last_fault"] is None, sb
        assert _cli(capsys, "send", "--rig", rig, "--connect", ea, "disarm")[0] == 0
    finally:
        for d in (a, b):
            assert d.stop() == 0, "".join(d.stderr)
