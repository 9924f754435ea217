"""The command-line dispatch."""

import pytest

from piezo_hil import __version__
from piezo_hil.cli import COMMANDS, main


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and __version__ in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0 and "usage: piezo-hil " + name in capsys.readouterr().out


# ----------------------------------------------------------------------------- user errors (issue 9, finding 14)

from piezo_hil.testing import free_port as _free_port  # noqa: E402
from piezo_hil.service.zenoh_session import open_session  # noqa: E402


def _run(argv, capsys) -> tuple[int, str]:
    """``main(argv)``: its exit status (argparse's too) and stderr; a traceback fails the test."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    return rc, capsys.readouterr().err


NOBODY = "tcp/127.0.0.1:1"  # nothing listens on port 1


@pytest.mark.parametrize("argv, message", [
    (["send", "--connect", NOBODY, "--timeout", "0", "step", "target_um=NaN"],
     "field 'target_um=NaN': NaN is not a number a command accepts"),
    (["send", "--connect", NOBODY, "--timeout", "0", "step", "target_um=-Infinity"],
     "field 'target_um=-Infinity': -Infinity is not a number"),
    (["send", "--connect", NOBODY, "--timeout", "0", "--json", '{"type": "step", "target_um": NaN}'],
     "--json: NaN is not a number a command accepts"),
    (["send", "--connect", "foo", "status"], "connect endpoint 'foo': Endpoints must be of the form"),
    (["send", "--listen", "foo", "status"], "listen endpoint 'foo'"),
    (["send", "--connect", "tcp/127.0.0.1:99999", "status"], "port 99999 is beyond 65535"),
    (["send", "--connect", NOBODY, "--timeout", "nan", "status"], "argument --timeout: 'nan' must be a finite"),
    (["send", "--connect", NOBODY, "--timeout", "-1", "status"], "argument --timeout: '-1' must be a finite"),
    (["send", "--connect", NOBODY, "--timeout", "1e300", "status"], "argument --timeout: '1e300' must be"),
    (["status", "--connect", "foo"], "connect endpoint 'foo'"),
    (["status", "--connect", NOBODY, "--timeout", "nan", "--watch"], "argument --timeout: 'nan'"),
    (["calibrate", "--connect", "foo"], "connect endpoint 'foo'"),
    (["calibrate", "--connect", NOBODY, "--timeout", "-1"], "argument --timeout: '-1'"),
    (["plant", "--listen", "foo"], "listen endpoint 'foo'"),
    (["serve", "--listen", "foo"], "listen endpoint 'foo'"),
    (["bench", "--only", "latency", "--commands", "-5"], "--commands -5 must be >= 1"),
])
def test_malformed_cli_input_is_a_one_line_message_and_a_nonzero_exit(argv, message, capsys):
    rc, err = _run(argv, capsys)
    assert rc not in (0, None), err
    assert "Traceback" not in err and message in err.strip().splitlines()[-1], err
    assert " at /" not in err, "no Rust source locations in the message"


def test_plant_with_a_nan_gap_is_a_message(capsys):
    rc, err = _run(["plant", "--listen", f"tcp/127.0.0.1:{_free_port()}", "--max-gap-ms", "nan"], capsys)
    assert rc == 2 and "--max-gap-ms nan: max_gap_s: nan must be finite and >= 0" in err, err


@pytest.fixture
def authenticated_listener(tmp_path):
    """A Zenoh peer on a free port that admits only alice:secret (as a daemon with [security] does)."""
    users = tmp_path / "users.txt"
    users.write_text("alice:secret\n")
    port = _free_port()
    s = open_session([f"tcp/127.0.0.1:{port}"], None, "peer",
                     {"transport/auth/usrpwd": {"dictionary_file": str(users), "user": "alice", "password": "secret"}})
    (tmp_path / "wrong.pw").write_text("not-the-password\n")
    (tmp_path / "wrong.pw").chmod(0o600)  # a password file others may read is refused
    try:
        yield f"tcp/127.0.0.1:{port}", tmp_path / "wrong.pw"
    finally:
        s.close()


def test_a_wrong_password_is_reported_as_an_authentication_failure(authenticated_listener, capsys, monkeypatch):
    endpoint, wrong = authenticated_listener
    for name in ("PIEZO_HIL_USER", "PIEZO_HIL_PASSWORD", "PIEZO_HIL_PASSWORD_FILE"):
        monkeypatch.delenv(name, raising=False)
    rc, err = _run(["send", "--connect", endpoint, "--timeout", "1", "--user", "alice", "--password-file",
                    str(wrong), "status"], capsys)
    assert rc == 2 and "authentication failed" in err and "user 'alice'" in err, err
    assert "running there" not in err
    rc, err = _run(["send", "--connect", endpoint, "--timeout", "1", "status"], capsys)
    assert rc == 2 and "refuses sessions without --user/--password-file" in err, err
    rc, err = _run(["send", "--connect", NOBODY, "--timeout", "0.5", "status"], capsys)
    assert rc == 2 and "is `piezo-hil serve --rig sim` running there?" in err, err
