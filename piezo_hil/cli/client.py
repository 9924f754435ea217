"""``piezo-hil send / status``: the shell's side of :class:`~piezo_hil.service.client.Client`.

Exit status: 0 accepted (or printed), 1 refused by the daemon, 2 no daemon answered or a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Sequence
from typing import Any

from piezo_hil.cli.options import add_connection_args, credentials_from_args
from piezo_hil.edges import strictjson
from piezo_hil.errors import CommandError, PiezoHilError
from piezo_hil.service.client import DEFAULT_ENDPOINT, Client, DaemonUnreachable
from piezo_hil.service.zenoh_session import key

__all__ = ["parse_fields", "configure_send", "run_send", "configure_status", "run_status"]

EXIT_OK, EXIT_REFUSED, EXIT_NO_DAEMON = 0, 1, 2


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
    add_connection_args(parser)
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
    add_connection_args(parser)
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
