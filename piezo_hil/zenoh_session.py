"""One place that builds Zenoh sessions, so daemon, clients and plant agree.

Sessions are peers with multicast scouting off: on loopback they find each
other only through explicit ``listen`` / ``connect`` endpoints, so several
daemons and test runs share a machine without crosstalk. A zenohd router is
used by giving its endpoint as ``connect``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

__all__ = ["session_config", "open_session", "key"]


def key(rig: str, leaf: str) -> str:
    """Zenoh key ``piezo/<rig>/<leaf>`` (leaf: cmd, telemetry, status, alive, ...)."""
    return f"piezo/{rig}/{leaf}"


def session_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    mode: str = "peer",
    extra: dict[str, Any] | None = None,
):
    """Build a ``zenoh.Config``.

    Parameters
    ----------
    listen, connect : sequence of str, optional
        Zenoh endpoints such as ``"tcp/127.0.0.1:7447"``.
    mode : {"peer", "client"}
        Session mode; ``"client"`` requires ``connect``.
    extra : dict, optional
        Further ``path -> value`` settings inserted as JSON5 (e.g. the
        ``transport/auth/usrpwd`` block when security is enabled).
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for path, value in (extra or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def open_session(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    mode: str = "peer",
    extra: dict[str, Any] | None = None,
):
    """Open a Zenoh session configured by :func:`session_config`."""
    import zenoh

    return zenoh.open(session_config(listen, connect, mode, extra))
