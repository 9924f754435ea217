"""The loop as a package of collaborators (issue 10): one command table, no sink guards, logging."""

from __future__ import annotations

import ast
import logging
import typing
from pathlib import Path

import pytest

from piezo_hil.edges import commands
from piezo_hil.loop import NullSink

from tests.test_loop import make_loop, running, send

PKG = Path(__file__).resolve().parent.parent / "piezo_hil"


def _loop_sources() -> list[Path]:
    """The loop's source files: the package's modules (a single ``loop.py`` on main)."""
    folder = PKG / "loop"
    return sorted(folder.glob("*.py")) if folder.is_dir() else [PKG / "loop.py"]


def test_every_command_type_has_exactly_one_entry_in_the_handler_table():
    """Dispatch was written twice (isinstance chains in _prepare and _apply): a new command
    needed edits in three places. Now one table names each type's prepare and apply."""
    from piezo_hil.loop import handlers

    union = typing.get_args(typing.get_args(commands.Command)[0])
    assert set(handlers.HANDLERS) == set(union), "every command type, and nothing else, has a handler"
    for cls, handler in handlers.HANDLERS.items():
        assert callable(handler.apply), cls
        assert handler.prepare is None or callable(handler.prepare), cls


def test_no_loop_module_dispatches_on_the_command_type_or_guards_a_sink_method():
    for path in _loop_sources():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr":
                target = ast.unparse(node.args[0])
                assert "sink" not in target, f"{path.name}:{node.lineno}: getattr on the sink ({ast.unparse(node)})"
        names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        dispatch = names & {"Step", "Sine", "Trajectory", "ShaperCommand", "HysteresisCompensation", "ReloadModel"}
        if path.name != "handlers.py":
            assert not dispatch, f"{path.name} names command types {sorted(dispatch)}: the table is in handlers.py"


def test_every_loop_module_is_under_600_lines():
    for path in _loop_sources():
        n = len(path.read_text().splitlines())
        assert n < 600, f"{path.name} has {n} lines"


class _FailingStatusSink(NullSink):
    def on_status(self, status) -> None:
        raise OSError("status socket gone")


def test_a_failing_sink_is_logged_on_the_loop_logger_not_printed(caplog, capsys):
    loop, _ = make_loop(sink=_FailingStatusSink())
    with caplog.at_level(logging.ERROR, logger="piezo_hil.loop"):
        with running(loop):
            assert send(loop, {"type": "status"})["ok"]
            loop.external_fault("test: publish a status now", kind="test")
            send(loop, {"type": "status"})
    records = [r for r in caplog.records if r.name == "piezo_hil.loop"]
    assert any("sink.on_status failed" in r.getMessage() and "status socket gone" in r.getMessage()
               for r in records), [r.getMessage() for r in records]
    assert "piezo-hil: sink.on_status failed" not in capsys.readouterr().err


@pytest.mark.parametrize("attr", ["_shaper_stage", "_tracker", "_refgen", "_limiter", "_scratch"])
def test_the_chain_stages_stay_inspectable_on_the_loop(attr):
    """tests and tools/bench_shaper_switch.py read the stages through the loop."""
    loop, _ = make_loop()
    assert getattr(loop, attr) is getattr(loop._comp, attr[1:])
