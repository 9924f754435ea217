"""The lab router (``piezo-hil router``): its configs, and the access control it enforces.

A real router process on loopback with ``[security]`` (Zenoh usrpwd + the lab's access
control), a real daemon process that logs in to it as its rig's user, and clients that
log in as an operator, a read-only user and a rig's daemon user:

- the operator commands the rig through the router; the read-only user observes it
  (token, status, telemetry, ``piezo-hil rigs``) but its commands are dropped at the router
  (the daemon counts none of them);
- only a rig's own daemon may publish its telemetry or hold its token, and a daemon user
  cannot serve another rig;
- a session without credentials does not connect at all.

The configs: a router TOML is validated before anything starts (every user in the
dictionary, daemons distinct from operators); a zenohd JSON5 file runs as it is; and the
shipped ``configs/zenohd.json5`` says what ``configs/router.toml`` says.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import json5
import pytest

from piezo_hil.edges.routerconfig import load_router_config, router_config_from_dict
from piezo_hil.errors import ConfigError
from piezo_hil.service.client import Client, DaemonUnreachable
from piezo_hil.service.router import router_options, zenohd_config, zenohd_text
from piezo_hil.service.zenoh_session import open_session
from piezo_hil.testing import RouterProcess
from tests.conftest import ROOT, DaemonProcess, daemon_config, free_port, wait_for

USERS = {"operator": "op-pw", "viewer": "view-pw", "archive": "arch-pw", "rig1": "rig1-pw", "rig2": "rig2-pw"}


def secret_file(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o600)
    return path


def router_toml(tmp: Path, port: int, **security) -> Path:
    secret_file(tmp / "users.txt", "".join(f"{u}:{p}\n" for u, p in USERS.items()))
    sec = {"enabled": "true", "dictionary_file": '"users.txt"', "operators": '["operator"]',
           "archivers": '["archive"]', "daemons": '["rig1", "rig2"]', **security}
    path = tmp / "router.toml"
    path.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n\n[security]\n'
                    + "".join(f"{k} = {v}\n" for k, v in sec.items()))
    return path


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PIEZO_HIL_")}
    return subprocess.run([sys.executable, "-m", "piezo_hil.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env={**clean, **(env or {})})


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A secured router and daemon ``rig1`` behind it (listening nowhere itself)."""
    tmp = tmp_path_factory.mktemp("lab")
    port = free_port()
    router = RouterProcess(router_toml(tmp, port), cwd=ROOT)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        router.wait_serving()
        secret_file(tmp / "rig1.password", USERS["rig1"] + "\n")
        cfg = daemon_config(tmp, "rig1", free_port(), {
            "zenoh": {"listen": [], "connect": [endpoint]},
            "security": {"user": "rig1", "password_file": str(tmp / "rig1.password")}})
        daemon = DaemonProcess(cfg)
        try:
            daemon.wait_serving()
            yield endpoint, tmp, daemon, router
        finally:
            assert daemon.stop() == 0, daemon.log_tail()
    finally:
        assert router.stop() == 0, router.log_tail()


def login(endpoint: str, user: str) -> Client:
    return Client("rig1", endpoint, user=user, password=USERS[user])


def test_the_operator_commands_a_rig_through_the_router(lab):
    endpoint, _, _, router = lab
    with login(endpoint, "operator") as op:
        assert op.wait_alive(30)
        # the router logs the sessions that connect (to journald under systemd): mode, id, address
        log = lambda: "".join(router.stderr)  # noqa: E731
        wait_for(lambda: "session connected: peer" in log() and "session connected: client" in log(), 10,
                 "the router's log of the daemon's and the operator's sessions")
        assert op.command({"type": "arm", "label": "via-router"})["ok"]
        assert op.command({"type": "step", "target_um": 3.0})["ok"]
        reply = op.command({"type": "disarm"})
        assert reply["ok"] and reply["state"] == "disarmed", reply


def test_a_read_only_user_observes_but_cannot_command(lab):
    endpoint, tmp, _, _ = lab
    with login(endpoint, "operator") as op, login(endpoint, "viewer") as viewer:
        before = op.status()
        statuses, blocks = [], []
        subs = [viewer.subscribe_status(statuses.append), viewer.subscribe_telemetry(blocks.append, raw=True)]
        assert viewer.wait_alive(10), "the viewer sees the token"
        wait_for(lambda: statuses and blocks, 10, "status and telemetry for the viewer")
        for cmd in ({"type": "arm"}, {"type": "status"}):
            with pytest.raises(DaemonUnreachable):
                viewer.command(cmd, timeout=1.0)
        for s in subs:
            s.close()
        after = op.status()
    received = after["loop"]["commands"]["received"] - before["loop"]["commands"]["received"]
    assert received == 1, "the viewer's commands were dropped at the router (1: the operator's status)"
    assert after["state"] == "disarmed"
    secret_file(tmp / "viewer.pw", USERS["viewer"] + "\n")
    listed = run_cli("rigs", "--connect", endpoint, "--user", "viewer", "--password-file", str(tmp / "viewer.pw"))
    assert listed.returncode == 0, listed.stderr
    assert any(line.split()[:2] == ["rig1", "disarmed"] for line in listed.stdout.splitlines()), listed.stdout


