"""Discovery: which daemons are reachable (their liveliness tokens ``piezo/<rig>/alive``) and their state.

A daemon holds ``piezo/<rig>/alive`` while its loop runs and publishes ``piezo/<rig>/status``
a few times a second (:mod:`piezo_hil.service.daemon`). :func:`discover` asks for every token
through whatever the session is connected to (a router reaches every rig behind it), then
waits for one status publication of each rig found. It uses only what an observer may do
(a liveliness query and a subscription), so read-only users list the rigs too.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from piezo_hil.edges import strictjson

__all__ = ["discover", "ALIVE_KEYS", "STATUS_KEYS"]

ALIVE_KEYS = "piezo/*/alive"
"""Every rig's liveliness token."""
STATUS_KEYS = "piezo/*/status"
"""Every rig's status publications."""


def _rig_of(key_expr: Any) -> str:
    return str(key_expr).split("/")[1]


def discover(session, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """Every daemon reachable from ``session``, by rig name.

    Parameters
    ----------
    session : zenoh.Session
        Connected to a router (or to daemons directly).
    timeout_s : float
        Longest wait (s) for the tokens, then for a status of each rig found.

    Returns
    -------
    list of dict
        ``{"rig": name, "status": last status publication or None}``, sorted by rig; a rig
        whose status did not arrive within ``timeout_s`` (a status rate below 1 / ``timeout_s``,
        or a user who may not read it) has ``status`` None.
    """
    statuses: dict[str, dict[str, Any]] = {}
    lock = threading.Lock()
    arrived = threading.Condition(lock)

    def on_status(sample) -> None:
        try:
            status = strictjson.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(status, dict):
            with arrived:
                statuses[_rig_of(sample.key_expr)] = status
                arrived.notify_all()

    deadline = time.monotonic() + timeout_s
    sub = session.declare_subscriber(STATUS_KEYS, on_status)
    try:
        replies = session.liveliness().get(ALIVE_KEYS, timeout=timeout_s)
        rigs = sorted({_rig_of(r.ok.key_expr) for r in replies if r.ok is not None})
        with arrived:
            while not all(r in statuses for r in rigs):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                arrived.wait(left)
            found = {r: statuses.get(r) for r in rigs}
    finally:
        sub.undeclare()
    return [{"rig": r, "status": s} for r, s in found.items()]
