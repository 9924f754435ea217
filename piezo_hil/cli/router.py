"""``piezo-hil router``: the command line of the lab router (:mod:`piezo_hil.service.router`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from piezo_hil.cli.options import add_log_level_argument
from piezo_hil.edges.routerconfig import DEFAULT_ROUTER_LISTEN
from piezo_hil.errors import PiezoHilError

__all__ = ["configure_router", "run_router"]


def configure_router(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil router``."""
    parser.add_argument("--config", metavar="FILE", type=Path, default=None,
                        help="router config: a piezo-hil TOML ([zenoh], [security], e.g. configs/router.toml) or "
                             "a zenohd JSON5 file (.json5, .json)")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help=f"Zenoh endpoint to listen on (repeatable; replaces the config's; default "
                             f"{DEFAULT_ROUTER_LISTEN})")
    parser.add_argument("--check-config", action="store_true",
                        help="validate the config (and its dictionary file) and exit: 0 valid, 1 not")
    parser.add_argument("--print-zenohd", action="store_true",
                        help="print the equivalent zenohd config (JSON5) of a piezo-hil TOML and exit")
    add_log_level_argument(parser)


def run_router(args: argparse.Namespace) -> int:
    """Route until SIGINT / SIGTERM; 0 on a clean stop, 2 for a bad config (1 with --check-config), 1 otherwise."""
    from piezo_hil.service.router import JSON5_SUFFIXES, Router, load_router, zenohd_text

    bad = 1 if args.check_config else 2
    try:
        if args.print_zenohd:
            from piezo_hil.edges.routerconfig import load_router_config, router_config_from_dict

            if args.config is not None and args.config.suffix.lower() in JSON5_SUFFIXES:
                print("piezo-hil router: --print-zenohd takes a piezo-hil TOML config (this one is zenohd's "
                      "already)", file=sys.stderr)
                return 2
            config = (load_router_config(args.config, args.listen) if args.config is not None
                      else router_config_from_dict({}, listen=args.listen))
            print(zenohd_text(config, str(args.config or "")), end="")
            return 0
        conf, listen, rules = load_router(args.config, args.listen)
    except PiezoHilError as err:
        print(f"piezo-hil router: {err}", file=sys.stderr)
        return bad
    if args.check_config:
        print(f"piezo-hil router: config {args.config or '(defaults)'} is valid: listen {', '.join(listen)}; {rules}")
        return 0
    return Router(conf, listen, rules).serve()