def test_only_a_rigs_daemon_publishes_its_keys(lab):
    """A viewer's forged token and telemetry, and rig1's user serving rig2, are dropped at the router."""
    endpoint, _, _, _ = lab
    with login(endpoint, "operator") as op:
        blocks: list[bytes] = []
        sub = op.subscribe_telemetry(blocks.append, raw=True)
        forger = open_session(None, [endpoint], "client",
                              {"transport/auth/usrpwd": {"user": "viewer", "password": USERS["viewer"]}})
        impostor = open_session(None, [endpoint], "peer",
                                {"transport/auth/usrpwd": {"user": "rig1", "password": USERS["rig1"]}})
        try:
            token = forger.liveliness().declare_token("piezo/rig1/alive")
            forger.put("piezo/rig1/telemetry", b"forged")
            other = impostor.liveliness().declare_token("piezo/rig2/alive")
            queryable = impostor.declare_queryable("piezo/rig2/cmd", lambda q: q.reply(q.key_expr, b'{"ok": true}'))
            n = len(blocks)
            wait_for(lambda: len(blocks) > n + 200, 20, "200 more telemetry blocks")
            assert b"forged" not in blocks
            assert [e["rig"] for e in op.rigs(2.0)] == ["rig1"], "rig1's user cannot announce rig2"
            with Client("rig2", endpoint, user="operator", password=USERS["operator"]) as op2:
                with pytest.raises(DaemonUnreachable):
                    op2.command({"type": "status"}, timeout=1.0)
            status = op.status()
            assert status["fault"] is None, "the forged token never reached the daemon"
            token.undeclare()
            other.undeclare()
            queryable.undeclare()
        finally:
            forger.close()
            impostor.close()
        sub.close()


def test_observers_list_runs_but_only_operators_and_archivers_confirm_them(lab):
    """Confirming a run archived lets the rig delete it: the router drops a read-only user's confirmation."""
    endpoint, _, _, _ = lab
    key = "piezo/rig1/runs/20260101T000000.000Z_rig1_none.mcap/archived"
    body = b'{"size": 1, "crc32": 0, "archive": "x"}'
    for user, answered in (("viewer", False), ("operator", True), ("archive", True)):
        with login(endpoint, user) as c:
            listed = [r for r in c.session.get("piezo/rig1/runs", timeout=5.0)]
            assert listed and listed[0].ok is not None, f"{user} lists the runs"
            replies = list(c.session.get(key, payload=body, timeout=2.0))
            assert bool(replies) == answered, (user, replies)


def test_a_daemon_whose_rig_is_not_its_login_is_refused_before_it_starts(lab):
    """The router lets daemon user D serve ``piezo/D/...`` only: rig 'lab1' logged in as 'rig1' connected,
    printed its serving line and published nothing (no token, so `piezo-hil rigs` never listed it).

    ``serve --check-config`` and ``serve`` refuse it, naming both names and the rule; the same
    for ``--rig`` reusing a rig's config for another rig.
    """
    endpoint, tmp, daemon, _ = lab
    cfg = daemon_config(tmp, "lab1", free_port(), {"zenoh": {"listen": [], "connect": [endpoint]},
                                                   "security": {"user": "rig1",
                                                                "password_file": str(tmp / "rig1.password")}})
    why = "security.user: 'rig1' is not the rig 'lab1'"
    for args in (("--config", str(cfg)), ("--config", str(daemon.proc.args[daemon.proc.args.index("--config") + 1]),
                                           "--rig", "lab1")):
        checked = run_cli("serve", *args, "--check-config")
        assert checked.returncode == 1 and why in checked.stderr, checked.stdout + checked.stderr
        assert "serves piezo/rig1/... only" in checked.stderr, checked.stderr
    with DaemonProcess(cfg) as refused:
        try:
            rc = refused.proc.wait(60)
        except subprocess.TimeoutExpired:
            rc = None
    assert rc == 2 and why in "".join(refused.stderr), refused.log_tail()


def test_a_session_without_credentials_cannot_connect(lab):
    endpoint, _, _, _ = lab
    with pytest.raises(DaemonUnreachable, match="refused the Zenoh session"):
        Client("rig1", endpoint)
    with pytest.raises(DaemonUnreachable, match="wrong user name or password"):
        Client("rig1", endpoint, user="operator", password="wrong")


# ----------------------------------------------------------------------------- configs


