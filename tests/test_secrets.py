"""No secret in any run file, status, reply or log (issue 9, finding 10).

- credentials in ``[zenoh.options]`` are redacted in the run's ``/config`` message and
  ``piezo_hil.config`` metadata: the password appears in no artifact (the MCAP bytes,
  status publications, command replies, the daemon's stdout and stderr);
- the daemon's own credentials (``security.user`` / ``password_file``) log it in to a
  router that requires authentication without ``security.enabled``;
- users and password files that other users may read are refused, naming file and mode;
- ``configs/users.txt`` and password files are git-ignored.
"""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from piezo_hil.edges.config import REDACTED
from piezo_hil.edges.config import config_from_dict
from piezo_hil.edges.config import load_config
from piezo_hil.edges.config import redact_secrets
from piezo_hil.errors import ConfigError
from piezo_hil.service.security import client_credentials
from piezo_hil.service.security import read_password
from piezo_hil.service.security import session_options
from piezo_hil.service.zenoh_session import open_session
from tests.conftest import ROOT, DaemonProcess, Observer, closed_run, daemon_config, free_port, wait_for

PASSWORD = "Pw-9f3c1e7a-never-written"
CLIENT_PASSWORD = "op-4d2b-never-written"


def _secret(path, text: str, mode: int = 0o600):
    path.write_text(text)
    path.chmod(mode)
    return path


def test_zenoh_option_credentials_reach_no_run_file_status_reply_or_log(tmp_path):
    port = free_port()
    rig = f"sec{port}"
    # TLS-style keys and a nested form, next to a setting that is no secret
    options = {"transport/auth/usrpwd": {"user": "rig1", "password": PASSWORD},
               "transport": {"link": {"tls": {"listen_private_key_base64": PASSWORD}}},
               "queries_default_timeout": 10000}
    cfg = config_from_dict({"zenoh": {"options": options}})
    recorded = cfg.to_dict()["zenoh"]["options"]
    assert recorded == {"transport/auth/usrpwd": REDACTED,
                        "transport": {"link": {"tls": {"listen_private_key_base64": REDACTED}}},
                        "queries_default_timeout": 10000}
    assert cfg.zenoh.options == options  # the session itself still gets them
    # a real daemon with its router login in zenoh.options (and a dictionary, so clients can log in)
    users = _secret(tmp_path / "users.txt", f"op:{CLIENT_PASSWORD}\n")
    path = daemon_config(tmp_path, rig, port)
    path.write_text(path.read_text().replace("[zenoh]", "[zenoh.options]\n"
                                             f'"transport/auth/usrpwd" = {{ user = "rig1", password = "{PASSWORD}", '
                                             f'dictionary_file = "{users}" }}\n\n[zenoh]'))
    assert load_config(path).zenoh.options["transport/auth/usrpwd"]["password"] == PASSWORD
    daemon = DaemonProcess(path)
    replies = []
    try:
        daemon.wait_serving()
        obs = Observer(port, rig, user="op", password=CLIENT_PASSWORD)
        try:
            for cmd in ({"type": "status"}, {"type": "arm", "label": "secret"}, {"type": "step", "target_um": 3.0},
                        {"type": "status"}, {"type": "disarm"}):
                replies.append(obs.send(cmd))
            run_path = replies[1]["run"]
            wait_for(lambda: len(obs.statuses) >= 3, what="status publications")
            statuses = list(obs.statuses)
        finally:
            obs.close()
    finally:
        assert daemon.stop() == 0, "".join(daemon.stderr)
    run = closed_run(run_path)
    assert run.config()["zenoh"]["options"] == {"transport/auth/usrpwd": REDACTED}
    assert run.metadata()["piezo_hil.config"]["zenoh"]["options"] == {"transport/auth/usrpwd": REDACTED}
    artifacts = {"run file": open(run_path, "rb").read(),
                 "replies": json.dumps(replies).encode(),
                 "status publications": json.dumps(statuses).encode(),
                 "stdout": "".join(daemon.stdout).encode(),
                 "stderr": "".join(daemon.stderr).encode()}
    for name, data in artifacts.items():
        for secret in (PASSWORD, CLIENT_PASSWORD):
            assert secret.encode() not in data, f"a password is in the {name}"
    assert all(r["ok"] for r in replies), replies


