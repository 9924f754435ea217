"""``piezo-hil runs``: recorded runs from a runs folder, from every rig through Zenoh, or from an archive.

- ``--runs DIR`` (the default, ``./runs``): the run files of one folder (the rig's own disk);
- ``--connect ENDPOINT``: every rig reachable there (the lab's router, or one rig), live,
  as each daemon lists them on ``piezo/<rig>/runs``;
- ``--dir DIR``: an archive's index (``piezo-hil archive --dir DIR``), with each run's
  steps and their figures.

``--where EXPR`` filters with one SQL expression over the index's columns
(:data:`~piezo_hil.apps.archive.index.VIEW_COLUMNS`; live listings have the run columns
only), e.g. ``--where "shaper = 'zvd' AND overshoot_percent > 1"``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from piezo_hil.cli.archive import add_lab_args, lab_session

__all__ = ["configure_runs", "run_runs"]

EXIT_OK, EXIT_USAGE = 0, 2


def configure_runs(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil runs``."""
    parser.description = ("List recorded runs: of a runs folder (--runs, default ./runs), of every rig through "
                          "Zenoh (--connect ROUTER), or of an archive's index (--dir ARCHIVE).")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--runs", metavar="DIR", help="runs folder (default: ./runs)")
    source.add_argument("--dir", metavar="DIR", help="an archive folder (its index.sqlite)")
    add_lab_args(parser)
    parser.add_argument("--where", metavar="EXPR",
                        help="one SQL expression over the index's columns, e.g. \"rig = 'rig2' AND shaper = 'zvd' "
                             "AND overshoot_percent > 1 AND start_time >= datetime('now', '-1 month')\"")
    parser.add_argument("--json", action="store_true", help="print the rows as a JSON list")


def run_runs(args: argparse.Namespace) -> int:
    """Print one line per run (per matching step with ``--dir``); 2 on a bad ``--where`` or source."""
    if args.connect or args.listen:
        if args.runs or args.dir:
            print("piezo-hil runs: --connect/--listen list the rigs live; --runs and --dir list folders",
                  file=sys.stderr)
            return EXIT_USAGE
        return _print(_live(args), args, live=True)
    if args.dir:
        from piezo_hil.apps.archive.index import INDEX_NAME, query

        return _print(query(f"{args.dir}/{INDEX_NAME}", args.where), args, live=False)
    return _folder(args)


def _live(args: argparse.Namespace) -> list[dict[str, Any]]:
    from piezo_hil.apps.archive.index import memory_index, query, utc_text
    from piezo_hil.service.runs_client import find_rigs, list_all_runs, list_runs

    with lab_session(args) as client:
        listed = list_all_runs(client.session, timeout=args.timeout)
        for rig in find_rigs(client.session, timeout=min(args.timeout, 5.0)):
            if rig not in listed:  # a rig that missed the wildcard query: ask it by name
                listed[rig] = list_runs(client.session, rig, timeout=args.timeout)
    rows = []
    for rig, runs in listed.items():
        for r in runs:
            s = r.get("summary") or {}
            mark = r.get("archived") or {}
            rows.append({"rig": rig, "name": r["name"], "label": r.get("label"),
                         "start_time": utc_text(r.get("start_time_ns")), "start_time_ns": r.get("start_time_ns"),
                         "end_time_ns": r.get("end_time_ns"), "duration_s": s.get("duration_s"),
                         "sample_rate_hz": s.get("sample_rate_hz"), "sample_count": s.get("sample_count"),
                         "bytes": r.get("bytes"), "crc32": mark.get("crc32"), "truncated": r.get("truncated"),
                         "damage": s.get("damage"), "archived_time": utc_text(mark.get("time_ns")),
                         "path": None if r.get("finished") else "(being written)"})
    index = memory_index(rows)
    try:
        return query(index, args.where)
    finally:
        index.close()


def _print(rows: list[dict[str, Any]], args: argparse.Namespace, live: bool) -> int:
    if args.json:
        print(json.dumps(rows, indent=1))
        return EXIT_OK
    if not rows:
        print("no runs" + (f" where {args.where}" if args.where else ""))
        return EXIT_OK
    print(f"{'rig':12}  {'start (UTC)':19}  {'label':16}  {'duration':>9}  {'bytes':>11}  "
          + (f"{'state':10}  " if live else f"{'step':>4}  {'shaper':7}  {'overshoot':>9}  {'settling':>10}  ")
          + "name")
    for r in rows:
        dur = r.get("duration_s")
        head = (f"{r['rig'][:12]:12}  {r.get('start_time') or '?':19}  {str(r.get('label') or '-')[:16]:16}  "
                f"{'?' if dur is None else f'{dur:.2f}s':>9}  {r.get('bytes') or 0:>11}  ")
        if live:
            state = "writing" if r.get("path") else ("archived" if r.get("archived_time") else "finished")
            print(f"{head}{state:10}  {r['name']}")
        else:
            step = "-" if r.get("step") is None else str(r["step"])
            over, settle = r.get("overshoot_percent"), r.get("settling_time_ms")
            print(f"{head}{step:>4}  {str(r.get('shaper') or '-')[:7]:7}  "
                  f"{'-' if over is None else f'{over:.2f}%':>9}  {'-' if settle is None else f'{settle:.2f}ms':>10}  "
                  f"{r['name']}")
    return EXIT_OK


def _folder(args: argparse.Namespace) -> int:
    """The run files of a folder: start time, label, samples, duration, state, file."""
    from piezo_hil.edges.runfile import list_runs

    folder = args.runs or "runs"
    if args.where:
        print("piezo-hil runs: --where filters an archive (--dir) or live listings (--connect)", file=sys.stderr)
        return EXIT_USAGE
    runs = list_runs(folder)
    if args.json:
        print(json.dumps(runs, indent=2, default=str))
        return EXIT_OK
    if not runs:
        print(f"no runs in {folder}")
        return EXIT_OK
    print(f"{'start (UTC)':19}  {'label':16}  {'samples':>10}  {'duration':>9}  {'state':10}  file")
    for r in runs:
        if "error" in r:
            print(f"{'?':19}  {'?':16}  {'?':>10}  {'?':>9}  {'unreadable':10}  {r['path']}: {r['error']}")
            continue
        start = r.get("start_time_ns")
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(start / 1e9)) if start else "?"
        state = "truncated" if r.get("truncated") else ("damaged" if r.get("damage") else "complete")
        print(f"{when:19}  {str(r.get('label') or '-')[:16]:16}  {r.get('sample_count', 0):>10}  "
              f"{r.get('duration_s', 0.0):>8.2f}s  {state:10}  {r['path']}")
    return EXIT_OK
