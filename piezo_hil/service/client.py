"""A daemon's client: :class:`Client` for Python, ``piezo-hil send / status / runs`` for the shell.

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

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from piezo_hil.edges import strictjson
from piezo_hil.errors import CommandError, PiezoHilError
from piezo_hil.service.zenoh_session import key
from piezo_hil.service.zenoh_session import open_session
from piezo_hil.edges.rig import rig_problem

__all__ = [
    "Client",
    "DaemonUnreachable",
    "Subscription",
    "DEFAULT_ENDPOINT",
    "parse_fields",
    "add_auth_args",
    "credentials_from_args",
    "seconds",
    "configure_send",
    "run_send",
    "configure_status",
    "run_status",
    "configure_runs",
    "run_runs",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``piezo-hil serve`` listens by default (``configs/daemon_sim.toml``)."""

EXIT_OK, EXIT_REFUSED, EXIT_NO_DAEMON = 0, 1, 2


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


def parse_fields(fields: Sequence[str]) -> dict[str, Any]:
    """``["target_um=5", "name=zvd", "enabled=true"]`` -> ``{"target_um": 5, "name": "zvd", "enabled": True}``.

    A value is parsed as JSON when it is valid JSON (numbers, ``true``/``false``/``null``,
    lists, objects, quoted strings), else kept as a string.

    Raises
    ------
    CommandError
        A field without ``=``, with an empty key, given twice, or a NaN / Infinity value.
    """
    out: dict[str, Any] = {}
    for f in fields:
        name, sep, value = f.partition("=")
        if not sep or not name:
            raise CommandError(f"field {f!r}: expected key=value (e.g. target_um=5)")
        if name in out:
            raise CommandError(f"field {name!r} given twice; each field may appear once")
        try:
            out[name] = _loads(value)
        except _NotFinite as exc:
            raise CommandError(f"field {f!r}: {exc}") from None
        except ValueError:
            out[name] = value
    return out


class _NotFinite(Exception):
    pass


def _not_finite(word: str) -> None:
    raise _NotFinite(f"{word} is not a number a command accepts (give a finite number)")


def _loads(text: str) -> Any:
    """``json.loads`` without Python's NaN / Infinity extension (raises :class:`_NotFinite`) and refusing
    duplicate keys."""
    return strictjson.loads(text, parse_constant=_not_finite)


# --------------------------------------------------------------------------- command line


def seconds(text: str) -> float:
    """``argparse`` type of a timeout: a finite number of seconds in [0, 1e6]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0.0 <= value <= 1e6):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number of seconds in [0, 1e6]")
    return value


def add_auth_args(parser: argparse.ArgumentParser) -> None:
    """``--user`` / ``--password-file`` of every command that talks to a daemon (read by
    :func:`credentials_from_args`)."""
    parser.add_argument("--user", metavar="NAME",
                        help="user name for a daemon with access control (default: $PIEZO_HIL_USER)")
    parser.add_argument("--password-file", metavar="FILE",
                        help="file whose first line is the password (default: $PIEZO_HIL_PASSWORD_FILE, "
                             "else $PIEZO_HIL_PASSWORD)")


def credentials_from_args(args: argparse.Namespace) -> tuple[str | None, str | None]:
    """``(user, password)`` from :func:`add_auth_args` options, else the environment; ``(None, None)``.

    Raises
    ------
    CommandError
        A password file without a user, a user without a password, an unreadable file.
    """
    from piezo_hil.service.security import client_credentials

    try:
        creds = client_credentials(getattr(args, "user", None), getattr(args, "password_file", None))
    except PiezoHilError as exc:  # a usage error, like a bad command line
        raise CommandError(str(exc)) from None
    return creds if creds is not None else (None, None)


def _connection_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", default="sim", help="daemon rig: key prefix piezo/<rig>, a name, no wildcard "
                                                     "(default: sim)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint of the daemon, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, for a daemon that connects to this client (the session "
                             "is then a peer; without --listen it is a Zenoh client that opens no port)")
    parser.add_argument("--timeout", type=seconds, default=5.0, metavar="S", help="seconds to wait (default 5)")
    add_auth_args(parser)


def _client(args: argparse.Namespace) -> Client:
    connect = args.connect if args.connect else ([] if args.listen else [DEFAULT_ENDPOINT])
    user, password = credentials_from_args(args)
    try:
        return Client(args.rig, connect, args.listen, user=user, password=password)
    except DaemonUnreachable:
        raise
    except PiezoHilError as exc:  # a bad endpoint or user name
        raise CommandError(str(exc)) from None
    except Exception as exc:  # Zenoh could not open the session (e.g. a --listen address in use)
        from piezo_hil.service.zenoh_session import zenoh_message

        raise CommandError(f"cannot open a Zenoh session (connect={connect}, listen={args.listen or []}): "
                           f"{zenoh_message(exc)}") from None


def configure_send(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil send``."""
    parser.description = ("Send one command to a daemon and print its JSON reply. Exit status: 0 accepted, "
                          "1 refused by the daemon, 2 no daemon answered (or a usage error).")
    _connection_args(parser)
    parser.add_argument("--json", metavar="JSON", help="the whole command as a JSON object")
    parser.add_argument("type", nargs="?", help="command type (arm, disarm, step, sine, shaper, status, ...), "
                                                "or a JSON object")
    parser.add_argument("fields", nargs="*", metavar="key=value",
                        help="command fields; values are JSON when they parse (5, true, [1,2]), else strings")


