"""The ``piezo-hil`` command line: one subcommand per module.

Each subcommand lives in its own module, which provides ``configure_<name>(parser)``
and ``run_<name>(args) -> int``; only the invoked module is imported, so
``piezo-hil status`` does not pay for numba or matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

__all__ = ["main", "COMMANDS"]

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("piezo_hil.cli.demo", "reproduce the paper on the simulated cantilever"),
    "serve": ("piezo_hil.cli.serve", "run the lab daemon (fixed-rate loop, Zenoh, MCAP)"),
    "send": ("piezo_hil.cli.client", "send one command to a daemon"),
    "status": ("piezo_hil.cli.client", "print a daemon's status"),
    "runs": ("piezo_hil.cli.runs", "list recorded runs: a runs folder, every rig through Zenoh, or an archive"),
    "archive": ("piezo_hil.cli.archive", "archive every rig's finished runs: fetch, verify, index, confirm"),
    "router": ("piezo_hil.cli.router", "run the lab's Zenoh router, with access control"),
    "rigs": ("piezo_hil.cli.rigs", "list the daemons reachable through a router, with their state"),
    "plant": ("piezo_hil.cli.plant", "serve a simulated plant to a daemon's remote driver"),
    "analyze": ("piezo_hil.cli.analyze", "analyse recorded runs"),
    "calibrate": ("piezo_hil.cli.calibrate", "identify both compensators through a running daemon"),
    "learn": ("piezo_hil.cli.learn", "learn the feed-forward of a repeated motion and store it with the model"),
    "web": ("piezo_hil.cli.web", "serve the lab console (live scope, controls, status) as a web page"),
    "bench": ("piezo_hil.cli.bench", "benchmarks with baselines measured in the same run"),
}


def _parser(selected: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="piezo-hil",
        description="piezo-hil: PI-inverse and input-shaping compensation of a piezocantilever, "
        "as a fixed-rate lab daemon with Zenoh telemetry and MCAP recording.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            getattr(importlib.import_module(module), f"configure_{name}")(p)
    return parser


def _version() -> str:
    from piezo_hil import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``piezo-hil`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    if selected not in COMMANDS:
        selected = None
    parser = _parser(selected)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "log_level", None) is not None:  # serve, plant, router: the only place logging is configured
        from piezo_hil.logs import configure_logging

        configure_logging(args.log_level)
    from piezo_hil.errors import PiezoHilError

    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(getattr(module, f"run_{args.command}")(args) or 0)
    except PiezoHilError as err:  # a domain error no subcommand caught: a message, not a traceback
        print(f"piezo-hil {args.command}: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `piezo-hil status | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
