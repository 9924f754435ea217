"""A daemon's client: :class:`Client` for Python; ``piezo-hil send / status / runs`` (:mod:`piezo_hil.cli.client`)
for the shell.

Keys (prefix ``piezo/<rig>``): ``cmd`` (queryable, one JSON command in, one JSON reply
out), ``status`` (JSON publications), ``telemetry`` (CDR sample blocks, see
:mod:`piezo_hil.telemetry`), ``alive`` (the daemon's liveliness token). The full
interface is in ``docs/zenoh-api.md``.

Examples
--------
Shell (the daemon listens on ``tcp/127.0.0.1:7447`` by default)::

    piezo-hil send arm
    piezo-hil send step target_um=5
    piezo-hil send shaper name=zvd
    piezo-hil send --json '{"type": "sine", "amplitude_um": 5, "frequency_hz": 10, "cycles": 3}'
    piezo-hil status --watch

Python::

    with Client(rig="sim") as c:
        c.command({"type": "arm"})
        c.command({"type": "step", "target_um": 5.0})
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from typing import Any

from piezo_hil.edges import strictjson
from piezo_hil.errors import CommandError
from piezo_hil.service.zenoh_session import key
from piezo_hil.service.zenoh_session import open_session
from piezo_hil.edges.rig import rig_problem

__all__ = [
    "Client",
    "DaemonUnreachable",
    "Subscription",
    "DEFAULT_ENDPOINT",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``piezo-hil serve`` listens by default (``configs/daemon_sim.toml``)."""

class DaemonUnreachable(CommandError):
    """No daemon answered a command on ``piezo/<rig>/cmd`` within the timeout."""


def _refusal(connect: Sequence[str], user: str | None) -> str | None:
    """Why a session to ``connect`` that reached no peer was refused, if something listens there
    (Zenoh reports a refused login only in its own log); None if nothing listens."""
    from piezo_hil.service.zenoh_session import tcp_listeners

    listening = tcp_listeners(connect)
    if not listening:
        return None
    if user:
        return (f"authentication failed: {listening[0]} accepts connections but refused the Zenoh session of user "
                f"{user!r}: wrong user name or password (see the daemon's security.dictionary_file)")
    return (f"{listening[0]} accepts connections but refused the Zenoh session: a daemon with [security] enabled "
            "refuses sessions without --user/--password-file (or $PIEZO_HIL_USER and $PIEZO_HIL_PASSWORD_FILE)")


