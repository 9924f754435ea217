"""One rig seen by the console: a Zenoh client session, its telemetry ring, the latest status, the steps.

:class:`RigLink` joins Zenoh like ``piezo-hil send`` (a Zenoh client: no listening port, no
routing) with the console's or a logged-in user's credentials, subscribes to the rig's
``telemetry`` and ``status``, and sends commands. Everything arriving on Zenoh threads is
stored under locks and read by the web server's loop; the daemon's loop never waits for
the console (telemetry is dropped, not queued, when the console is slow).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

from piezo_hil.apps.web.ring import SampleRing
from piezo_hil.errors import CommandError
from piezo_hil.service.client import Client, DaemonUnreachable

__all__ = ["RigLink", "HISTORY_S", "discover_rigs"]

log = logging.getLogger("piezo_hil.service")

HISTORY_S = 64.0
"""Seconds of telemetry the console keeps (the longest window, 60 s, plus a margin)."""


class RigLink:
    """The console's session with one rig.

    Parameters
    ----------
    rig : str
        Rig name (key prefix ``piezo/<rig>``).
    connect : sequence of str
        Zenoh endpoints to connect to.
    user, password : str, optional
        Zenoh credentials (a daemon with ``[security]`` on). The password is handed to
        Zenoh and not kept.
    sample_rate_hz : float
        Expected loop rate, sizing the ring before the first block says the real one.

    Raises
    ------
    DaemonUnreachable
        No daemon reachable, or the session refused (wrong credentials).
    """

    def __init__(self, rig: str, connect: Sequence[str], user: str | None = None, password: str | None = None,
                 sample_rate_hz: float = 20_000.0) -> None:
        self.rig = rig
        self.user = user
        self.client = Client(rig, list(connect), user=user, password=password)
        self.ring = SampleRing(int(HISTORY_S * sample_rate_hz))
        self._lock = threading.Lock()
        self.status: dict[str, Any] | None = None
        self.status_version = 0
        self.status_time = 0.0
        self.steps: list[tuple[int, float]] = []  # (sample, target_um) of each step seen, oldest first
        self._subs = [self.client.subscribe_telemetry(self.ring.push, raw=True),
                      self.client.subscribe_status(self._on_status)]
        self.closed = False

    def _on_status(self, status: dict[str, Any]) -> None:
        ref = status.get("reference") or {}
        with self._lock:
            before = (self.status or {}).get("reference") or {}
            self.status = status
            self.status_version += 1
            self.status_time = time.monotonic()
            # a step by any client: a new hold, armed, to another value than the reference had
            if (ref.get("kind") == "hold" and isinstance(ref.get("start_sample"), int) and status.get("state") == "armed"
                    and ref.get("start_sample") != before.get("start_sample")
                    and ref.get("value_um") != before.get("value_um")):
                self._note_step(int(ref["start_sample"]), float(ref.get("value_um", 0.0)))

    def _note_step(self, sample: int, target_um: float) -> None:
        if not any(s == sample for s, _ in self.steps[-8:]):
            self.steps.append((sample, target_um))
            del self.steps[:-64]

    def latest_status(self) -> tuple[int, dict[str, Any] | None]:
        """``(version, status)``: the latest status publication and a counter of publications."""
        with self._lock:
            return self.status_version, self.status

    def steps_since(self, index: int) -> tuple[int, list[tuple[int, float]]]:
        """Steps noted after the first ``index`` ones; and the new count."""
        with self._lock:
            return len(self.steps), list(self.steps[index:]) if index < len(self.steps) else []

    def command(self, cmd: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        """Send ``cmd`` (blocking: call it off the event loop); the daemon's reply, or a refusal of our own.

        A command that gets no reply (no daemon, or a user Zenoh does not let command) is
        answered ``{"ok": false, "error": ...}`` saying why.
        """
        if self.closed:
            return {"ok": False, "error": "the console's session with the rig is closed"}
        try:
            reply = self.client.command(cmd, timeout)
        except DaemonUnreachable as exc:
            return {"ok": False, "error": str(exc)}
        except CommandError as exc:
            return {"ok": False, "error": str(exc)}
        ref = reply.get("reference") if reply.get("ok") else None
        if cmd.get("type") == "step" and isinstance(ref, dict) and isinstance(reply.get("sample"), int):
            with self._lock:
                self._note_step(int(reply["sample"]), float(ref.get("value_um", cmd.get("target_um", 0.0))))
        return reply

    def close(self) -> None:
        """Undeclare the subscriptions and close the session."""
        if self.closed:
            return
        self.closed = True
        for sub in self._subs:
            try:
                sub.close()
            except Exception:  # the session may already be gone
                pass
        self.client.close()


def discover_rigs(client: Client, timeout: float = 1.0) -> list[str]:
    """Rig names whose liveliness token ``piezo/<rig>/alive`` is visible through ``client``'s session."""
    rigs = set()
    for reply in client._session.liveliness().get("piezo/*/alive", timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3 and parts[0] == "piezo" and parts[2] == "alive":
                rigs.add(parts[1])
    return sorted(rigs)
