"""Access control: with ``[security]`` enabled, commands only from authenticated operators.

A real daemon process on loopback with Zenoh user/password authentication and access
control (:mod:`piezo_hil.security`), and clients that present no credentials, wrong ones,
a read-only user's, and an operator's:

- unauthenticated and wrongly authenticated sessions do not connect: no reply, no
  telemetry, no status, no liveliness token;
- an authenticated non-operator reads telemetry, status and the token, but its commands
  are dropped by Zenoh before the daemon (the daemon counts none of them) and change nothing;
- an operator's commands are accepted, from :class:`~piezo_hil.client.Client` and from
  ``piezo-hil send`` with ``--user/--password-file`` or the environment variables.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from piezo_hil.service.client import Client
from piezo_hil.service.client import DaemonUnreachable
from piezo_hil.edges.config import load_config
from piezo_hil.errors import ConfigError
from piezo_hil.service.security import access_control
from piezo_hil.service.security import client_credentials
from piezo_hil.service.security import read_dictionary
from piezo_hil.service.security import session_options
from piezo_hil.service.zenoh_session import open_session
from tests.conftest import ROOT, DaemonProcess, Observer, daemon_config, free_port, wait_for

USERS = {"operator": "s3cret-op", "viewer": "look-only"}


def secret_file(path, text: str):
    """Write a users or password file readable by its owner only (others are refused)."""
    path.write_text(text)
    path.chmod(0o600)
    return path


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    rig = f"ac{port}"
    # the rig's own login too: a second daemon of this rig logs in as it (security.user is the rig)
    secret_file(tmp / "users.txt", "".join(f"{u}:{p}\n" for u, p in {**USERS, rig: "rig-pw"}.items()))
    secret_file(tmp / "operator.pw", USERS["operator"] + "\n")
    secret_file(tmp / "rig.pw", "rig-pw\n")
    cfg = daemon_config(tmp, rig, port, {"security": {"enabled": True, "dictionary_file": str(tmp / "users.txt"),
                                                      "operators": ["operator"]}})
    daemon = DaemonProcess(cfg)
    try:
        daemon.wait_serving()
        yield daemon, port, rig, tmp
    finally:
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)


def observe(port: int, rig: str, seconds: float = 0.6, **creds) -> tuple[Observer, bool]:
    """An observer with telemetry, after ``seconds`` of listening, and whether it sees the token."""
    obs = Observer(port, rig, telemetry=True, **creds)
    time.sleep(seconds)
    return obs, obs.client.alive(1.0)


def test_an_operator_is_accepted(secured):
    _, port, rig, _ = secured
    obs, alive = observe(port, rig, user="operator", password=USERS["operator"])
    try:
        assert alive
        wait_for(lambda: obs.statuses and obs.telemetry, what="status and telemetry")
        arm = obs.send({"type": "arm", "label": "secured"})
        assert arm["ok"], arm
        assert obs.send({"type": "step", "target_um": 4.0})["ok"]
        assert obs.send({"type": "disarm"})["ok"]
    finally:
        obs.close()


@pytest.mark.parametrize("creds", [{}, {"user": "operator", "password": "wrong"},
                                   {"user": "intruder", "password": "x"}],
                         ids=["unauthenticated", "wrong-password", "unknown-user"])
def test_sessions_without_valid_credentials_cannot_connect(secured, creds):
    _, port, rig, _ = secured
    hint = (rf"authentication failed: .* refused the Zenoh session of user '{creds['user']}': wrong user name or "
            "password" if creds else r"refused the Zenoh session: .* refuses sessions without --user/--password-file")
    with pytest.raises(DaemonUnreachable, match=hint):
        Client(rig, f"tcp/127.0.0.1:{port}", **creds)  # the transport does not open: no data, no command


def test_an_observer_reads_but_its_commands_are_refused(secured):
    _, port, rig, _ = secured
    with Client(rig, f"tcp/127.0.0.1:{port}", user="operator", password=USERS["operator"]) as op:
        before = op.status()
        obs, alive = observe(port, rig, user="viewer", password=USERS["viewer"])
        try:
            assert alive, "an authenticated user sees the token"
            wait_for(lambda: obs.statuses and obs.telemetry, what="status and telemetry for the observer")
            for cmd in ({"type": "arm"}, {"type": "status"}, {"type": "step", "target_um": 5.0}):
                with pytest.raises(DaemonUnreachable, match="among the daemon's security.operators"):
                    obs.send(cmd, timeout=1.0)
        finally:
            obs.close()
        after = op.status()
    assert after["state"] == before["state"] == "disarmed" and after["run"] is None
    received = after["loop"]["commands"]["received"] - before["loop"]["commands"]["received"]
    assert received == 1, "the observer's commands never reached the daemon (1: the operator's status)"


def test_piezo_hil_send_takes_credentials_from_options_or_environment(secured):
    _, port, rig, tmp = secured
    base = [sys.executable, "-m", "piezo_hil.cli", "send", "--rig", rig, "--connect", f"tcp/127.0.0.1:{port}",
            "--timeout", "2"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIEZO_HIL_")}

    def run(*args, **extra_env):
        return subprocess.run(base + list(args), cwd=ROOT, capture_output=True, text=True, timeout=60,
                              env={**env, **extra_env})

    ok = run("--user", "operator", "--password-file", str(tmp / "operator.pw"), "status")
    assert ok.returncode == 0 and '"ok": true' in ok.stdout, ok.stderr
    by_env = run("status", PIEZO_HIL_USER="operator", PIEZO_HIL_PASSWORD_FILE=str(tmp / "operator.pw"))
    assert by_env.returncode == 0, by_env.stderr
    anon = run("status")
    assert anon.returncode == 2 and "--user/--password-file" in anon.stderr, anon.stderr
    usage = run("--password-file", str(tmp / "operator.pw"), "status")
    assert usage.returncode == 2 and "--password-file without --user" in usage.stderr
    # a read-only user watches the status publications (the status *command* is a command)
    secret_file(tmp / "viewer.pw", USERS["viewer"] + "\n")
    watch = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "status", "--rig", rig, "--connect",
                            f"tcp/127.0.0.1:{port}", "--watch", "--count", "1", "--timeout", "5"], cwd=ROOT,
                           capture_output=True, text=True, timeout=60,
                           env={**env, "PIEZO_HIL_USER": "viewer", "PIEZO_HIL_PASSWORD_FILE": str(tmp / "viewer.pw")})
    assert watch.returncode == 0 and '"state": "disarmed"' in watch.stdout, watch.stderr
    refused = run("--user", "viewer", "--password-file", str(tmp / "viewer.pw"), "status")
    assert refused.returncode == 2 and "security.operators" in refused.stderr


def test_a_duplicate_rig_is_seen_through_access_control(secured, tmp_path):
    """The access rules let another daemon's token and start-up query through on piezo/<rig>/alive."""
    _, port, rig, tmp = secured
    endpoint = f"tcp/127.0.0.1:{port}"
    second = DaemonProcess(daemon_config(tmp_path, rig, free_port(), {
        "security": {"enabled": True, "dictionary_file": str(tmp / "users.txt"), "operators": ["operator"],
                     "user": rig, "password_file": str(tmp / "rig.pw")},
        "zenoh": {"connect": [endpoint]}}))
    try:
        assert second.proc.wait(90) == 1
    finally:
        second.kill()
    wait_for(lambda: "is already served on this network" in "".join(second.stderr), 10, "the refusal")
    with Client(rig, endpoint, user="operator", password=USERS["operator"]) as op:
        assert op.status()["state"] == "disarmed"
        viewer = open_session(None, [endpoint], "client",
                              {"transport/auth/usrpwd": {"user": "viewer", "password": USERS["viewer"]}})
        token = viewer.liveliness().declare_token(f"piezo/{rig}/alive")
        try:
            wait_for(lambda: (op.status()["fault"] or {}).get("kind") == "duplicate_rig", what="the fault")
        finally:
            token.undeclare()
            viewer.close()
        wait_for(lambda: op.command({"type": "arm"})["ok"], what="arm once the token is gone")
        assert op.command({"type": "disarm"})["ok"]
        wait_for(lambda: op.status()["state"] == "disarmed" and not op.status()["ramping"], what="disarmed")


