"""``piezo-hil rigs``: every daemon reachable through a router (or given endpoints), with its state.

Exit status: 0 (even when no rig is found: an empty lab is an answer), 2 nothing reachable
at ``--connect`` or a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys

from piezo_hil.cli.options import add_auth_args, credentials_from_args, seconds
from piezo_hil.errors import CommandError, PiezoHilError
from piezo_hil.service.client import DEFAULT_ENDPOINT, Client, DaemonUnreachable

__all__ = ["configure_rigs", "run_rigs", "rig_rows"]


def configure_rigs(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil rigs``."""
    parser.description = ("List every daemon reachable through the router (its liveliness token "
                          "piezo/<rig>/alive) with its state from its status publications.")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"the router's Zenoh endpoint, repeatable (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--timeout", type=seconds, default=2.0, metavar="S",
                        help="seconds to wait for the tokens and a status of each rig (default 2)")
    parser.add_argument("--json", action="store_true", help="print a JSON list: rig and its last status")
    add_auth_args(parser)


def rig_rows(found: list[dict]) -> list[list[str]]:
    """Table rows (rig, state, sample, lost samples, run) of :meth:`Client.rigs` results."""
    rows = []
    for entry in found:
        s = entry.get("status") or {}
        loop = s.get("loop") or {}
        run = s.get("run") or {}
        state = s.get("state", "?") + (" (ramping)" if s.get("ramping") else "")
        if s.get("fault"):
            state += f" ({s['fault'].get('kind', '?')})"
        rows.append([entry["rig"], state, str(s.get("sample", "?")), str(loop.get("lost_samples", "?")),
                     str(run.get("path") or "-") if isinstance(run, dict) else str(run)])
    return rows


def run_rigs(args: argparse.Namespace) -> int:
    """Print one line per rig (or JSON)."""
    from piezo_hil.formatting import text_table

    connect = args.connect or [DEFAULT_ENDPOINT]
    try:
        user, password = credentials_from_args(args)
        client = Client("sim", connect, user=user, password=password)
    except DaemonUnreachable as exc:
        from piezo_hil.service.zenoh_session import tcp_listeners

        why = str(exc) if tcp_listeners(connect) else "nothing listens there: is `piezo-hil router` running?"
        print(f"piezo-hil rigs: cannot reach {', '.join(connect)}: {why}", file=sys.stderr)
        return 2
    except (CommandError, PiezoHilError) as exc:
        print(f"piezo-hil rigs: {exc}", file=sys.stderr)
        return 2
    with client as c:
        found = c.rigs(args.timeout)
    if args.json:
        print(json.dumps(found, indent=2))
    elif not found:
        print(f"no rig alive behind {', '.join(connect)}")
    else:
        print(text_table(["rig", "state", "sample", "lost", "run"], rig_rows(found), right_align=False))
    return 0
