"""One browser page on its WebSocket: live frames, status, step triggers, and its commands.

Messages from the page (JSON text):

- ``{"type": "view", "window_s": W, "width": PX}``: the scope's window and width;
- ``{"type": "command", "id": N, "command": {...}}``: a daemon command, answered
  ``{"type": "reply", "id": N, "command": TYPE, "reply": {...}}`` with the daemon's reply,
  refusals included (``disarm`` runs on a thread of its own, never behind other commands);
- ``{"type": "trigger", "enabled": bool}``: trigger mode, a frozen capture on each step;
- ``{"type": "zoom", "from": A, "to": B, "width": PX}``: samples ``[A, B)`` again at full width;
- ``{"type": "drawn", "sample": N}``: the newest sample the page drew (for the latency figure).

To the page: binary frames (:mod:`piezo_hil.apps.web.scope`), ``status`` (the daemon's status
and the console's gap counters), ``trigger`` (the step's overshoot and settling) and ``error``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from concurrent.futures import Executor
from typing import Any

from piezo_hil.apps.web.link import RigLink
from piezo_hil.apps.web.scope import ScopeStream, step_report
from piezo_hil.edges import strictjson
from piezo_hil.formatting import json_ready

__all__ = ["PageSession", "FRAME_HZ"]

log = logging.getLogger("piezo_hil.service")

FRAME_HZ = 30.0
"""Live frames a second sent to each page."""

_XY_EVERY = 5  # frames between XY frames
_IN_FLIGHT = 3  # live frames sent and not yet drawn
_STALE_S = 2.0  # no status for this long: the banner says so


class PageSession:
    """Serve one page until its WebSocket closes.

    Parameters
    ----------
    ws : aiohttp.web.WebSocketResponse
        The prepared WebSocket.
    link : RigLink
        The rig, as the page's Zenoh identity sees it.
    pools : (Executor, Executor)
        Threads for commands, and the one for ``disarm``.
    drawn : collections.deque
        Where ``(monotonic time, sample)`` of each ``drawn`` report is kept.
    hello : dict
        Sent first (rig, user, shapers, ...).
    """

    def __init__(self, ws, link: RigLink, pools: tuple[Executor, Executor], drawn, hello: dict[str, Any]) -> None:
        self.ws = ws
        self.link = link
        self.pools = pools
        self.drawn = drawn
        self.hello = hello
        self.scope = ScopeStream(link.ring)
        self.trigger = False
        self._steps_seen = len(link.steps)
        self._pending: list[tuple[int, float]] = []
        self._status_version = -1
        self._closed = False
        self._unacked = 0  # live frames sent since the page last reported a draw
        self._acked_at = time.monotonic()

    async def run(self) -> None:
        """Talk to the page until it goes away."""
        await self._send_json({"type": "hello", **self.hello})
        pusher = asyncio.create_task(self._push())
        try:
            async for msg in self.ws:
                if msg.type.name != "TEXT":
                    if msg.type.name in ("ERROR", "CLOSE", "CLOSING", "CLOSED"):
                        break
                    continue
                await self._handle(msg.data)
        finally:
            self._closed = True
            pusher.cancel()
            try:
                await pusher
            except (asyncio.CancelledError, Exception):
                pass

    async def _send_json(self, obj: dict[str, Any]) -> None:
        if not self.ws.closed:
            await self.ws.send_str(json.dumps(json_ready(obj), allow_nan=False))

    async def _handle(self, text: str) -> None:
        try:
            msg = strictjson.loads(text)
        except ValueError as exc:
            await self._send_json({"type": "error", "error": f"not a JSON message: {exc}"})
            return
        kind = msg.get("type") if isinstance(msg, dict) else None
        if kind == "command":
            asyncio.create_task(self._command(msg))
        elif kind == "view":
            try:
                self.scope.set_view(float(msg["window_s"]), int(msg["width"]))
            except (KeyError, TypeError, ValueError) as exc:
                await self._send_json({"type": "error", "error": f"view: {exc!r}; give window_s and width"})
        elif kind == "drawn" and isinstance(msg.get("sample"), (int, float)):
            self.drawn.append((time.monotonic(), int(msg["sample"])))
            self._unacked, self._acked_at = 0, time.monotonic()
        elif kind == "trigger":
            self.trigger = bool(msg.get("enabled"))
            self._steps_seen, _ = self.link.steps_since(0)
            self._pending.clear()
        elif kind == "zoom":
            try:
                frame = self.scope.snapshot(int(msg["from"]), int(msg["to"]), "zoom", int(msg.get("width", 0)) or None)
            except (KeyError, TypeError, ValueError) as exc:
                await self._send_json({"type": "error", "error": f"zoom: {exc!r}; give from and to (samples)"})
                return
            if frame is not None:
                await self.ws.send_bytes(frame)
        else:
            await self._send_json({"type": "error", "error": f"unknown message type {kind!r}"})

    async def _command(self, msg: dict[str, Any]) -> None:
        cmd = msg.get("command")
        ident = msg.get("id")
        if not isinstance(cmd, dict) or not isinstance(cmd.get("type"), str):
            reply = {"ok": False, "error": "command: expected a JSON object with a string 'type'"}
        else:
            pool = self.pools[1] if cmd["type"] == "disarm" else self.pools[0]
            loop = asyncio.get_running_loop()
            reply = await loop.run_in_executor(pool, self.link.command, cmd)
            who = self.link.user or "anonymous"
            if reply.get("ok"):
                log.info("console: %s: %s accepted (sample %s)", who, cmd["type"], reply.get("sample"))
            else:
                log.info("console: %s: %s refused: %s", who, cmd["type"], str(reply.get("error"))[:300])
        await self._send_json({"type": "reply", "id": ident,
                               "command": cmd.get("type") if isinstance(cmd, dict) else None, "reply": reply})

    async def _push(self) -> None:
        period = 1.0 / FRAME_HZ
        tick = 0
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while not self._closed and not self.ws.closed:
            # at most _IN_FLIGHT frames the page has not drawn yet: a slow browser gets fewer, fuller
            # frames (the next one carries every column since), never a queue of stale ones
            if self._unacked < _IN_FLIGHT or time.monotonic() - self._acked_at > 1.0:
                frame = self.scope.frame()
                if frame is not None:
                    await self.ws.send_bytes(frame)
                    self._unacked += 1
            if tick % _XY_EVERY == 0:
                xy = self.scope.xy()
                if xy is not None:
                    await self.ws.send_bytes(xy)
            await self._push_status()
            if self.trigger:
                await self._push_triggers()
            tick += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))
            if loop.time() - next_t > 1.0:  # fell far behind (a stalled machine): do not burst
                next_t = loop.time()

    async def _push_status(self) -> None:
        version, status = self.link.latest_status()
        ring = self.link.ring
        age = time.monotonic() - self.link.status_time if self.link.status_time else None
        stale = age is None or age > _STALE_S
        if version == self._status_version and not stale:
            return
        if version == self._status_version and stale and int(time.monotonic() * 2) % 2:
            return  # repeat the stale notice twice a second, not every frame
        self._status_version = version
        await self._send_json({"type": "status", "status": status,
                               "telemetry": {"gaps": ring.gaps, "lost_samples": ring.lost_samples,
                                             "last_gap": ring.last_gap, "restarts": ring.restarts,
                                             "end": ring.end},
                               "status_age_s": age, "stale": stale})

    async def _push_triggers(self) -> None:
        count, new = self.link.steps_since(self._steps_seen)
        self._steps_seen = count
        self._pending.extend(new)
        _, end = self.link.ring.bounds()
        ready = [p for p in self._pending if self.scope.trigger_span(p[0])[1] <= end]
        for sample, target in ready:
            self._pending.remove((sample, target))
            a, b = self.scope.trigger_span(sample)
            frame = self.scope.snapshot(a, b, "trigger", extra=float(sample))
            if frame is None:
                continue
            loop = asyncio.get_running_loop()
            report = await loop.run_in_executor(self.pools[0], step_report, self.link.ring, sample, b, target)
            await self.ws.send_bytes(frame)
            await self._send_json({"type": "trigger", **report})

