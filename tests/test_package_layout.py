"""The package's shape (issue 10), read from the source: imports parsed, nothing run."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "piezo_hil"


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (anywhere in the file, relative ones resolved)."""
    package = list(path.relative_to(PKG.parent).parts[:-1])  # a module's and an __init__'s package alike
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join([*base, *([node.module] if node.module else [])])
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _modules(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.py"))


def test_analysis_has_no_argparse_and_never_imports_the_cli_or_the_report_from_the_pass():
    for path in _modules(PKG / "analysis"):
        imported = _imports(path)
        assert "argparse" not in imported, f"{path.name} imports argparse (the CLI layer's job)"
        assert not any(m.startswith("piezo_hil.cli") for m in imported), f"{path.name} imports the CLI"
        if path.name != "report.py":
            assert not any(m.startswith("piezo_hil.analysis.report") for m in imported), \
                f"{path.name} imports report.py (report -> result only: no cycle)"


def test_no_module_of_piezo_hil_imports_a_private_module_of_drivers():
    for path in _modules(PKG):
        bad = sorted(m for m in _imports(path) if m.startswith("drivers._"))
        assert not bad, f"{path.relative_to(PKG.parent)} imports {bad}"


@pytest.mark.parametrize("folder", ["analysis", "bench", "service", "apps", "cli"])
def test_split_packages_have_no_module_over_600_lines(folder):
    for path in _modules(PKG / folder):
        n = len(path.read_text().splitlines())
        assert n <= 600, f"{path.relative_to(PKG.parent)} has {n} lines (> 600)"


def test_bench_sources_are_files_and_packaged():
    from piezo_hil.bench import C_SOURCE
    from piezo_hil.bench.realtime import CHILDREN

    assert C_SOURCE.read_text().count("void chain(") == 1
    assert {p.name for p in CHILDREN.glob("child_*.py")} == {"child_analyze.py", "child_ping.py", "child_token.py"}
    assert (CHILDREN / "__init__.py").exists(), "children/ must be a package so that installs include it"
    pyproject = (PKG.parent / "pyproject.toml").read_text()
    assert '"piezo_hil.bench" = ["chain.c"]' in pyproject
    for path in _modules(PKG / "bench"):
        text = path.read_text()
        assert 'r"""\nimport' not in text and "void chain(" not in text, f"{path.name} embeds a program as a string"


ROOT = PKG.parent
MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 400
#: modules still being split elsewhere (issue 10: argparse moves to piezo_hil/cli/); each must
#: still be over the bound, so the entry is deleted the moment its split lands


def _tree_modules() -> list[Path]:
    return sorted([*PKG.rglob("*.py"), *(ROOT / "drivers").rglob("*.py")])


def test_no_module_of_piezo_hil_or_drivers_is_over_600_lines():
    long = {}
    for path in _tree_modules():
        n = len(path.read_text().splitlines())
        if n > MAX_MODULE_LINES:
            long[path.relative_to(ROOT).as_posix()] = n
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_no_class_of_piezo_hil_or_drivers_is_over_400_lines():
    long = []
    for path in _tree_modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno > MAX_CLASS_LINES:
                long.append(f"{path.relative_to(ROOT).as_posix()}:{node.lineno} {node.name} "
                            f"({node.end_lineno - node.lineno} lines)")
    assert not long, f"classes over {MAX_CLASS_LINES} lines: {long}"