def _command_from_args(args: argparse.Namespace) -> dict[str, Any]:
    if args.json is not None:
        if args.type is not None:
            raise CommandError("give either --json or TYPE [key=value ...], not both")
        text = args.json
    elif args.type is not None and args.type.lstrip().startswith("{"):
        if args.fields:
            raise CommandError("a JSON command takes no key=value fields")
        text = args.type
    elif args.type is not None:
        return {"type": args.type, **parse_fields(args.fields)}
    else:
        raise CommandError("missing the command: TYPE [key=value ...] or --json '{...}'")
    try:
        cmd = _loads(text)
    except _NotFinite as exc:
        raise CommandError(f"--json: {exc}") from None
    except ValueError as exc:
        raise CommandError(f"--json: not valid JSON ({exc})") from None
    if not isinstance(cmd, dict):
        raise CommandError(f"--json: a command is a JSON object, got {type(cmd).__name__}")
    return cmd


def run_send(args: argparse.Namespace) -> int:
    """Send the command; print the reply; 0 ok, 1 refused, 2 no daemon answered."""
    try:
        cmd = _command_from_args(args)
        client = _client(args)
    except CommandError as exc:
        print(f"piezo-hil send: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    with client as c:
        try:
            reply = c.command(cmd, args.timeout)
        except CommandError as exc:  # DaemonUnreachable too
            print(f"piezo-hil send: {exc}", file=sys.stderr)
            return EXIT_NO_DAEMON
    print(json.dumps(reply))
    return EXIT_OK if reply.get("ok") is True else EXIT_REFUSED


def configure_status(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil status``."""
    parser.description = ("Print a daemon's status as JSON (the reply to a status command), or with --watch "
                          "every status publication, one per line. Exit status 2 if no daemon answered.")
    _connection_args(parser)
    parser.add_argument("--watch", action="store_true", help="print every publication until interrupted")
    parser.add_argument("--count", type=int, default=0, metavar="N", help="with --watch: stop after N")


def run_status(args: argparse.Namespace) -> int:
    """Print the status once, or watch it."""
    try:
        client = _client(args)
    except CommandError as exc:
        print(f"piezo-hil status: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    with client as c:
        if not args.watch:
            try:
                reply = c.status(args.timeout)
            except DaemonUnreachable as exc:
                print(f"piezo-hil status: {exc}", file=sys.stderr)
                return EXIT_NO_DAEMON
            print(json.dumps(reply, indent=2))
            return EXIT_OK if reply.get("ok", True) is True else EXIT_REFUSED
        return _watch(c, args)


def _watch(c: Client, args: argparse.Namespace) -> int:
    done = threading.Event()
    seen = [0]
    lock = threading.Lock()

    def show(status: dict[str, Any]) -> None:
        with lock:
            if done.is_set():
                return
            print(json.dumps(status), flush=True)
            seen[0] += 1
            if args.count and seen[0] >= args.count:
                done.set()

    sub = c.subscribe_status(show)
    try:
        if not c.wait_alive(args.timeout):
            print(f"piezo-hil status: no daemon alive on {key(c.rig, 'alive')} within {args.timeout:g} s "
                  f"({c._where()}); {c._hint()}", file=sys.stderr)
            return EXIT_NO_DAEMON
        while not done.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        done.set()
        sub.close()
    return EXIT_OK


def configure_runs(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil runs``."""
    parser.description = "List the recorded runs (MCAP files) of a runs folder."
    parser.add_argument("--runs", default="runs", metavar="DIR", help="runs folder (default: ./runs)")
    parser.add_argument("--json", action="store_true", help="print the summaries as a JSON list")


def run_runs(args: argparse.Namespace) -> int:
    """Print one line per run: start time, label, samples, duration, state, file."""
    from piezo_hil.edges.runfile import list_runs

    runs = list_runs(args.runs)
    if args.json:
        print(json.dumps(runs, indent=2, default=str))
        return EXIT_OK
    if not runs:
        print(f"no runs in {args.runs}")
        return EXIT_OK
    print(f"{'start (UTC)':19}  {'label':16}  {'samples':>10}  {'duration':>9}  {'state':10}  file")
    for r in runs:
        if "error" in r:
            print(f"{'?':19}  {'?':16}  {'?':>10}  {'?':>9}  {'unreadable':10}  {r['path']}: {r['error']}")
            continue
        start = r.get("start_time_ns")
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(start / 1e9)) if start else "?"
        state = "truncated" if r.get("truncated") else ("damaged" if r.get("damage") else "complete")
        print(f"{when:19}  {str(r.get('label') or '-')[:16]:16}  {r.get('sample_count', 0):>10}  "
              f"{r.get('duration_s', 0.0):>8.2f}s  {state:10}  {r['path']}")
    return EXIT_OK
