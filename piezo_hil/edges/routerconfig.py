"""The lab router's configuration (``piezo-hil router --config FILE.toml``), checked before it starts.

A router TOML has two sections, both optional:

- ``[zenoh]``: ``listen`` (default ``["tcp/0.0.0.0:7447"]``, Zenoh's port, on every
  interface: the lab's one address), ``connect`` (other routers) and ``options`` (further
  Zenoh ``path -> value`` settings, as in a daemon config);
- ``[security]``: the daemon config's keys (``enabled``, ``dictionary_file``, ``operators``,
  ``observers_read``) plus ``daemons``: the users a rig daemon logs in as. Each daemon user
  serves the rig of its own name only (user ``rig1`` may publish ``piezo/rig1/...`` and
  answer its commands, nothing else), so a rig's account cannot impersonate another rig.

A zenohd-style JSON5 file (``.json5`` / ``.json``) is the other form ``--config`` takes; Zenoh
itself parses and validates it (:func:`piezo_hil.service.router.load_router`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from piezo_hil.edges.config import format_validation_error
from piezo_hil.edges.rig import rig_problem
from piezo_hil.errors import ConfigError
from piezo_hil.paths import read_toml

__all__ = ["RouterConfig", "RouterZenohConfig", "RouterSecurityConfig", "DEFAULT_ROUTER_LISTEN",
           "load_router_config", "router_config_from_dict"]

DEFAULT_ROUTER_LISTEN = "tcp/0.0.0.0:7447"
"""Where the router listens without ``--listen`` or ``[zenoh] listen``: Zenoh's port, every interface."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, validate_default=True, strict=True)


class RouterZenohConfig(_Section):
    """The router's endpoints and further Zenoh settings (multicast scouting and gossip are always off)."""

    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ROUTER_LISTEN])
    connect: list[str] = Field(default_factory=list)
    options: dict[str, Any] = Field(default_factory=dict)


class RouterSecurityConfig(_Section):
    """Who may do what through the router (off by default); see :func:`piezo_hil.service.security.lab_access_control`.

    Attributes
    ----------
    enabled : bool
        Authenticate every session (Zenoh user/password) and apply access control.
    dictionary_file : Path
        The accepted ``user:password`` lines (relative to the config file's folder; ``chmod 600``).
    operators : list of str
        Users who may command every rig (and observe).
    observers_read : bool
        Every authenticated user may read telemetry, status, the tokens and the runs list
        (True), or only the operators.
    archivers : list of str
        Users besides the operators who may confirm a run archived (the archive's login:
        ``piezo-hil archive``), which lets a rig's retention delete it.
    daemons : list of str
        The users rig daemons log in as (``[security] user`` in a daemon config); each may
        serve only the rig of its own name, so each is also a rig name.
    """

    enabled: bool = False
    dictionary_file: Path | None = Field(None, strict=False)
    operators: list[str] = Field(default_factory=list)
    observers_read: bool = True
    archivers: list[str] = Field(default_factory=list)
    daemons: list[str] = Field(default_factory=list)

    @field_validator("operators", "archivers")
    @classmethod
    def _users(cls, v: list[str]) -> list[str]:
        bad = [u for u in v if not u or ":" in u]
        if bad:
            raise ValueError(f"{bad} are not user names (non-empty, no ':')")
        return v

    @field_validator("daemons")
    @classmethod
    def _rigs(cls, v: list[str]) -> list[str]:
        for user in v:
            problem = rig_problem(user)
            if problem is not None:
                raise ValueError(f"{problem}; a daemon user serves the rig of its own name")
        return v

    @model_validator(mode="after")
    def _complete(self) -> RouterSecurityConfig:
        both = sorted(set(self.daemons) & set(self.operators + self.archivers))
        if both:
            raise ValueError(f"daemons and operators or archivers share {both}: a rig's account must not command "
                             "rigs or confirm runs")
        if self.enabled and (self.dictionary_file is None or not self.operators or not self.daemons):
            raise ValueError("enabled = true needs dictionary_file (the accepted user:password lines), at least "
                             "one of them in operators and one in daemons (the users rig daemons log in as)")
        return self


class RouterConfig(_Section):
    """Everything ``piezo-hil router`` needs from a TOML file."""

    zenoh: RouterZenohConfig = RouterZenohConfig()
    security: RouterSecurityConfig = RouterSecurityConfig()


def router_config_from_dict(data: dict[str, Any], *, base_dir: Path | None = None,
                            listen: list[str] | None = None, source: str = "router config") -> RouterConfig:
    """Validate a router config dict; ``listen`` (``--listen``) replaces ``[zenoh] listen``.

    Raises
    ------
    ConfigError
        Naming every failing field, its value and the bound.
    """
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    if listen:
        merged["zenoh"] = {**(merged.get("zenoh") or {}), "listen": list(listen)}
    sec = merged.get("security")
    if isinstance(sec, dict) and base_dir is not None:
        value = sec.get("dictionary_file")
        if isinstance(value, str) and value and not Path(value).is_absolute():
            sec["dictionary_file"] = str((base_dir / value).resolve())
    try:
        return RouterConfig.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def load_router_config(path: str | Path, listen: list[str] | None = None) -> RouterConfig:
    """Read a router TOML file and validate it (see :func:`router_config_from_dict`).

    Raises
    ------
    ConfigError
        The file cannot be read, is not TOML, or fails validation.
    """
    path = Path(path)
    data = read_toml(path, f"router config {path}")
    return router_config_from_dict(data, base_dir=path.resolve().parent, listen=listen,
                                   source=f"router config {path}")
