"""``piezo-hil archive --dir DIR``: the lab's run archive (:mod:`piezo_hil.apps.archive`)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

from piezo_hil.cli.options import add_auth_args, add_log_level_argument, credentials_from_args, seconds
from piezo_hil.service.client import DEFAULT_ENDPOINT

__all__ = ["configure_archive", "run_archive", "lab_session", "add_lab_args"]


def add_lab_args(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen``, ``--timeout`` and the credentials of a lab-wide client."""
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint: the lab's router, or one rig (repeatable; default {DEFAULT_ENDPOINT})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, for rigs that connect to this process (a peer then)")
    parser.add_argument("--timeout", type=seconds, default=10.0, metavar="S",
                        help="seconds to wait for each reply (default 10)")
    add_auth_args(parser)


def lab_session(args: argparse.Namespace):
    """A :class:`~piezo_hil.service.client.Client` of the options of :func:`add_lab_args`; its
    ``session`` reaches every rig behind the endpoint (the client's own rig is not used)."""
    from piezo_hil.errors import CommandError
    from piezo_hil.service.client import Client, DaemonUnreachable

    user, password = credentials_from_args(args)
    connect = args.connect or ([] if args.listen else [DEFAULT_ENDPOINT])
    try:
        return Client("lab", connect, args.listen, user=user, password=password)
    except DaemonUnreachable as err:
        if "accepts connections" in str(err) or "authentication" in str(err):
            raise
        raise CommandError(f"nothing reachable at {connect}: start the lab's router (or a rig) there, or give "
                           "--connect ENDPOINT") from None


def configure_archive(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil archive``."""
    parser.description = ("Fetch every rig's finished runs through Zenoh, verify them (size, CRC of each chunk), "
                          "store them in DIR/<rig>/, index them in DIR/index.sqlite and confirm them to the rig "
                          "(only confirmed runs are pruned by a rig's retention). See docs/archive.md.")
    parser.add_argument("--dir", required=True, type=Path, metavar="DIR", help="the archive folder")
    add_lab_args(parser)
    parser.add_argument("--rig", action="append", metavar="NAME", help="only this rig (repeatable; default: every "
                                                                      "rig whose liveliness token is reachable)")
    parser.add_argument("--once", action="store_true", help="one pass, then exit (default: a pass every --interval)")
    parser.add_argument("--interval", type=seconds, default=60.0, metavar="S", help="seconds between passes (60)")
    parser.add_argument("--chunk-bytes", type=int, default=1 << 20, metavar="N",
                        help="bytes per fetch query (default 1 MiB; at most the rigs' [runs] max_chunk_bytes)")
    parser.add_argument("--name", metavar="TEXT", help="this archive's name in the rigs' confirmations "
                                                       "(default host:DIR)")
    parser.add_argument("--json", action="store_true", help="print one JSON line per run handled")
    parser.add_argument("--nice", type=int, default=10, choices=range(0, 20), metavar="N",
                        help="lower this process's CPU priority by N (0 to 19, default 10): the analysis of each "
                             "run is CPU-bound, and a rig's loop on the same machine must come first")
    add_log_level_argument(parser)


def run_archive(args: argparse.Namespace) -> int:
    """One pass (``--once``: exit 1 if a run failed) or passes until SIGINT / SIGTERM (exit 0)."""
    from piezo_hil.apps.archive import Archiver

    if not 4096 <= args.chunk_bytes <= 16 << 20:
        print(f"piezo-hil archive: --chunk-bytes {args.chunk_bytes} outside [4096, {16 << 20}]", file=sys.stderr)
        return 2
    if args.nice:
        os.nice(args.nice)
    with lab_session(args) as client:
        archiver = Archiver(client.session, args.dir, name=args.name, chunk_bytes=args.chunk_bytes,
                            timeout=args.timeout, rigs=args.rig)
        stop = threading.Event()
        failed = False
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
        try:
            while True:
                reports = archiver.run_pass()
                for r in reports:
                    failed = failed or r.get("action") == "error"
                    print(json.dumps(r) if args.json else _line(r), flush=True)
                if args.once and not reports:
                    print("piezo-hil archive: nothing new to archive", file=sys.stderr)
                if args.once or stop.wait(args.interval):
                    break
        finally:
            archiver.close()
    return 1 if args.once and failed else 0


def _line(r: dict) -> str:
    if r.get("action") == "error":
        return f"error     {r.get('rig')} {r.get('name') or ''}: {r.get('error')}"
    if r.get("action") == "confirmed":
        return f"confirmed {r['rig']} {r['name']} ({r['bytes']} bytes, already stored)"
    return (f"archived  {r['rig']} {r['name']}: {r['bytes']} bytes, {r['chunks']} MCAP chunks verified, "
            f"{r['steps']} steps indexed, {r['seconds']:.2f} s (fetch {r['fetch_s']:.2f} s, {r['retries']} "
            f"chunks fetched again)")
