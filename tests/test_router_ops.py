"""Operations of a lab: ``serve --check-config`` and the systemd units in ``configs/systemd/``.

- ``serve --check-config`` validates a config with everything it names (the model file, the
  driver's options, the security files, the Zenoh endpoints) without starting anything: exit
  0 and a summary line, or exit 1 and one line saying what is wrong;
- the units are valid for systemd (``systemd-analyze verify``, where it exists: no warning),
  their command lines are valid ``piezo-hil`` command lines, and ``serve``'s restarts on
  failure, logs to journald and does not restart on a bad config (exit status 2). That the
  daemon starts disarmed (0 V, no run) after a crash is ``tests/test_restart.py``.
"""

from __future__ import annotations

import configparser
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

UNITS = ROOT / "configs" / "systemd"


def check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "piezo_hil.cli", "serve", "--check-config", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def secret(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o600)
    return path


def test_check_config_accepts_the_shipped_configs_without_starting(tmp_path):
    ok = check("--runs", str(tmp_path / "runs"))
    assert ok.returncode == 0, ok.stderr
    assert "is valid: rig sim, driver sim at 20000 Hz" in ok.stdout and "listen tcp/127.0.0.1:7447" in ok.stdout
    assert not (tmp_path / "runs").exists(), "nothing was started: no runs folder"
    lab = tmp_path / "lab.toml"
    lab.write_text((ROOT / "configs" / "daemon_lab.toml").read_text().replace(
        'model = "model_sim.json"', f'model = "{ROOT / "configs" / "model_sim.json"}"'))
    missing = check("--config", str(lab))
    assert missing.returncode == 1 and "security.password_file" in missing.stderr and "cannot read" in missing.stderr
    secret(tmp_path / "rig1.password", "pw\n")
    good = check("--config", str(lab))
    assert good.returncode == 0 and "connect tcp/192.168.1.10:7447" in good.stdout, good.stderr


@pytest.mark.parametrize("edit, message", [
    (("sample_rate_hz = 20000.0", "sample_rate_hz = 5.0"), "sample_rate_hz"),
    (('model = "model_sim.json"', 'model = "nowhere.json"'), "nowhere.json"),
    (('name = "sim"', 'name = "no-such-driver"'), "no-such-driver"),
    (('[driver.options]', '[driver.options]\ncolour = "red"'), "colour"),
    (('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:99999"]'), "port 99999 is beyond 65535"),
], ids=["bound", "model-file", "driver", "driver-option", "endpoint"])
def test_check_config_names_the_problem_in_one_line(tmp_path, edit, message):
    text = (ROOT / "configs" / "daemon_sim.toml").read_text()
    assert edit[0] in text
    path = tmp_path / "daemon.toml"
    path.write_text(text.replace(edit[0], edit[1], 1).replace('model = "', f'model = "{ROOT / "configs"}/', 1))
    out = check("--config", str(path))
    assert out.returncode == 1, out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezo-hil serve: ") and message in lines[0], out.stderr


def _unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str
    parser.read(UNITS / name)
    return parser


def test_the_units_run_valid_command_lines_with_restart_and_journald():
    from piezo_hil.cli import COMMANDS, _parser

    names = sorted(p.name for p in UNITS.glob("*.service"))
    assert names == ["piezo-hil-archive.service", "piezo-hil-router.service", "piezo-hil-serve@.service"]
    for name in names:
        service = _unit(name)["Service"]
        assert service["Restart"] == "on-failure" and service["RestartPreventExitStatus"] == "2"
        assert service["StandardOutput"] == service["StandardError"] == "journal"
        argv = shlex.split(service["ExecStart"].replace("%i", "rig1"))
        assert argv[0] == "/opt/piezo-hil/.venv/bin/piezo-hil"
        if argv[1] not in COMMANDS:  # `archive` lands with the runs archive
            continue
        args = _parser(argv[1]).parse_args(argv[1:])  # SystemExit on a flag the command does not take
        assert args.command == argv[1]
    serve = _unit("piezo-hil-serve@.service")["Service"]
    assert "--config /etc/piezo-hil/%i.toml" in serve["ExecStart"] and serve["KillSignal"] == "SIGTERM"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_accepts_the_units(tmp_path):
    exe = Path(sys.executable).with_name("piezo-hil")
    if not exe.exists():
        pytest.skip(f"{exe} is not installed (pip install -e .)")
    for unit in UNITS.glob("*.service"):
        text = unit.read_text().replace("/opt/piezo-hil/.venv/bin/piezo-hil", str(exe))
        text = text.replace("User=piezo-hil", "User=root").replace("Group=piezo-hil", "Group=root")
        copy = tmp_path / unit.name.replace("@.", "@rig1.")
        copy.write_text(text)
        out = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60,
                             env={**os.environ, "SYSTEMD_LOG_LEVEL": "warning"})
        complaints = [line for line in out.stderr.splitlines() if copy.name in line]
        assert out.returncode == 0 and not complaints, out.stderr
