"""``piezo-hil plant``: the command line of the plant server (:mod:`piezo_hil.service.plant`)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from piezo_hil.cli.options import add_log_level_argument
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ConfigError
from piezo_hil.logs import SERVICE
from piezo_hil.service.blockproto import DEFAULT_PLANT_ENDPOINT, plant_key
from piezo_hil.service.plant import PlantServer, load_plant_options

__all__ = ["configure_plant", "run_plant"]

log = logging.getLogger(SERVICE)


def configure_plant(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil plant``."""
    parser.add_argument("--rig", default="sim", help="key prefix piezo/<rig>/plant (default: sim)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint to listen on, repeatable (default {DEFAULT_PLANT_ENDPOINT} "
                             "unless --connect is given)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML options of the hosted driver (sim: e.g. configs/sim_cantilever.toml)")
    parser.add_argument("--driver", default="sim", help="hosted driver, by entry-point name (default: sim)")
    parser.add_argument("--max-gap-ms", type=float, default=1000.0,
                        help="longest run of missing samples bridged by holding the last voltage (ms)")
    add_log_level_argument(parser)
    parser.add_argument("--rt-priority", type=int, default=0, choices=range(0, 100), metavar="N",
                        help="run under SCHED_FIFO at priority N (1-99; default 0: normal scheduling), "
                             "like the daemon's pacing.realtime_priority")


def run_plant(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM; exit 0, or 2 on a configuration error."""
    from piezo_hil.service.zenoh_session import open_session

    if args.driver == "remote":
        print("piezo-hil plant: --driver remote would serve the plant to itself; use sim, dspace, ...",
              file=sys.stderr)
        return 2
    try:
        driver = load_driver(args.driver, load_plant_options(args.config))
    except ConfigError as exc:
        print(f"piezo-hil plant: {exc}", file=sys.stderr)
        return 2
    listen = args.listen or ([] if args.connect else [DEFAULT_PLANT_ENDPOINT])
    from piezo_hil.service.realtime import set_realtime_priority

    warning = set_realtime_priority(args.rt_priority)  # before the session's threads start
    if warning:
        print(f"piezo-hil plant: --rt-priority: {warning}", file=sys.stderr, flush=True)
    try:
        session = open_session(listen or None, args.connect or None)
    except Exception as exc:
        print(f"piezo-hil plant: cannot open a Zenoh session (listen={listen}, connect={args.connect}): {exc}",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        server = PlantServer(driver, session, args.rig, max_gap_s=args.max_gap_ms / 1000.0)
    except ConfigError as exc:
        session.close()
        print(f"piezo-hil plant: --max-gap-ms {args.max_gap_ms:g}: {exc}", file=sys.stderr)
        return 2
    server.start()
    log.info("serving driver %r on %s (listen=%s, connect=%s)", driver.name, plant_key(args.rig, "*"), listen,
             args.connect or [])
    try:
        while not stop.wait(0.5):
            pass
    finally:
        server.stop()
        session.close()
    log.info("stopped after %d blocks", server.stats["blocks"])
    return 0
