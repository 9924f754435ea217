"""One place that builds Zenoh sessions, so daemon, clients and plant agree.

Multicast scouting is off and a session listens only on the ``listen`` endpoints it
is given (none by default: Zenoh's own default, a peer listening on ``tcp/[::]:0``,
is never used), so sessions find each other only through explicit ``listen`` /
``connect`` endpoints and several daemons and test runs share a machine without
crosstalk. Daemons and the plant are peers; clients are Zenoh clients (they neither
listen nor route, so a client connected to two daemons never links them). A zenohd
router is used by giving its endpoint as ``connect`` (``piezo-hil router``, :mod:`piezo_hil.service.router`).

Gossip scouting is off too: a session connected to a router never learns other sessions'
locators from it, so it never links to them behind the router's back (its access control).
A session given ``connect`` endpoints retries them every :data:`RECONNECT_MAX_MS` at most
(Zenoh's default backs off to 4 s), so a daemon or a client whose router restarts is
back within about a second of the router listening again, by itself.
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence
from typing import Any

from piezo_hil.edges.rig import RIG_PATTERN, rig_problem
from piezo_hil.errors import ConfigError

__all__ = ["RECONNECT_MAX_MS", "session_config", "check_endpoint", "open_session", "key", "zenoh_message", "tcp_listeners", "RIG_PATTERN", "rig_problem"]

RECONNECT_MAX_MS = 1000
"""Longest wait (ms) between two attempts to reach a ``connect`` endpoint that went away."""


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
        Zenoh endpoints such as ``"tcp/127.0.0.1:7447"``; without ``listen`` the session
        opens no listening socket.
    mode : {"peer", "client", "router"}
        Session mode; ``"client"`` requires ``connect``.
    extra : dict, optional
        Further ``path -> value`` settings inserted as JSON5 (e.g. the
        ``transport/auth/usrpwd`` block when security is enabled).

    Raises
    ------
    ConfigError
        An endpoint or setting Zenoh refuses (the message names it).
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    for what, endpoints in (("listen", listen), ("connect", connect)):
        for ep in endpoints or ():  # one at a time, so the message names the bad one
            check_endpoint(what, ep)
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))  # none: no default listener
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": RECONNECT_MAX_MS,
                                                       "period_increase_factor": 2}))
    for path, value in (extra or {}).items():
        try:
            conf.insert_json5(path, json.dumps(value))
        except Exception as exc:
            raise ConfigError(f"zenoh option {path!r}: {zenoh_message(exc)}") from None
    return conf


def check_endpoint(what: str, endpoint: str) -> None:
    """Refuse an endpoint Zenoh cannot parse or whose port is beyond 65535 (``what``: listen or connect).

    Raises
    ------
    ConfigError
        Naming the endpoint and why, with an example.
    """
    import zenoh

    try:
        zenoh.Config().insert_json5(f"{what}/endpoints", json.dumps([endpoint]))
    except Exception as exc:
        raise ConfigError(f"{what} endpoint {endpoint!r}: {zenoh_message(exc)} (e.g. tcp/127.0.0.1:7447)") from None
    port = re.fullmatch(r"(?:tcp|udp|tls|quic|ws)/.*:(\d+)(?:[?#].*)?", endpoint)
    if port and int(port.group(1)) > 65535:
        raise ConfigError(f"{what} endpoint {endpoint!r}: port {port.group(1)} is beyond 65535")


def zenoh_message(exc: BaseException) -> str:
    """The readable part of a Zenoh error: no Rust source locations, no JSON5 wrapper."""
    text = str(exc)
    m = re.search(r'msg: "(.*?)"(?:, location|\s*\})', text)
    if m:
        text = m.group(1)
    text = re.sub(r" at \S+\.rs:\d+\.?", "", text)
    return text.strip().rstrip(".") or type(exc).__name__


def tcp_listeners(endpoints: Sequence[str], timeout_s: float = 0.5) -> list[str]:
    """The ``tcp/HOST:PORT`` endpoints among ``endpoints`` where something accepts a TCP connection.

    Tells "nothing listens there" from "something listens but refused the Zenoh session"
    (e.g. a daemon with authentication that refused the credentials).
    """
    out = []
    for ep in endpoints:
        m = re.fullmatch(r"tcp/\[?([^\]]+?)\]?:(\d+)(?:[?#].*)?", ep)
        if not m:
            continue
        try:
            with socket.create_connection((m.group(1), int(m.group(2))), timeout=timeout_s):
                out.append(ep)
        except (OSError, ValueError, OverflowError):
            pass
    return out


def open_session(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    mode: str = "peer",
    extra: dict[str, Any] | None = None,
):
    """Open a Zenoh session configured by :func:`session_config`."""
    import zenoh

    return zenoh.open(session_config(listen, connect, mode, extra))
