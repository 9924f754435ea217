"""The layer rule of docs/architecture.md: a module imports only its own layer and lower ones.

Parsed from the source (every ``import`` and ``from ... import``, function bodies included), so
a lazy import counts too.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: lowest first; a module of layer i may import layers 0..i
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("piezo_hil", "piezo_hil.errors", "piezo_hil.paths", "piezo_hil.flags", "piezo_hil.formatting",
              "piezo_hil.logs", "piezo_hil._moved")),
    ("numerics", ("piezo_hil.numerics",)),
    ("stages", ("piezo_hil.stages",)),
    ("edges", ("piezo_hil.edges",)),
    ("analysis", ("piezo_hil.analysis",)),
    ("loop", ("piezo_hil.loop",)),
    ("service", ("piezo_hil.service",)),
    ("apps", ("piezo_hil.apps", "piezo_hil.bluesky")),
    ("testing", ("piezo_hil.testing",)),
    ("bench", ("piezo_hil.bench",)),
    ("cli", ("piezo_hil.cli",)),
]
#: what drivers/ may use of piezo_hil: the base modules, the driver seam, and the plant's protocol
#: (its block format, strict JSON and a Zenoh session) for the remote driver
DRIVER_SEAM = ("piezo_hil.errors", "piezo_hil.flags", "piezo_hil.paths", "piezo_hil.edges.driver",
               "piezo_hil.edges.strictjson", "piezo_hil.service.blockproto", "piezo_hil.service.zenoh_session")
#: layers numpy and scipy only: no zenoh, mcap, numba or drivers
PURE = {"numerics": ("zenoh", "mcap", "mcap_ros2", "numba", "drivers", "pydantic")}


def layer_of(module: str) -> int | None:
    best, where = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, where = len(p), i
    return where


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (``from a import b`` gives a and a.b)."""
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = package.split(".")
                pkg = pkg[:len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def resolve(name: str) -> str | None:
    """The module ``name`` is, or the module it is an attribute of; None outside this tree."""
    top = name.split(".")[0]
    if top not in ("piezo_hil", "drivers"):
        return None
    while name:
        if (ROOT / (name.replace(".", "/") + ".py")).exists() or (ROOT / name.replace(".", "/") / "__init__.py").exists():
            return name
        name = name.rpartition(".")[0]
    return None


def modules(folder: str) -> list[Path]:
    return sorted(p for p in (ROOT / folder).rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_of_piezo_hil_has_a_layer():
    assert [module_name(p) for p in modules("piezo_hil") if layer_of(module_name(p)) is None] == []


@pytest.mark.parametrize("path", modules("piezo_hil"), ids=lambda p: module_name(p))
def test_lower_layers_never_import_higher_ones(path):
    here = module_name(path)
    mine = layer_of(here)
    wrong = []
    for name in sorted(imports(path)):
        target = resolve(name)
        if target is None:
            continue
        if target.split(".")[0] == "drivers":
            wrong.append(f"{name} (drivers: only through the driver seam's entry points)")
            continue
        theirs = layer_of(target)
        if theirs is not None and theirs > mine:
            wrong.append(f"{name} ({LAYERS[theirs][0]} is above {LAYERS[mine][0]})")
    assert not wrong, f"{here} imports {wrong}"


@pytest.mark.parametrize("path", modules("drivers"), ids=lambda p: module_name(p))
def test_drivers_use_only_the_driver_seam(path):
    wrong = [n for n in sorted(imports(path)) if (t := resolve(n)) is not None and t.startswith("piezo_hil")
             and t not in ("piezo_hil", "piezo_hil.edges", "piezo_hil.service") and not any(t == s or t.startswith(s + ".") for s in DRIVER_SEAM)]
    assert not wrong, f"{module_name(path)} imports {wrong}"


@pytest.mark.parametrize("layer", sorted(PURE))
def test_numerics_import_numpy_and_scipy_only(layer):
    prefixes = dict(LAYERS)[layer]
    for path in modules("piezo_hil"):
        if layer_of(module_name(path)) == [n for n, _ in LAYERS].index(layer):
            bad = [n for n in imports(path) if n.split(".")[0] in PURE[layer]]
            assert not bad, f"{module_name(path)} ({prefixes}) imports {bad}"


def test_the_old_module_paths_are_the_moved_modules():
    """Public paths named before the regrouping (docs/architecture.md) keep working: the same module."""
    from piezo_hil._moved import MOVED

    for old, new in MOVED.items():
        assert importlib.import_module(old) is importlib.import_module(new), old
        assert importlib.import_module(new).__spec__.name == new
    from piezo_hil.config import load_config
    from piezo_hil.edges.config import load_config as new_load

    assert load_config is new_load


@pytest.mark.parametrize("path", [p for p in modules("piezo_hil") if not module_name(p).startswith("piezo_hil.cli")],
                         ids=lambda p: module_name(p))
def test_only_the_cli_uses_argparse(path):
    """Every ``configure_<cmd>`` / ``run_<cmd>`` and its option helpers live in piezo_hil/cli."""
    assert "argparse" not in {n.split(".")[0] for n in imports(path)}, f"{module_name(path)} imports argparse"
    tree = ast.parse(path.read_text())
    cli = [n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)
           and (n.name.startswith(("configure_", "run_")) and n.name.split("_", 1)[1] in COMMAND_NAMES
                or any(a.arg == "parser" for a in n.args.args))]
    assert not cli, f"{module_name(path)} defines command-line functions {cli}"


COMMAND_NAMES = ("demo", "serve", "send", "status", "runs", "plant", "analyze", "calibrate", "bench")
