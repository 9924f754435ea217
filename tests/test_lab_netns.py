"""The lab network across machines, on one machine: network namespaces joined by veth pairs.

Five namespaces (names unique to this run, always deleted, even on failure): a switch
(a Linux bridge), the router's, two rigs' and a client's, each with one veth pair to the
bridge on a private /24. The router runs ``piezo-hil router`` with ``[security]``; each rig
runs ``piezo-hil serve`` (sim driver, 20 kHz, paced) that connects to the router only and
logs in as its rig's user; the client namespace runs ``piezo-hil rigs`` and a client program
(this module, ``python -m tests.test_lab_netns``) driven over its stdin. Checked:

- discovery: ``piezo-hil rigs`` in the client namespace lists both rigs, disarmed;
- commands to each rig through the router, and the read-only user's dropped at the router;
- telemetry of both rigs received completely through the router (block sample counters
  contiguous, no gap) while both run at 20 kHz;
- the router killed (SIGKILL) and started again: each rig keeps running and recording (its
  run file holds every sample from arm to disarm, contiguous, and its own counters say 0 lost
  samples and no fault), reconnects by itself, and its telemetry resumes at the client.

Judged on the daemons' own counters (lost samples, sample indices), never on wall time.
Skipped, with the reason, where network namespaces cannot be made (not root, no ``ip``).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT, daemon_config, wait_for

USERS = {"operator": "op-pw", "viewer": "view-pw", "rig1": "rig1-pw", "rig2": "rig2-pw"}
RIGS = ("rig1", "rig2")
PORT = 7447


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_problem() -> str | None:
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (.ci/run runs as root)"
    probe = f"php{uuid.uuid4().hex[:8]}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    try:
        for what, args in (("a bridge", ("link", "add", "br0", "type", "bridge")),
                           ("a veth pair", ("link", "add", "v0", "type", "veth", "peer", "name", "v1"))):
            out = _ip("-n", probe, *args, check=False)
            if out.returncode != 0:
                return f"cannot make {what} in a network namespace: {out.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


class Lab:
    """The namespaces and veth pairs of one test run; :meth:`close` deletes them all."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.subnet = f"10.{int(tag[:2], 16) % 200 + 20}.{int(tag[2:4], 16)}"
        self.switch = f"ph{tag}sw"
        self.hosts = {"router": f"ph{tag}r", "rig1": f"ph{tag}a", "rig2": f"ph{tag}b", "client": f"ph{tag}c"}
        self.address = {name: f"{self.subnet}.{i + 1}" for i, name in enumerate(self.hosts)}
        self.made: list[str] = []

    def open(self) -> "Lab":
        _ip("netns", "add", self.switch)
        self.made.append(self.switch)
        sw = ["-n", self.switch]
        _ip(*sw, "link", "add", "br0", "type", "bridge")
        _ip(*sw, "link", "set", "br0", "up")
        for i, (name, ns) in enumerate(self.hosts.items()):
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip(*sw, "link", "add", f"p{i}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip(*sw, "link", "set", f"p{i}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.address[name]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        return self

    def exec(self, host: str) -> list[str]:
        """The prefix that runs a command in ``host``'s namespace."""
        return ["ip", "netns", "exec", self.hosts[host]]

    def close(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            _ip("netns", "del", ns, check=False)
        self.made.clear()


def _secret(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o600)
    return path


class ClientProgram:
    """This module's :func:`_child` in the client namespace: one JSON request a line, one JSON answer a line."""

    def __init__(self, prefix: list[str], endpoint: str, users: Path, log: Path) -> None:
        self._log = open(log, "w")
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "tests.test_lab_netns", endpoint, str(users)],
                                     cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def ask(self, op: str, **kw: Any) -> Any:
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"the client program exited ({self.proc.poll()}); see {self._log.name}")
        answer = json.loads(line)
        if "failure" in answer:
            raise AssertionError(f"client program: {answer['failure']}")
        return answer["result"]

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.ask("quit")
            except (AssertionError, OSError, ValueError):
                pass
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def _gaps(blocks: list[list[int]]) -> list[tuple[int, int]]:
    """``(expected, got)`` wherever a block does not start where the previous one ended."""
    out = []
    for (k0, n0), (k1, _) in zip(blocks, blocks[1:]):
        if k1 != k0 + n0:
            out.append((k0 + n0, k1))
    return out