class Subscription:
    """A live subscription; :meth:`close` ends it. ``errors`` counts callback exceptions."""

    def __init__(self, subscriber) -> None:
        self._sub = subscriber
        self.errors = 0
        self.last_error: BaseException | None = None

    @property
    def session(self):
        """The open Zenoh session (for :mod:`piezo_hil.service.runs_client` and other keys)."""
        return self._session

    def close(self) -> None:
        """Undeclare the subscriber."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class Client:
    """Talk to a ``piezo-hil serve`` daemon over Zenoh.

    Parameters
    ----------
    rig : str
        Key prefix ``piezo/<rig>`` (the daemon's ``--rig``); a rig name, never a wildcard
        (:data:`~piezo_hil.zenoh_session.RIG_PATTERN`).
    connect : str or sequence of str, optional
        Endpoints to connect to (default :data:`DEFAULT_ENDPOINT`, the daemon's default
        ``listen``); ``()`` with ``listen`` given to wait for the daemon to connect.
    listen : str or sequence of str, optional
        Endpoints to listen on (none by default: the session opens no listening socket).
    mode : {"client", "peer"}, optional
        Zenoh session mode. Default ``"client"``: the session connects to the first
        reachable ``connect`` endpoint and neither listens nor routes, so a client never
        links two daemons. ``"peer"`` when ``listen`` is given.
    zenoh_options : dict, optional
        Extra Zenoh config ``path -> value``.
    user, password : str, optional
        Credentials for a daemon with ``[security]`` enabled (Zenoh user/password
        authentication, :mod:`piezo_hil.security`).

    Raises
    ------
    CommandError
        ``rig`` is not a rig name, or a client-mode session has no ``connect`` endpoint.
    DaemonUnreachable
        A client-mode session reached none of the ``connect`` endpoints.
    """

    def __init__(self, rig: str = "sim", connect: str | Sequence[str] | None = DEFAULT_ENDPOINT,
                 listen: str | Sequence[str] | None = None, *, mode: str | None = None,
                 zenoh_options: dict[str, Any] | None = None, user: str | None = None,
                 password: str | None = None) -> None:
        self._session = None
        problem = rig_problem(rig)
        if problem is not None:
            raise CommandError(problem)
        self.rig = rig
        self.connect = [connect] if isinstance(connect, str) else list(connect or [])
        self.listen = [listen] if isinstance(listen, str) else list(listen or [])
        self.user = user
        mode = mode or ("peer" if self.listen else "client")
        if mode == "client" and not self.connect:
            raise CommandError("a client session needs a connect endpoint (the daemon's listen, "
                               f"default {DEFAULT_ENDPOINT}), or listen endpoints for the daemon to connect to")
        options = dict(zenoh_options or {})
        if user is not None or password is not None:
            from piezo_hil.service.security import client_options

            options.update(client_options(user or "", password or ""))
        try:
            self._session = open_session(self.listen or None, self.connect or None, mode, options or None)
        except Exception as err:
            if mode != "client":
                raise
            text = str(err).split(" at /", 1)[0].strip().rstrip("!.")  # Zenoh appends its source location
            refused = _refusal(self.connect, user)
            if refused is not None:
                raise DaemonUnreachable(refused) from None
            raise DaemonUnreachable(f"no daemon reachable at {self.connect} ({text}): is `piezo-hil serve "
                                    f"--rig {rig}` running there?") from None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def session(self):
        """The open Zenoh session (for :mod:`piezo_hil.service.runs_client` and other keys)."""
        return self._session

    def close(self) -> None:
        """Close the Zenoh session (and every subscription made through it)."""
        if self._session is not None:
            self._session.close()
            self._session = None

    def _where(self) -> str:
        parts = []
        if self.connect:
            parts.append(f"connect={self.connect}")
        if self.listen:
            parts.append(f"listen={self.listen}")
        return ", ".join(parts) or "no endpoints"

    def command(self, cmd: dict[str, Any] | str | bytes, timeout: float = 5.0) -> dict[str, Any]:
        """Send one command and return the daemon's decoded JSON reply.

        Parameters
        ----------
        cmd : dict, str or bytes
            The command (``{"type": "step", "target_um": 5.0}``); a str or bytes is
            sent as is (already JSON).
        timeout : float
            Seconds to wait for the reply (the daemon answers once the loop applied it).

        Returns
        -------
        dict
            ``{"ok": true, "sample": N, ...}`` or ``{"ok": false, "error": "..."}``.

        Raises
        ------
        DaemonUnreachable
            No daemon answered on ``piezo/<rig>/cmd`` within ``timeout``.
        CommandError
            ``cmd`` is not JSON-serialisable (e.g. a NaN field).
        """
        if isinstance(cmd, (str, bytes)):
            payload = cmd
        else:
            try:
                payload = json.dumps(cmd, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise CommandError(f"command {cmd!r} cannot be sent as JSON: {exc} (NaN and Infinity "
                                   "are not JSON; give finite numbers)") from None
        k = key(self.rig, "cmd")
        # the attachment names this session: the daemon's rate limits are per session
        for reply in self._session.get(k, payload=payload, attachment=str(self._session.zid()), timeout=timeout):
            if reply.ok is not None:
                return _as_reply(reply.ok.payload.to_bytes())
            text = reply.err.payload.to_bytes().decode(errors="replace")
            if "timeout" in text.lower():
                break
            return _as_reply(reply.err.payload.to_bytes(), error=True)
        raise DaemonUnreachable(f"no daemon answered on {k} within {timeout:g} s ({self._where()}); {self._hint()}")

    def _hint(self) -> str:
        try:
            connected = bool(list(self._session.info.peers_zid()) or list(self._session.info.routers_zid()))
        except Exception:
            connected = True
        if not connected:
            refused = _refusal(self.connect, self.user)
            if refused is not None:
                return f"no Zenoh peer is connected: {refused}"
            return f"no Zenoh peer is connected: is `piezo-hil serve --rig {self.rig}` running there?"
        if self.user:
            return (f"connected, but the command got no reply: is the rig {self.rig!r} right, and is user "
                    f"{self.user!r} among the daemon's security.operators?")
        return f"is `piezo-hil serve --rig {self.rig}` running and reachable there?"

    def status(self, timeout: float = 5.0) -> dict[str, Any]:
        """The daemon's current status (the reply to ``{"type": "status"}``).

        Raises
        ------
        DaemonUnreachable
            No daemon answered within ``timeout``.
        """
        return self.command({"type": "status"}, timeout)

    def alive(self, timeout: float = 1.0) -> bool:
        """Whether the daemon's liveliness token ``piezo/<rig>/alive`` is present."""
        replies = self._session.liveliness().get(key(self.rig, "alive"), timeout=timeout)
        return any(r.ok is not None for r in replies)

    def rigs(self, timeout: float = 2.0) -> list[dict[str, Any]]:
        """Every daemon reachable through this session's router, with its last status
        (:func:`piezo_hil.service.discovery.discover`)."""
        from piezo_hil.service.discovery import discover

        return discover(self._session, timeout)

    def wait_alive(self, timeout: float = 10.0) -> bool:
        """Poll :meth:`alive` until it is true or ``timeout`` (s) passes."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if self.alive(max(0.05, min(1.0, left))):
                return True
            if left <= 0:
                return False
            time.sleep(0.05)

    def subscribe_telemetry(self, callback: Callable[[dict[str, Any]], None], *, raw: bool = False) -> Subscription:
        """Call ``callback`` for every telemetry block.

        Parameters
        ----------
        callback : callable
            Receives :func:`piezo_hil.telemetry.decode_block` of each block (``first_sample``,
            ``sample_rate_hz``, one float array per signal, ``flags``), or the raw CDR
            bytes with ``raw=True``. It runs on a Zenoh thread: keep it short.
        """
        from piezo_hil.edges.telemetry import decode_block

        return self._subscribe("telemetry", callback, (lambda b: b) if raw else decode_block)

    def subscribe_status(self, callback: Callable[[dict[str, Any]], None]) -> Subscription:
        """Call ``callback`` with every status publication (a dict)."""
        return self._subscribe("status", callback, strictjson.loads)

    def _subscribe(self, leaf: str, callback: Callable[[Any], None], decode: Callable[[bytes], Any]) -> Subscription:
        holder: list[Subscription] = []

        def on_sample(sample) -> None:
            try:
                callback(decode(sample.payload.to_bytes()))
            except Exception as exc:  # a client bug must not kill Zenoh's thread silently
                sub = holder[0]
                sub.errors += 1
                sub.last_error = exc

        sub = Subscription(None)
        holder.append(sub)
        sub._sub = self._session.declare_subscriber(key(self.rig, leaf), on_sample)
        return sub


def _as_reply(data: bytes, error: bool = False) -> dict[str, Any]:
    text = data.decode(errors="replace")
    try:
        reply = strictjson.loads(text)
    except json.JSONDecodeError:
        return {"ok": False, "error": text if error else f"reply is not JSON: {text[:200]!r}"}
    except ValueError as exc:  # a key given twice: which one counts is ambiguous
        return {"ok": False, "error": f"reply refused: {exc}"}
    if not isinstance(reply, dict):
        return {"ok": False, "error": f"reply is not a JSON object: {text[:200]!r}"}
    if error:
        reply.setdefault("ok", False)
    return reply
