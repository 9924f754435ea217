"""The console's web server (aiohttp): the page, its WebSocket, the login, the rig list.

Routes:

- ``/`` the rig list with ``--all``, else a redirect to ``/rig/<rig>``; ``/rig/<rig>`` the console;
- ``/static/...`` the page's files (uPlot is shipped here, never fetched from a CDN);
- ``/api/session`` whether the page must log in, and as whom it acts (never a password);
- ``/api/login`` (POST ``{"user", "password"}``), ``/api/logout``;
- ``/api/rigs`` the rigs in reach (their liveliness tokens with ``--all``);
- ``/api/stats`` pages attached and the latest ``drawn`` reports (for ``piezo-hil bench``);
- ``/api/runs/<rig>`` the rig's runs (``piezo/<rig>/runs``); ``/runs/<rig>/<name>`` its MCAP file,
  ``/runs/<rig>/<name>/report`` its ``analyze`` report (markdown) and ``.../report/<figure>.png``;
- ``/ws/<rig>`` the page's WebSocket (:mod:`piezo_hil.apps.web.page`), refused from other origins.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import os
import re
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piezo_hil.apps.web.access import COOKIE, Identity, Logins, origin_allowed
from piezo_hil.apps.web.link import discover_rigs
from piezo_hil.apps.web.page import PageSession
from piezo_hil.apps.web.runs import RunCache
from piezo_hil.edges.rig import rig_problem
from piezo_hil.errors import PiezoHilError
from piezo_hil.service.client import Client, DaemonUnreachable

__all__ = ["ConsoleOptions", "Console", "make_app", "serve_console", "STATIC", "NICE"]

log = logging.getLogger("piezo_hil.service")

NICE = 10
"""``piezo-hil web`` lowers its own priority by this much: on the daemon's machine it yields the CPU to the loop."""

SOCKETS = "piezo_hil.sockets"  # app key: the open WebSockets, closed on shutdown

STATIC = Path(__file__).with_name("static")
"""The page's files: index.html, console.js, console.css and uPlot (with its license)."""


@dataclass
class ConsoleOptions:
    """What ``piezo-hil web`` was given.

    ``rigs`` is the one rig of ``--rig`` (``all_rigs`` False) or empty with ``--all``; ``user``
    and ``password`` the console's own Zenoh credentials, if any.
    """

    rigs: list[str]
    connect: list[str]
    host: str = "127.0.0.1"
    port: int = 8080
    all_rigs: bool = False
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    allow_origins: list[str] = field(default_factory=list)


def _refused(exc: Exception) -> bool:
    return "refused the Zenoh session" in str(exc)


class Console:
    """The console's state: identities, logins, thread pools, ``drawn`` reports."""

    def __init__(self, options: ConsoleOptions) -> None:
        self.options = options
        self.shared = Identity(options.connect, options.user, options.password)
        self.logins = Logins(options.connect)
        self.login_required = False
        self.pool = ThreadPoolExecutor(max_workers=8, thread_name_prefix="console-cmd")
        self.estop_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="console-disarm")
        self.drawn: collections.deque[tuple[float, int]] = collections.deque(maxlen=8192)
        self.pages = 0
        self._discovery: dict[int, Client] = {}
        self.runs = RunCache()

    def probe(self, ident: Identity) -> None:
        """Open ``ident``'s session (a rig's link, or the discovery session with ``--all``); raises if refused."""
        if self.options.all_rigs:
            self._discovery_client(ident)
        else:
            ident.link(self.options.rigs[0])

    def _discovery_client(self, ident: Identity) -> Client:
        c = self._discovery.get(id(ident))
        if c is None:
            c = Client("console", ident.connect, user=ident.user, password=ident._password)
            self._discovery[id(ident)] = c
        return c

    def rigs(self, ident: Identity) -> list[str]:
        """The rigs this identity may open (blocking)."""
        if not self.options.all_rigs:
            return list(self.options.rigs)
        return discover_rigs(self._discovery_client(ident))

    def startup(self) -> None:
        """Try the console's own session once: a refusal without credentials means each browser logs in."""
        try:
            self.probe(self.shared)
        except DaemonUnreachable as exc:
            if _refused(exc) and self.options.user is None:
                self.login_required = True
                log.info("console: the daemon refuses anonymous sessions: pages log in with their Zenoh user")
            else:
                log.warning("console: %s (retrying when a page connects)", exc)

    def identity(self, request) -> Identity | None:
        """The identity of a request: the shared one, or its login (None: must log in)."""
        if not self.login_required:
            return self.shared
        return self.logins.get(request.cookies.get(COOKIE))

    def close(self) -> None:
        """Close every session and pool."""
        for c in self._discovery.values():
            c.close()
        self._discovery.clear()
        self.shared.close()
        self.logins.close()
        self.runs.close()
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.estop_pool.shutdown(wait=False, cancel_futures=True)


