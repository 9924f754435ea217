"""Options several subcommands share: timeouts, credentials, the daemon's endpoints, ``--log-level``."""

from __future__ import annotations

import argparse
import math

from piezo_hil.errors import CommandError, PiezoHilError
from piezo_hil.logs import LEVELS
from piezo_hil.service.client import DEFAULT_ENDPOINT

__all__ = ["seconds", "add_auth_args", "credentials_from_args", "add_connection_args", "add_log_level_argument"]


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


def add_connection_args(parser: argparse.ArgumentParser) -> None:
    """``--rig``, ``--connect``, ``--listen``, ``--timeout`` and the credentials of ``send`` / ``status``."""
    parser.add_argument("--rig", default="sim", help="daemon rig: key prefix piezo/<rig>, a name, no wildcard "
                                                     "(default: sim)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint of the daemon, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, for a daemon that connects to this client (the session "
                             "is then a peer; without --listen it is a Zenoh client that opens no port)")
    parser.add_argument("--timeout", type=seconds, default=5.0, metavar="S", help="seconds to wait (default 5)")
    add_auth_args(parser)


def add_log_level_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--log-level {debug,info,warning,error,critical}`` (default ``info``) to ``parser``."""
    parser.add_argument("--log-level", type=str.lower, choices=LEVELS, default="info", metavar="LEVEL",
                        help=f"diagnostics on stderr at this level and above: {', '.join(LEVELS)} (default: info)")
