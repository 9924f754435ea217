"""``piezo-hil bench``: the command line of :mod:`piezo_hil.bench` (see its docstring for the parts)."""

from __future__ import annotations

import argparse
import json
import sys

from piezo_hil.bench import PARTS, format_table, run_parts, table_rows

__all__ = ["configure_bench", "run_bench"]


def configure_bench(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil bench``."""
    parser.add_argument("--only", choices=PARTS, action="append", metavar="NAME",
                        help=f"run only this part (repeatable): {', '.join(PARTS)}")
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="length of the loop part's real-time run (s; default 60)")
    parser.add_argument("--hours", type=float, default=None,
                        help="analysis: length of the long generated run in hours (default 0.15 h = 9 min, "
                             "extrapolated to an hour); 1 analyses a full hour")
    parser.add_argument("--commands", type=int, default=400, help="latency: commands sent (default 400)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (the table goes to stderr)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder (runs, daemon logs)")


def run_bench(args: argparse.Namespace) -> int:
    """Run the selected parts; print the table (and JSON). 0 when every target is met, 1 otherwise."""
    parts = list(dict.fromkeys(args.only or PARTS))
    if not args.seconds > 0:
        print(f"piezo-hil bench: --seconds {args.seconds} must be > 0", file=sys.stderr)
        return 2
    if not args.commands >= 1:
        print(f"piezo-hil bench: --commands {args.commands} must be >= 1", file=sys.stderr)
        return 2
    long_s = 540.0 if args.hours is None else float(args.hours) * 3600.0
    if not long_s >= 3.0:
        print(f"piezo-hil bench: --hours {args.hours} must be at least 3 s of run", file=sys.stderr)
        return 2
    result, failed = run_parts(parts, seconds=args.seconds, long_s=long_s, commands=args.commands, keep=args.keep)
    table = format_table(result)
    if args.json:
        print(table, file=sys.stderr)
        print(json.dumps(result, indent=2, default=float))
    else:
        print(table)
        for part, err in result.get("errors", {}).items():
            print(f"{part}: {err}")
    verdicts = [row[-1] for row in table_rows(result)]
    return 1 if failed or "FAIL" in verdicts else 0
