"""``piezo-hil web``: the lab console in the browser (:mod:`piezo_hil.apps.web`).

A separate process: it joins Zenoh as a client, like ``piezo-hil send``, and serves one page
(live scope, controls, status). The daemon's loop never waits for it.
"""

from __future__ import annotations

import argparse
import sys

from piezo_hil.cli.options import add_auth_args, add_log_level_argument, credentials_from_args
from piezo_hil.edges.rig import rig_problem
from piezo_hil.errors import CommandError
from piezo_hil.service.client import DEFAULT_ENDPOINT

__all__ = ["configure_web", "run_web", "host_port"]

DEFAULT_LISTEN = "127.0.0.1:8080"


def host_port(text: str) -> tuple[str, int]:
    """``argparse`` type of ``--listen``: ``HOST:PORT`` (``[::1]:8080`` for IPv6), port 1..65535."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT with a port in 1..65535, "
                                         f"e.g. {DEFAULT_LISTEN}")
    return host.strip("[]"), int(port)


def configure_web(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil web``."""
    parser.description = ("Serve the lab console (live scope, controls, status) of a rig, or of every rig "
                          "in reach with --all, as a web page. It joins Zenoh as a client, like `send`.")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--rig", default=None, metavar="NAME", help="the rig (key prefix piezo/<NAME>; default sim)")
    which.add_argument("--all", action="store_true",
                       help="list the rigs found by their liveliness tokens, each with its own page")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint of the daemon or router, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--listen", type=host_port, default=host_port(DEFAULT_LISTEN), metavar="HOST:PORT",
                        help=f"where the page is served (default {DEFAULT_LISTEN}: this machine only)")
    parser.add_argument("--allow-origin", action="append", default=[], metavar="HOST",
                        help="a further host name the page may be reached by (the page's own origin is "
                             "always allowed for addresses, localhost and this machine's name)")
    add_auth_args(parser)
    add_log_level_argument(parser)


def run_web(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; 0 then, 2 for a usage error."""
    from piezo_hil.apps.web.server import ConsoleOptions, serve_console

    rig = args.rig or "sim"
    problem = rig_problem(rig)
    if problem is not None:
        print(f"piezo-hil web: --rig: {problem}", file=sys.stderr)
        return 2
    try:
        user, password = credentials_from_args(args)
    except CommandError as exc:
        print(f"piezo-hil web: {exc}", file=sys.stderr)
        return 2
    host, port = args.listen
    options = ConsoleOptions(rigs=[] if args.all else [rig], connect=args.connect or [DEFAULT_ENDPOINT],
                             host=host, port=port, all_rigs=args.all, user=user, password=password,
                             allow_origins=list(args.allow_origin))
    try:
        return serve_console(options)
    except OSError as exc:  # the port is taken, the address is not this machine's
        print(f"piezo-hil web: cannot listen on {host}:{port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