def test_redact_secrets_leaves_other_settings():
    cfg = {"rig": "r", "zenoh": {"listen": ["tcp/127.0.0.1:1"], "options": {"scouting/gossip/enabled": False,
                                                                            "Transport/Auth/UsrPwd/Password": "x"}},
           "driver": {"name": "remote", "options": {"rig": "p", "zenoh": {"transport/auth/usrpwd": {"user": "u"}}}},
           "security": {"user": "rig1", "password_file": "/x/rig1.password"}}
    out = redact_secrets(cfg)
    assert out["zenoh"] == {"listen": ["tcp/127.0.0.1:1"], "options": {"scouting/gossip/enabled": False,
                                                                       "Transport/Auth/UsrPwd/Password": REDACTED}}
    assert out["driver"]["options"] == {"rig": "p", "zenoh": {"transport/auth/usrpwd": REDACTED}}
    assert out["security"] == cfg["security"] and out["rig"] == "r"
    assert cfg["zenoh"]["options"]["Transport/Auth/UsrPwd/Password"] == "x"  # not modified


def test_router_credentials_in_security_work_without_access_control(tmp_path):
    """A daemon that only logs in to a router: security.user / password_file, enabled = false."""
    router_port, port = free_port(), free_port()
    rig = f"rt{port}"
    users = _secret(tmp_path / "router-users.txt", f"{rig}:{PASSWORD}\n")
    router = open_session([f"tcp/127.0.0.1:{router_port}"],
                          extra={"transport/auth/usrpwd": {"dictionary_file": str(users)}})
    try:
        _secret(tmp_path / "rig1.password", PASSWORD + "\n")
        path = daemon_config(tmp_path, rig, port, {"zenoh": {"connect": [f"tcp/127.0.0.1:{router_port}"]},
                                                   "security": {"user": rig,
                                                                "password_file": str(tmp_path / "rig1.password")}})
        cfg = load_config(path)
        assert not cfg.security.enabled
        assert session_options(cfg)["transport/auth/usrpwd"] == {"user": rig, "password": PASSWORD}
        daemon = DaemonProcess(path)
        try:
            daemon.wait_serving()
            replies = list(router.get(f"piezo/{rig}/cmd", payload=json.dumps({"type": "status"}), timeout=5.0))
            status = json.loads(replies[0].ok.payload.to_bytes())
            assert status["state"] == "disarmed" and status["rig"] == rig
        finally:
            assert daemon.stop() == 0, "".join(daemon.stderr)
        assert PASSWORD not in "".join(daemon.stdout + daemon.stderr)
    finally:
        router.close()
    with pytest.raises(ConfigError, match=r"zenoh.options: transport/auth/usrpwd is set by \[security\]"):
        session_options(config_from_dict({"rig": "rig1",
                                          "security": {"user": "rig1", "password_file": str(tmp_path / "rig1.password")},
                                          "zenoh": {"options": {"transport/auth/usrpwd/user": "x"}}}))


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660], ids=oct)
def test_secret_files_other_users_may_read_are_refused(tmp_path, mode):
    users = _secret(tmp_path / "users.txt", "operator:x\n", mode)
    pw = _secret(tmp_path / "rig1.password", "x\n", mode)
    cfg = config_from_dict({"security": {"enabled": True, "dictionary_file": str(users), "operators": ["operator"]}})
    with pytest.raises(ConfigError, match=rf"security.dictionary_file {users}: mode {mode:04o} lets other users "
                                          rf"read or write it; it holds passwords: chmod 600"):
        session_options(cfg)
    with pytest.raises(ConfigError, match=rf"security.password_file {pw}: mode {mode:04o}"):
        session_options(config_from_dict({"rig": "rig1", "security": {"user": "rig1", "password_file": str(pw)}}))
    with pytest.raises(ConfigError, match=rf"password file {pw}: mode {mode:04o}"):
        client_credentials("operator", pw, environ={})
    users.chmod(0o600)
    pw.chmod(0o400)
    assert session_options(cfg)["transport/auth/usrpwd"]["dictionary_file"] == str(users.resolve())
    assert read_password(pw) == "x"


def test_serve_refuses_a_world_readable_users_file(tmp_path):
    port = free_port()
    users = _secret(tmp_path / "users.txt", "operator:x\n", 0o644)
    path = daemon_config(tmp_path, f"wr{port}", port, {"security": {"enabled": True, "dictionary_file": str(users),
                                                                    "operators": ["operator"]}})
    daemon = DaemonProcess(path)
    try:
        assert daemon.proc.wait(90) == 2
    finally:
        daemon.kill()
    wait_for(lambda: f"security.dictionary_file {users}: mode 0644" in "".join(daemon.stderr), 10, "the message")


def test_users_and_password_files_are_git_ignored(tmp_path):
    if shutil.which("git") is None or subprocess.run(["git", "-C", str(ROOT), "rev-parse"],
                                                     capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    paths = ["configs/users.txt", "configs/rig1.password", "users.txt", "lab/operator.password"]
    ignored = subprocess.run(["git", "-C", str(ROOT), "check-ignore", "--no-index", *paths],
                             capture_output=True, text=True).stdout.split()
    assert ignored == paths
