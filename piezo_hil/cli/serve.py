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

__all__ = ["configure_serve", "run_serve", "check_config"]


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
    parser.add_argument("--check-config", action="store_true",
                        help="validate the config, its model file, driver options and security files, then exit "
                             "without starting: 0 valid, 1 not (one line saying why)")
    add_log_level_argument(parser)


def check_config(config) -> str:
    """What ``serve --check-config`` checks beyond the config itself: the model file, the driver's
    options (the driver is created, never opened), the security files and the Zenoh settings.
    Returns the summary line; raises :class:`~piezo_hil.errors.PiezoHilError` on the first problem."""
    from piezo_hil.service.security import session_options
    from piezo_hil.service.zenoh_session import session_config

    daemon = Daemon.from_config(config)  # loads the model, creates the driver, reads the security files
    z = config.zenoh
    session_config(z.listen or None, z.connect or None, z.mode, session_options(config) or None)
    del daemon
    where = "; ".join(p for p in (f"listen {', '.join(z.listen)}" if z.listen else "",
                                  f"connect {', '.join(z.connect)}" if z.connect else "") if p) or "no endpoints"
    return (f"rig {config.rig}, driver {config.driver.name} at {config.sample_rate_hz:g} Hz, model {config.model}, "
            f"{where}, security {'on' if config.security.enabled else 'off'}; runs in {config.runs_dir}")


def run_serve(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT / SIGTERM; 0 on a clean stop, 2 for a bad config, 1 otherwise
    (``--check-config``: 0 valid, 1 not)."""
    overrides: dict[str, Any] = {
        "rig": args.rig,
        "runs_dir": None if args.runs is None else str(args.runs),
        "zenoh.listen": args.listen,
        "zenoh.connect": args.connect,
    }
    if args.no_pace:
        overrides["pacing.enabled"] = False
    if args.check_config:
        try:
            summary = check_config(load_config(args.config, overrides))
        except PiezoHilError as err:
            print(f"piezo-hil serve: {' '.join(str(err).split())}", file=sys.stderr)
            return 1
        print(f"piezo-hil serve: config {args.config or DEFAULT_CONFIG} is valid: {summary}")
        return 0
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
