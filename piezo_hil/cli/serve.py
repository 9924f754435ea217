"""``piezo-hil serve``: the command line of the lab daemon (:mod:`piezo_hil.service.daemon`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from piezo_hil.cli.options import add_log_level_argument
from piezo_hil.edges.config import DEFAULT_CONFIG
from piezo_hil.edges.config import load_config
from piezo_hil.errors import PiezoHilError
from piezo_hil.service.daemon import Daemon

__all__ = ["configure_serve", "run_serve"]


def configure_serve(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil serve``."""
    parser.add_argument("--config", metavar="FILE", type=Path, default=None,
                        help=f"daemon config (TOML); default: the simulated cantilever, {DEFAULT_CONFIG}")
    parser.add_argument("--rig", metavar="NAME", help="rig name: Zenoh key prefix piezo/<NAME>")
    parser.add_argument("--runs", metavar="DIR", type=Path, help="folder for the run files (MCAP)")
    parser.add_argument("--no-pace", action="store_true", help="run as fast as possible (no software clock)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to connect to, e.g. a zenohd router (repeatable)")
    add_log_level_argument(parser)


def run_serve(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT / SIGTERM; 0 on a clean stop, 2 for a bad config, 1 otherwise."""
    overrides: dict[str, Any] = {
        "rig": args.rig,
        "runs_dir": None if args.runs is None else str(args.runs),
        "zenoh.listen": args.listen,
        "zenoh.connect": args.connect,
    }
    if args.no_pace:
        overrides["pacing.enabled"] = False
    try:
        config = load_config(args.config, overrides)
        from piezo_hil.service.realtime import set_realtime_priority

        # before any thread or session exists, so all of them inherit it; not for a flat-out
        # (unpaced) loop, which would take a CPU from everything else at real-time priority
        warning = set_realtime_priority(config.pacing.realtime_priority if config.pacing.enabled else 0)
        if warning:
            print(f"piezo-hil serve: pacing.realtime_priority: {warning}", file=sys.stderr, flush=True)
        daemon = Daemon.from_config(config)
    except PiezoHilError as err:
        print(f"piezo-hil serve: {err}", file=sys.stderr)
        return 2
    return daemon.serve()
