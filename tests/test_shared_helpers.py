"""Issue 10: each shared helper exists once, read from the source (nothing run but the re-exports).

One pydantic error formatter, one NaN-to-null JSON cleaner, one ``json_dumps``, the flag bits
once, one meaning per ``encode_block`` and ``Rig``, and the block protocol in ``piezo_hil`` so
that the service never imports a driver.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted([*(ROOT / "piezo_hil").rglob("*.py"), *(ROOT / "drivers").rglob("*.py")])


def _where(predicate) -> list[str]:
    """``path:function`` of every function definition whose node satisfies ``predicate``."""
    found = []
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and predicate(node):
                found.append(f"{path.relative_to(ROOT)}:{node.name}")
    return found


def _calls_attribute(node: ast.AST, name: str) -> bool:
    return any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == name
               for n in ast.walk(node))


def _is_function(node: ast.AST) -> bool:
    return isinstance(node, ast.FunctionDef)


def test_one_pydantic_error_formatter():
    """Only ``errors.validation_message`` walks ``ValidationError.errors()``."""
    found = _where(lambda n: _is_function(n) and _calls_attribute(n, "errors")
                   and not any(_is_function(c) and _calls_attribute(c, "errors") for c in ast.iter_child_nodes(n)))
    assert found == ["piezo_hil/errors.py:validation_message"]


def _replaces_nonfinite_by_none(node: ast.AST) -> bool:
    """``x if math.isfinite(x) else None`` somewhere in ``node``."""
    return any(isinstance(n, ast.IfExp) and isinstance(n.orelse, ast.Constant) and n.orelse.value is None
               and isinstance(n.test, ast.Call) and isinstance(n.test.func, ast.Attribute)
               and n.test.func.attr == "isfinite" for n in ast.walk(node))


def test_one_nan_to_null_json_cleaner_and_one_json_dumps():
    assert _where(lambda n: _is_function(n) and _replaces_nonfinite_by_none(n)) == ["piezo_hil/formatting.py:json_ready"]
    assert _where(lambda n: _is_function(n) and n.name == "json_dumps") == ["piezo_hil/formatting.py:json_dumps"]
    from piezo_hil import formatting
    from piezo_hil.edges import recording

    assert recording.json_dumps is formatting.json_dumps  # the old path keeps working


def test_the_flag_bits_are_defined_once():
    """Every ``NAME = 1 << n`` of a flag bit stands in piezo_hil/flags.py; the others are aliases."""
    found = []
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Assign) and isinstance(node.value, ast.BinOp)
                    and isinstance(node.value.op, ast.LShift) and any("FLAG" in ast.unparse(t) for t in node.targets)):
                found.append(f"{path.relative_to(ROOT)}:{ast.unparse(node.targets[0])}")
    assert found and {f.split(":")[0] for f in found} == {"piezo_hil/flags.py"}, found
    from piezo_hil import flags
    from piezo_hil.stages import reference
    from piezo_hil.edges import telemetry
    from piezo_hil.stages import limiter

    assert telemetry.FLAG_NAMES is flags.FLAG_NAMES
    assert (limiter.CLAMPED_FLAG, limiter.SLEW_FLAG) == (flags.FLAG_VOLTAGE_CLAMPED, flags.FLAG_SLEW_LIMITED)
    assert reference.ReferenceGenerator(1000.0, (0.0, 1.0))._flag == flags.FLAG_REFERENCE_LIMITED


@pytest.mark.parametrize("name", ["encode_block", "Rig"])
def test_a_name_means_one_thing(name):
    assert len(_where(lambda n: n.name == name)) == 1, _where(lambda n: n.name == name)


def test_the_service_does_not_import_drivers_and_both_sides_share_the_block_protocol():
    tree = ast.parse((ROOT / "piezo_hil" / "service" / "plant.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m == "drivers" or m.startswith("drivers.") for m in imported), imported
    import drivers.remote as remote
    from piezo_hil.service import blockproto

    for name in ("HEADER", "MAGIC", "VERSION", "FLAG_ERROR", "FLAG_NOT_OPEN", "FLAG_GAP_FILLED", "FLAG_REPLAYED",
                 "DEFAULT_PLANT_ENDPOINT", "plant_key", "decode_header", "encode_plant_block", "BlockHeader"):
        assert getattr(remote, name) is getattr(blockproto, name), name
