"""Diagnostics through :mod:`logging`: one logger per layer, ``--log-level`` on serve and plant."""

from __future__ import annotations

import io
import logging

import pytest

from piezo_hil import cli
from piezo_hil.logs import LEVELS, SERVICE, Throttle, configure_logging
from tests.conftest import DaemonProcess, daemon_config, free_port


@pytest.fixture
def restore_piezo_logger():
    root = logging.getLogger("piezo_hil")
    saved = (list(root.handlers), root.level, root.propagate)
    yield
    root.handlers[:] = saved[0]
    root.setLevel(saved[1])
    root.propagate = saved[2]


def test_throttle_passes_one_record_per_interval_and_counts_the_rest(restore_piezo_logger):
    stream = io.StringIO()
    configure_logging("info", stream)
    log = logging.getLogger(SERVICE)
    throttle = Throttle(interval_s=0.0)
    assert throttle.log(log, logging.WARNING, "reply failed: %s", "a")
    throttle.interval_s = 3600.0
    assert throttle.log(log, logging.WARNING, "reply failed: %s", "b")
    assert not throttle.log(log, logging.WARNING, "reply failed: %s", "c")
    assert not throttle.log(log, logging.WARNING, "reply failed: %s", "d")
    assert throttle.suppressed == 2
    throttle.interval_s, throttle._next = 0.0, 0.0
    assert throttle.log(log, logging.WARNING, "reply failed: %s", "e")
    lines = stream.getvalue().splitlines()
    assert [line.split(": ", 1)[1] for line in lines] == [
        "reply failed: a", "reply failed: b", "reply failed: e (2 more like this suppressed)"]
    assert all(f" WARNING {SERVICE}: " in line for line in lines)
    assert not throttle.log(log, logging.DEBUG, "hidden")  # below the level: neither logged nor counted
    assert throttle.suppressed == 0


def test_configure_logging_sets_the_level_of_every_layer(restore_piezo_logger):
    stream = io.StringIO()
    configure_logging("warning", stream)
    logging.getLogger("piezo_hil.drivers").info("an info line")
    logging.getLogger("piezo_hil.loop").warning("a warning line")
    assert "an info line" not in stream.getvalue()
    assert "WARNING piezo_hil.loop: a warning line" in stream.getvalue()
    with pytest.raises(ValueError, match="log level 'loud' is not one of debug, info"):
        configure_logging("loud")


@pytest.mark.parametrize("command", ["serve", "plant"])
def test_an_invalid_log_level_is_an_argparse_error(command, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--log-level", "loud"])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "--log-level: invalid choice: 'loud'" in err and "debug" in err


@pytest.mark.parametrize("command", ["serve", "plant"])
def test_log_level_is_case_insensitive_and_defaults_to_info(command):
    parser = cli._parser(command)
    assert parser.parse_args([command]).log_level == "info"
    assert parser.parse_args([command, "--log-level", "DEBUG"]).log_level == "debug"
    assert set(LEVELS) == {"debug", "info", "warning", "error", "critical"}


def _serve_once(tmp_path, *extra: str) -> str:
    port = free_port()
    daemon = DaemonProcess(daemon_config(tmp_path, f"log{port}", port), *extra)
    try:
        daemon.wait_serving()
    finally:
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)
    assert any("serving piezo/" in line for line in daemon.stdout)  # stdout unchanged by the level
    return "".join(daemon.stderr)


def test_serve_log_level_debug_shows_debug_and_warning_hides_info(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    debug = _serve_once(tmp_path / "a", "--log-level", "debug")
    assert f"DEBUG {SERVICE}: zenoh session " in debug, debug
    assert f"INFO {SERVICE}: no other daemon serves rig" in debug, debug
    quiet = _serve_once(tmp_path / "b", "--log-level", "warning")
    assert "DEBUG" not in quiet and "INFO" not in quiet, quiet