_wait = functools.partial(wait_for, step_s=0.2)  # each poll asks every namespace's client: a slower pace


@pytest.fixture
def lab():
    problem = _netns_problem()
    if problem is not None:
        pytest.skip(f"network namespaces unavailable: {problem}")
    net = Lab()
    try:
        yield net.open()
    finally:
        net.close()
        leftover = [ns for ns in (net.switch, *net.hosts.values()) if ns in _ip("netns", "list").stdout]
        assert not leftover, f"namespaces left behind: {leftover}"


@pytest.mark.timeout(300)
def test_two_rigs_behind_a_router_across_namespaces(lab, tmp_path):
    from piezo_hil.edges.runfile import RunFile
    from piezo_hil.testing import DaemonProcess, RouterProcess

    users = _secret(tmp_path / "users.txt", "".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tcp/{lab.address['router']}:{PORT}"
    router_cfg = tmp_path / "router.toml"
    router_cfg.write_text(f'[zenoh]\nlisten = ["{endpoint}"]\n\n[security]\nenabled = true\n'
                          f'dictionary_file = "{users}"\noperators = ["operator"]\n'
                          f'daemons = {json.dumps(list(RIGS))}\n')
    logs = tmp_path / "logs"
    logs.mkdir()
    started: list[Any] = []

    def router() -> RouterProcess:
        r = RouterProcess(router_cfg, cwd=ROOT, prefix=lab.exec("router"), log_path=logs / f"router{len(started)}.log")
        started.append(r)
        r.wait_serving(60)
        return r

    try:
        first_router = router()
        daemons = {}
        for rig in RIGS:
            pw = _secret(tmp_path / f"{rig}.password", USERS[rig] + "\n")
            cfg = daemon_config(tmp_path, rig, PORT, {
                "runs_dir": str(tmp_path / f"runs-{rig}"), "zenoh": {"listen": [], "connect": [endpoint]},
                "security": {"user": rig, "password_file": str(pw)}})
            daemons[rig] = DaemonProcess(cfg, cwd=ROOT, prefix=lab.exec(rig), log_path=logs / f"{rig}.log")
            started.append(daemons[rig])
        for d in daemons.values():
            d.wait_serving(120)

        # discovery, from the client's machine, as the read-only user
        _secret(tmp_path / "viewer.pw", USERS["viewer"] + "\n")
        listed = subprocess.run([*lab.exec("client"), sys.executable, "-m", "piezo_hil.cli", "rigs", "--connect",
                                 endpoint, "--user", "viewer", "--password-file", str(tmp_path / "viewer.pw")],
                                cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert listed.returncode == 0, listed.stderr
        rows = {line.split()[0]: line.split()[1] for line in listed.stdout.splitlines()[2:] if line.strip()}
        assert rows == {"rig1": "disarmed", "rig2": "disarmed"}, listed.stdout

        client = ClientProgram(lab.exec("client"), endpoint, _secret(tmp_path / "users.json", json.dumps(USERS)),
                               logs / "client.log")
        started.append(client)
        client.ask("subscribe", rigs=list(RIGS))
        runs = {}
        for rig in RIGS:
            arm = client.ask("send", rig=rig, user="operator", cmd={"type": "arm", "label": "netns"})
            assert arm["ok"] and arm["state"] == "armed", arm
            runs[rig] = arm["run"]
            step = client.ask("send", rig=rig, user="operator", cmd={"type": "step", "target_um": 4.0})
            assert step["ok"] and step["sample"] >= arm["sample"], step
        refused = client.ask("send", rig="rig1", user="viewer", cmd={"type": "disarm"}, timeout=1.0)
        assert "error" in refused and "no daemon answered" in refused["error"], refused

        # telemetry through the router: 1 s of both rigs (20,000 samples each), contiguous
        _wait(lambda: all(span[2] for span in client.ask("span").values()), 30, "telemetry of both rigs")
        start = client.ask("span")
        _wait(lambda: all(s[1] > start[r][1] + 20_000 for r, s in client.ask("span").items()), 60,
              "1 s of telemetry of both rigs")
        before = client.ask("blocks")
        for rig, blocks in before.items():
            assert not _gaps(blocks), f"{rig}: telemetry gaps through the router {_gaps(blocks)[:5]}"
            print(f"[netns] {rig}: {blocks[-1][0] + blocks[-1][1] - blocks[0][0]} samples received through the "
                  "router, contiguous")

        # the router dies and comes back: the rigs run on, record, reconnect
        first_router.kill()
        time.sleep(1.0)
        router()
        seen = {r: before[r][-1][0] for r in RIGS}
        _wait(lambda: all(s[1] > seen[r] + 10_000 for r, s in client.ask("span").items()), 60,
              "telemetry of both rigs after the router's restart")
        after = client.ask("blocks")
        for rig in RIGS:  # the outage was real: the telemetry went through the router only
            assert _gaps(after[rig]), f"{rig}: no telemetry was missed while the router was down"
        for rig in RIGS:
            status = client.ask("send", rig=rig, user="operator", cmd={"type": "status"})
            assert status["state"] == "armed" and status["fault"] is None, status
            assert status["loop"]["lost_samples"] == 0, f"{rig} lost samples: {status['loop']}"
            assert status["run"]["path"] == runs[rig], "the run went on in the same file"
            disarm = client.ask("send", rig=rig, user="operator", cmd={"type": "disarm"})
            assert disarm["ok"], disarm
        for rig in RIGS:
            run = _wait(lambda rig=rig: (lambda f: f if not f.truncated else None)(RunFile(runs[rig])), 30,
                        f"{rig}'s run file closed")
            blocks = [[b["first_sample"], len(b["flags"])] for b in run.iter_blocks()]
            assert blocks and not _gaps(blocks), f"{rig}: the run file has gaps {_gaps(blocks)[:5]}"
            recorded = blocks[-1][0] + blocks[-1][1] - blocks[0][0]
            assert recorded == sum(n for _, n in blocks) and recorded > 40_000, recorded
            print(f"[netns] {rig}: {recorded} samples recorded across the router restart, none lost")
    finally:
        for p in reversed(started):
            if isinstance(p, ClientProgram):
                p.close()
            else:
                p.stop(30.0, check=False)


# ----------------------------------------------------------------------------- the client program


def _child(endpoint: str, users_path: str) -> int:
    """The client namespace's program: requests on stdin, answers on stdout (see :class:`ClientProgram`)."""
    import threading

    from piezo_hil.edges.telemetry import peek_block
    from piezo_hil.service.client import Client

    users = json.loads(Path(users_path).read_text())
    clients: dict[tuple[str, str], Client] = {}
    blocks: dict[str, list[list[int]]] = {}
    lock = threading.Lock()
    subs = []

    def client(user: str, rig: str) -> Client:
        if (user, rig) not in clients:
            clients[user, rig] = Client(rig, endpoint, user=user, password=users[user])
        return clients[user, rig]

    def keep(rig: str):
        def on_block(payload: bytes) -> None:
            k, _, n = peek_block(payload)
            with lock:
                blocks[rig].append([k, n])
        return on_block

    def handle(req: dict[str, Any]) -> Any:
        op = req["op"]
        if op == "subscribe":
            for rig in req["rigs"]:
                blocks[rig] = []
                subs.append(client("operator", rig).subscribe_telemetry(keep(rig), raw=True))
            return None
        if op == "send":
            try:
                return client(req["user"], req["rig"]).command(req["cmd"], req.get("timeout", 10.0))
            except Exception as exc:
                return {"error": str(exc)}
        if op == "blocks":
            with lock:
                return {rig: sorted(b) for rig, b in blocks.items()}
        if op == "span":  # first sample, end of the latest block, blocks received
            with lock:
                return {rig: [min((k for k, _ in b), default=-1), max((k + n for k, n in b), default=-1), len(b)]
                        for rig, b in blocks.items()}
        raise ValueError(f"unknown op {op!r}")

    try:
        for line in sys.stdin:
            req = json.loads(line)
            if req["op"] == "quit":
                print(json.dumps({"result": None}), flush=True)
                break
            try:
                print(json.dumps({"result": handle(req)}), flush=True)
            except Exception as exc:
                print(json.dumps({"failure": f"{type(exc).__name__}: {exc}"}), flush=True)
    finally:
        for s in subs:
            s.close()
        for c in clients.values():
            c.close()
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], sys.argv[2]))
