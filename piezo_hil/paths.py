"""Where shipped data files live (configs/ next to the package, in a checkout or an install)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["CONFIG_DIR", "config_path"]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def config_path(name: str) -> Path:
    """Path of a shipped config file, e.g. ``config_path("sim_cantilever.toml")``."""
    return CONFIG_DIR / name