def test_a_router_config_is_checked_before_the_router_starts(tmp_path):
    path = router_toml(tmp_path, 7447)
    config = load_router_config(path)
    assert config.security.dictionary_file == (tmp_path / "users.txt").resolve()
    assert router_options(config)["access_control"]["default_permission"] == "deny"
    with pytest.raises(ConfigError, match=r"daemons and operators or archivers share \['rig1'\]"):
        router_config_from_dict({"security": {"operators": ["rig1"], "daemons": ["rig1"]}})
    with pytest.raises(ConfigError, match=r"security.daemons: rig 'rig/\*' is not a rig name"):
        router_config_from_dict({"security": {"operators": ["op"], "daemons": ["rig/*"]}})
    with pytest.raises(ConfigError, match="enabled = true needs dictionary_file"):
        router_config_from_dict({"security": {"enabled": True, "operators": ["op"]}})
    with pytest.raises(ConfigError, match=r"zenoh.colour: Extra inputs are not permitted"):
        router_config_from_dict({"zenoh": {"colour": "red"}})
    with pytest.raises(ConfigError, match=r"security.daemons: \['rig3'\] not in security.dictionary_file"):
        router_options(load_router_config(router_toml(tmp_path, 7447, daemons='["rig1", "rig3"]')))
    (tmp_path / "users.txt").chmod(0o644)
    with pytest.raises(ConfigError, match="lets other users read or write it"):
        router_options(load_router_config(path))


def test_check_config_says_valid_or_why_not_in_one_line(tmp_path):
    ok = run_cli("router", "--config", str(router_toml(tmp_path, 7447)), "--check-config")
    assert ok.returncode == 0 and "is valid: listen tcp/127.0.0.1:7447; access control" in ok.stdout, ok.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[security]\nenabled = true\n")
    refused = run_cli("router", "--config", str(bad), "--check-config")
    assert refused.returncode == 1 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert "enabled = true needs dictionary_file" in refused.stderr


def test_a_zenohd_json5_config_runs_as_it_is(tmp_path):
    port = free_port()
    path = tmp_path / "zenohd.json5"
    path.write_text(f'// a zenohd config\n{{\n  listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}},  // no mode: router\n'
                    '  scouting: {multicast: {enabled: false}},\n}\n')
    with RouterProcess(path, cwd=ROOT) as router:
        line = router.wait_serving()
        assert f"tcp/127.0.0.1:{port}" in line and "no access control in the file" in line
        session = open_session(None, [f"tcp/127.0.0.1:{port}"], "client")  # reaches the router
        try:
            assert list(session.info.routers_zid())
        finally:
            session.close()
        empty = run_cli("rigs", "--connect", f"tcp/127.0.0.1:{port}", "--json", "--timeout", "0.5")
        assert empty.returncode == 0 and json.loads(empty.stdout) == [], empty.stderr
    assert router.proc.returncode == 0
    gone = run_cli("rigs", "--connect", f"tcp/127.0.0.1:{port}")
    assert gone.returncode == 2 and "nothing listens there: is `piezo-hil router` running?" in gone.stderr
    path.write_text('{mode: "peer"}')
    peer = run_cli("router", "--config", str(path), "--check-config")
    assert peer.returncode == 1 and "mode = 'peer'; piezo-hil router runs a router" in peer.stderr
    path.write_text("{listen: {endpoints: [tcp/oops]}}")
    broken = run_cli("router", "--config", str(path), "--check-config")
    assert broken.returncode == 1 and f"router config {path}: not valid JSON5" in broken.stderr
    path.write_text('{listen: {endpoints: ["tcp/127.0.0.1:99999"]}}')
    refused = run_cli("router", "--config", str(path), "--check-config")
    assert refused.returncode == 1 and "port 99999 is beyond 65535" in refused.stderr, refused.stderr
    path.write_text('{listen: ["tcp/127.0.0.1:7447"]}')
    typed = run_cli("router", "--config", str(path), "--check-config")
    assert typed.returncode == 1 and f"router config {path}:" in typed.stderr and "Traceback" not in typed.stderr
    path.write_text('{colour: "red"}')
    unknown = run_cli("router", "--config", str(path), "--check-config")
    assert unknown.returncode == 1 and "unknown field `colour`" in unknown.stderr, unknown.stderr


def test_the_shipped_zenohd_config_is_the_shipped_router_toml(tmp_path):
    """configs/zenohd.json5 (for zenohd) holds exactly what configs/router.toml makes piezo-hil router do."""
    import zenoh

    shipped = json5.loads((ROOT / "configs" / "zenohd.json5").read_text())
    users = secret_file(tmp_path / "users.txt", "".join(f"{u}:{p}\n" for u, p in USERS.items()))
    data = tomllib.loads((ROOT / "configs" / "router.toml").read_text())
    data["security"]["dictionary_file"] = str(users)
    config = router_config_from_dict(data)
    generated = zenohd_config(config)
    generated["transport"]["auth"]["usrpwd"]["dictionary_file"] = "/etc/piezo-hil/users.txt"
    assert shipped == generated, "regenerate configs/zenohd.json5: piezo-hil router --print-zenohd (docs/lab.md)"
    assert json5.loads(zenohd_text(config)) == zenohd_config(config)
    zenoh.Config.from_json5((ROOT / "configs" / "zenohd.json5").read_text())  # zenoh accepts it as it is


def test_the_router_stops_cleanly_on_sigterm(tmp_path):
    port = free_port()
    with RouterProcess(None, "--listen", f"tcp/127.0.0.1:{port}", cwd=ROOT) as router:
        assert "no access control" in router.wait_serving()
        time.sleep(0.2)
    assert router.proc.returncode == 0 and "piezo-hil router: stopped" in "".join(router.stdout)
