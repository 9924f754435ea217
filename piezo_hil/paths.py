"""Where shipped data files live (configs/ next to the package, in a checkout or an install)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from piezo_hil.errors import ConfigError

__all__ = ["CONFIG_DIR", "config_path", "read_toml"]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def config_path(name: str) -> Path:
    """Path of a shipped config file, e.g. ``config_path("sim_cantilever.toml")``."""
    return CONFIG_DIR / name


def read_toml(path: Path, label: str, what: str = "") -> dict[str, Any]:
    """The TOML file at ``path`` as a dict.

    Raises
    ------
    ConfigError
        ``"{label}: cannot read{what} (reason)"`` or ``"{label}: not valid TOML (reason)"``.
    """
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"{label}: cannot read{what} ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{label}: not valid TOML ({exc})") from None
