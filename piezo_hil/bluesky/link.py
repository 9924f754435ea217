"""The devices' one link to a daemon: a :class:`~piezo_hil.service.client.Client` seen from asyncio.

Commands run on the event loop's default executor (``Client.command`` blocks on a Zenoh
query). Telemetry and status arrive on Zenoh's threads and are handed to the event loop with
``loop.call_soon_threadsafe``, so every listener, signal and settle watcher runs on the loop
only. A telemetry block (1000 a second at 20 kHz) wakes the loop only while a listener (a move's
settle watcher) waits for it; otherwise it waits in a bounded inbox, taken in by :meth:`RigLink.latest`
when a signal is read.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from piezo_hil.errors import CommandError
from piezo_hil.service.client import DEFAULT_ENDPOINT, Client

__all__ = ["RigLink"]

log = logging.getLogger("piezo_hil.bluesky")

_RECENT_BLOCKS = 256
"""Telemetry blocks kept (256 ms at 20 kHz, 20-sample blocks): a step's first samples may
arrive before its reply."""


class RigLink:
    """A daemon's commands, telemetry and status, on the asyncio event loop that opened it.

    Parameters
    ----------
    rig : str
        The daemon's rig name (keys ``piezo/<rig>/...``).
    connect : str or sequence of str
        Zenoh endpoints of the daemon (or of a router).
    user, password_file : optional
        Credentials for a daemon with ``[security]`` (as ``piezo-hil send --user --password-file``;
        default ``$PIEZO_HIL_USER`` and ``$PIEZO_HIL_PASSWORD_FILE``).
    command_timeout_s : float
        Seconds to wait for a command's reply.
    """

    def __init__(self, rig: str, connect: str | Sequence[str] = DEFAULT_ENDPOINT, *, user: str | None = None,
                 password_file: str | os.PathLike | None = None, command_timeout_s: float = 5.0) -> None:
        self.rig = rig
        self.connect = connect
        self._user, self._password_file = user, password_file
        self.command_timeout_s = float(command_timeout_s)
        self.client: Client | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.status: dict[str, Any] = {}
        self.recent: deque[dict[str, Any]] = deque(maxlen=_RECENT_BLOCKS)
        self._inbox: deque[dict[str, Any]] = deque(maxlen=_RECENT_BLOCKS)  # appended on Zenoh's thread
        self._wake_pending = False
        self.block_listeners: list[Callable[[dict[str, Any]], None]] = []
        self.status_listeners: list[Callable[[dict[str, Any]], None]] = []
        self._subs: list = []
        self._applied_sample = -1  # statuses older than the last applied command are stale
        self._runs_held = 0

    # ------------------------------------------------------------------ open, close

    async def open(self, timeout_s: float) -> None:
        """Open the session on the running loop, subscribe, and read the status once.

        Raises
        ------
        CommandError
            Bad credentials, or no daemon answered (:class:`~piezo_hil.service.client.DaemonUnreachable`).
        """
        if self.client is not None:
            return
        self.loop = asyncio.get_running_loop()
        self.client = await self.loop.run_in_executor(None, self._open_client, timeout_s)
        self._subs = [self.client.subscribe_telemetry(self._block_from_zenoh),
                      self.client.subscribe_status(self._status_from_zenoh)]
        self._take_status(await self.require({"type": "status"}), fresh=True)

    def _open_client(self, timeout_s: float) -> Client:
        from piezo_hil.service.security import client_credentials

        creds = client_credentials(self._user, self._password_file)
        user, password = creds if creds is not None else (None, None)
        client = Client(self.rig, self.connect, user=user, password=password)
        if not client.wait_alive(timeout_s):
            client.close()
            raise CommandError(f"no daemon alive on piezo/{self.rig}/alive at {self.connect} within {timeout_s:g} s: "
                               f"is `piezo-hil serve --rig {self.rig}` running there?")
        return client

    def close(self) -> None:
        """End the subscriptions and the session (idempotent)."""
        for sub in self._subs:
            sub.close()
        self._subs = []
        if self.client is not None:
            self.client.close()
            self.client = None

    # ------------------------------------------------------------------ commands

    async def command(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """Send ``cmd`` and return the daemon's reply (accepted or not)."""
        if self.client is None or self.loop is None:
            raise CommandError(f"rig {self.rig!r} is not connected: connect the device first (init_devices)")
        reply = await self.loop.run_in_executor(None, self.client.command, cmd, self.command_timeout_s)
        if reply.get("ok") and isinstance(reply.get("sample"), int):
            self._applied_sample = max(self._applied_sample, reply["sample"])
        return reply

    async def require(self, cmd: dict[str, Any]) -> dict[str, Any]:
        """:meth:`command`, raising the daemon's message when it refuses.

        Raises
        ------
        CommandError
            ``piezo/<rig> refused {...}: <the daemon's error>``.
        """
        reply = await self.command(cmd)
        if not reply.get("ok"):
            raise CommandError(f"piezo/{self.rig} refused {json.dumps(cmd)}: {reply.get('error', reply)}")
        return reply

    # ------------------------------------------------------------------ the run file

    async def hold_run(self, label: str) -> dict[str, Any] | None:
        """First holder: cut to a new run labelled ``label`` (``run_start``); the reply, None if already held."""
        self._runs_held += 1
        if self._runs_held > 1:
            return None
        try:
            reply = await self.require({"type": "run_start", "label": label})
        except BaseException:
            self._runs_held -= 1
            raise
        self._take_run(reply.get("run"), reply.get("label"))
        return reply

    async def release_run(self) -> dict[str, Any] | None:
        """Last holder: close the held run (``run_stop``: recording goes on in a new, unlabelled file)."""
        if self._runs_held == 0:
            return None
        self._runs_held -= 1
        if self._runs_held:
            return None
        reply = await self.command({"type": "run_stop"})
        if not reply.get("ok"):  # e.g. disarmed meanwhile: the daemon closed the run itself
            log.warning("piezo/%s: run_stop refused: %s", self.rig, reply.get("error"))
            return None
        self._take_run(reply.get("run"), None)
        return reply

    def _take_run(self, path: str | None, label: str | None) -> None:
        run = dict(self.status.get("run") or {})
        run.update(path=path, label=label)
        self.status = {**self.status, "run": run if path else None}
        for listener in list(self.status_listeners):
            listener(self.status)

    # ------------------------------------------------------------------ Zenoh threads -> the loop

    def _block_from_zenoh(self, block: dict[str, Any]) -> None:
        self._inbox.append(block)  # deque.append is atomic: no lock
        loop = self.loop
        if self.block_listeners and not self._wake_pending and loop is not None and not loop.is_closed():
            self._wake_pending = True
            loop.call_soon_threadsafe(self.drain)

    def _status_from_zenoh(self, status: dict[str, Any]) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._take_status, status)

    def drain(self) -> None:
        """Take in the telemetry received so far: into :attr:`recent`, and to every block listener (loop only)."""
        self._wake_pending = False
        while self._inbox:
            block = self._inbox.popleft()
            self.recent.append(block)
            for listener in list(self.block_listeners):
                listener(block)

    def latest(self) -> dict[str, Any] | None:
        """The newest telemetry block (after :meth:`drain`), None before the first."""
        self.drain()
        return self.recent[-1] if self.recent else None

    def _take_status(self, status: dict[str, Any], fresh: bool = False) -> None:
        if not fresh and isinstance(status.get("sample"), int) and status["sample"] <= self._applied_sample:
            return  # published before the last command took effect
        self.status = status
        for listener in list(self.status_listeners):
            listener(status)