# ----------------------------------------------------------------------------- configuration


def test_security_config_is_checked_before_the_daemon_starts(tmp_path):
    users = secret_file(tmp_path / "users.txt", "alice:pw\nbob:pw2\n")
    base = {"rig": "lab", "security": {"enabled": True, "dictionary_file": str(users), "operators": ["alice"]}}
    from piezo_hil.edges.config import config_from_dict

    opts = session_options(config_from_dict(base))
    assert opts["transport/auth/usrpwd"] == {"dictionary_file": str(users.resolve())}
    assert opts["access_control"] == access_control("lab", ["alice"])
    with pytest.raises(ConfigError, match=r"security: .*enabled = true needs dictionary_file"):
        config_from_dict({"security": {"enabled": True, "operators": ["alice"]}})
    with pytest.raises(ConfigError, match="user and password_file go together"):
        config_from_dict({"security": {"user": "rig1"}})
    with pytest.raises(ConfigError, match=r"security.operators: \['carol'\] not in security.dictionary_file"):
        session_options(config_from_dict({**base, "security": {**base["security"], "operators": ["carol"]}}))
    with pytest.raises(ConfigError, match=r"zenoh.options: access_control is set by \[security\]"):
        session_options(config_from_dict({**base, "zenoh": {"options": {"access_control/enabled": False}}}))
    users.write_text("alice\n")
    with pytest.raises(ConfigError, match="line 1: expected user:password"):
        read_dictionary(users)
    with pytest.raises(ConfigError, match="has no password"):
        client_credentials("alice", environ={})
    assert client_credentials(environ={"PIEZO_HIL_USER": "a", "PIEZO_HIL_PASSWORD": "p"}) == ("a", "p")
    assert client_credentials(environ={}) is None


def test_the_shipped_secure_config_loads_with_its_users_file(tmp_path):
    shutil.copy(ROOT / "configs" / "daemon_secure.toml", tmp_path / "daemon_secure.toml")
    shutil.copy(ROOT / "configs" / "model_sim.json", tmp_path / "model_sim.json")
    secret_file(tmp_path / "users.txt", "operator:x\n")
    cfg = load_config(tmp_path / "daemon_secure.toml")
    assert cfg.security.enabled and cfg.security.dictionary_file == (tmp_path / "users.txt").resolve()
    opts = session_options(cfg)
    assert opts["access_control"]["policies"][1] == {"rules": ["command-in", "command-out"], "subjects": ["operators"]}
    (tmp_path / "users.txt").unlink()
    with pytest.raises(ConfigError, match="security.dictionary_file .*users.txt: cannot read"):
        session_options(cfg)
