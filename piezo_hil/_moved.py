"""The module paths before the package was grouped by layer, kept importable.

``import piezo_hil.hysteresis`` (or ``from piezo_hil.config import load_config``) gives the
very module that now lives at ``piezo_hil.numerics.hysteresis`` (``piezo_hil.edges.config``):
the same object, so attributes, ``isinstance`` checks and monkeypatching agree. Nothing here
is imported until an old path is asked for. New code imports the new paths.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType

__all__ = ["MOVED", "install"]

#: old module path -> where it lives now
MOVED: dict[str, str] = {
    "piezo_hil.hysteresis": "piezo_hil.numerics.hysteresis",
    "piezo_hil.dynamics": "piezo_hil.numerics.dynamics",
    "piezo_hil.shaping": "piezo_hil.numerics.shaping",
    "piezo_hil.chain": "piezo_hil.stages.chain",
    "piezo_hil.reference": "piezo_hil.stages.reference",
    "piezo_hil.config": "piezo_hil.edges.config",
    "piezo_hil.commands": "piezo_hil.edges.commands",
    "piezo_hil.telemetry": "piezo_hil.edges.telemetry",
    "piezo_hil.recording": "piezo_hil.edges.recording",
    "piezo_hil.runfile": "piezo_hil.edges.runfile",
    "piezo_hil.modelfile": "piezo_hil.edges.modelfile",
    "piezo_hil.driver": "piezo_hil.edges.driver",
    "piezo_hil.strictjson": "piezo_hil.edges.strictjson",
    "piezo_hil.batch": "piezo_hil.loop.batch",
    "piezo_hil.daemon": "piezo_hil.service.daemon",
    "piezo_hil.plant": "piezo_hil.service.plant",
    "piezo_hil.blockproto": "piezo_hil.service.blockproto",
    "piezo_hil.security": "piezo_hil.service.security",
    "piezo_hil.zenoh_session": "piezo_hil.service.zenoh_session",
    "piezo_hil.client": "piezo_hil.service.client",
    "piezo_hil.realtime": "piezo_hil.service.realtime",
    "piezo_hil.demo": "piezo_hil.apps.demo",
    "piezo_hil.demo_plots": "piezo_hil.apps.demo_plots",
    "piezo_hil.calibrate": "piezo_hil.apps.calibrate",
    "piezo_hil.identify": "piezo_hil.apps.identify",
    "piezo_hil.cli_analyze": "piezo_hil.cli.analyze",
    "piezo_hil.cli_bench": "piezo_hil.cli.bench",
}


class _Alias(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target
        self._spec: importlib.machinery.ModuleSpec | None = None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        module = importlib.import_module(self.target)
        self._spec = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        module.__spec__ = self._spec  # the import system set the old name's spec: put the real one back


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path, target=None):
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _Alias(new))


def install() -> None:
    """Put the finder of old paths on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())