def _shapers() -> list[str]:
    from piezo_hil.numerics.shaping import SHAPERS

    return ["none", *[s for s in SHAPERS if s != "none"]]


def make_app(console: Console):
    """The aiohttp application of ``console``."""
    from aiohttp import web

    opts = console.options

    def same_origin(request) -> bool:
        return origin_allowed(request.headers.get("Origin"), request.headers.get("Host"), opts.allow_origins)

    @web.middleware
    async def headers(request, handler):
        resp = await handler(request)
        resp.headers.setdefault("Content-Security-Policy", "default-src 'self'; img-src 'self' data:; "
                                "style-src 'self' 'unsafe-inline'; connect-src 'self'; frame-ancestors 'none'")
        resp.headers.setdefault("X-Content-Type-Options", "nosniff")
        resp.headers.setdefault("Referrer-Policy", "no-referrer")
        if request.path.startswith("/api/"):
            resp.headers.setdefault("Cache-Control", "no-store")
        return resp

    async def run_blocking(fn, *args):
        return await asyncio.get_running_loop().run_in_executor(console.pool, fn, *args)

    def check_rig(rig: str) -> None:
        problem = rig_problem(rig)
        if problem is not None:
            raise web.HTTPBadRequest(text=problem)
        if not opts.all_rigs and rig not in opts.rigs:
            raise web.HTTPNotFound(text=f"this console serves rig {opts.rigs[0]!r}, not {rig!r}")

    async def index(request):
        if not opts.all_rigs and request.path == "/":
            raise web.HTTPFound(f"/rig/{opts.rigs[0]}")
        if "rig" in request.match_info:
            check_rig(request.match_info["rig"])
        return web.FileResponse(STATIC / "index.html")

    async def session(request):
        ident = console.identity(request)
        return web.json_response({"login_required": console.login_required and ident is None,
                                  "login_mode": console.login_required,
                                  "user": ident.user if ident else None, "all": opts.all_rigs,
                                  "rigs": list(opts.rigs)})

    async def login(request):
        if not same_origin(request):
            raise web.HTTPForbidden(text="login from another origin refused")
        try:
            body = await request.json()
            user, password = body["user"], body["password"]
            if not (isinstance(user, str) and isinstance(password, str) and user and password):
                raise TypeError
        except Exception:
            return web.json_response({"ok": False, "error": "give a user name and a password"}, status=400)
        try:
            token, ident = await run_blocking(console.logins.login, user, password, console.probe)
        except DaemonUnreachable as exc:
            log.info("console: login of %r refused", user)
            return web.json_response({"ok": False, "error": str(exc)}, status=403)
        log.info("console: %r logged in", user)
        resp = web.json_response({"ok": True, "user": ident.user})
        resp.set_cookie(COOKIE, token, httponly=True, samesite="Strict", path="/")
        return resp

    async def logout(request):
        if not same_origin(request):
            raise web.HTTPForbidden(text="logout from another origin refused")
        console.logins.logout(request.cookies.get(COOKIE))
        resp = web.json_response({"ok": True})
        resp.del_cookie(COOKIE, path="/")
        return resp

    async def rigs(request):
        ident = console.identity(request)
        if ident is None:
            raise web.HTTPUnauthorized(text="log in first")
        try:
            names = await run_blocking(console.rigs, ident)
        except DaemonUnreachable as exc:
            return web.json_response({"rigs": [], "error": str(exc)})
        return web.json_response({"rigs": names})

    async def stats(request):
        return web.json_response({"pages": console.pages, "pid": os.getpid(), "now": time.monotonic(),
                                  "drawn": list(console.drawn)[-int(request.query.get("last", "2048")):]})

    async def rig_session(request):
        rig = request.match_info["rig"]
        check_rig(rig)
        ident = console.identity(request)
        if ident is None:
            raise web.HTTPUnauthorized(text="log in first")
        try:
            link = await run_blocking(ident.link, rig)
        except DaemonUnreachable as exc:
            raise web.HTTPServiceUnavailable(text=str(exc))
        return rig, link.client.session

    async def runs_list(request):
        rig, session = await rig_session(request)
        try:
            return web.json_response({"runs": await run_blocking(console.runs.listing, session, rig)})
        except PiezoHilError as exc:
            return web.json_response({"runs": [], "error": str(exc)})

    async def run_download(request):
        rig, session = await rig_session(request)
        name = request.match_info["name"]
        try:
            path = await run_blocking(console.runs.run_file, session, rig, name)
        except PiezoHilError as exc:
            raise web.HTTPNotFound(text=str(exc))
        return web.FileResponse(path, headers={"Content-Disposition": f'attachment; filename="{name}"',
                                               "Content-Type": "application/octet-stream"})

    async def run_report(request):
        rig, session = await rig_session(request)
        try:
            folder = await run_blocking(console.runs.report, session, rig, request.match_info["name"])
        except PiezoHilError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=404)
        return web.json_response({"ok": True, "markdown": (folder / "report.md").read_text()})

    async def run_figure(request):
        rig, session = await rig_session(request)
        figure = request.match_info["figure"]
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*\.png", figure):
            raise web.HTTPNotFound(text="not a figure of the report")
        try:
            folder = await run_blocking(console.runs.report, session, rig, request.match_info["name"])
        except PiezoHilError as exc:
            raise web.HTTPNotFound(text=str(exc))
        if not (folder / figure).is_file():
            raise web.HTTPNotFound(text=f"the report has no figure {figure}")
        return web.FileResponse(folder / figure)

    async def websocket(request):
        rig = request.match_info["rig"]
        check_rig(rig)
        if not same_origin(request):
            log.warning("console: WebSocket from origin %r refused", request.headers.get("Origin"))
            raise web.HTTPForbidden(text="WebSocket from another origin refused")
        ident = console.identity(request)
        if ident is None:
            raise web.HTTPUnauthorized(text="log in first")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=16 * 1024 * 1024)
        await ws.prepare(request)
        try:
            link = await run_blocking(ident.link, rig)
        except DaemonUnreachable as exc:
            if _refused(exc) and opts.user is None and not console.login_required:
                console.login_required = True
            await ws.send_json({"type": "error", "error": str(exc), "login_required": console.login_required})
            await ws.close()
            return ws
        hello = {"rig": rig, "user": ident.user, "shapers": _shapers(), "all": opts.all_rigs}
        console.pages += 1
        request.app[SOCKETS].add(ws)
        try:
            await PageSession(ws, link, (console.pool, console.estop_pool), console.drawn, hello).run()
        finally:
            console.pages -= 1
        return ws

    async def close_sockets(app) -> None:
        for ws in list(app[SOCKETS]):
            await ws.close(message=b"console stopping")

    app = web.Application(middlewares=[headers])
    app[SOCKETS] = weakref.WeakSet()
    app.on_shutdown.append(close_sockets)
    app.router.add_get("/", index)
    app.router.add_get("/rig/{rig}", index)
    app.router.add_get("/api/session", session)
    app.router.add_post("/api/login", login)
    app.router.add_post("/api/logout", logout)
    app.router.add_get("/api/rigs", rigs)
    app.router.add_get("/api/stats", stats)
    app.router.add_get("/ws/{rig}", websocket)
    app.router.add_get("/api/runs/{rig}", runs_list)
    app.router.add_get("/runs/{rig}/{name}/report", run_report)
    app.router.add_get("/runs/{rig}/{name}/report/{figure}", run_figure)
    app.router.add_get("/runs/{rig}/{name}", run_download)
    app.router.add_static("/static/", STATIC, show_index=False)
    return app


def serve_console(options: ConsoleOptions) -> int:
    """Run the console until SIGINT/SIGTERM; prints ``piezo-hil web: serving http://HOST:PORT/...`` once listening."""
    import signal

    from aiohttp import web

    try:
        os.nice(NICE)
    except OSError:  # not allowed here: run at the priority we have
        pass
    console = Console(options)
    console.startup()
    app = make_app(console)

    async def main() -> None:
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, options.host, options.port)
        await site.start()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        where = "" if options.all_rigs else f"rig/{options.rigs[0]}"
        print(f"piezo-hil web: serving http://{options.host}:{options.port}/{where}", flush=True)
        try:
            await stop.wait()
        finally:
            await runner.cleanup()
            await loop.run_in_executor(None, console.close)

    asyncio.run(main())
    return 0
