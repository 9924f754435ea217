"""``piezo-hil analyze RUN.mcap [RUN2.mcap ...]``: the command line of :mod:`piezo_hil.analysis`.

Prints the tables of :mod:`piezo_hil.analysis.tables`, or with ``--json`` one object::

    {"runs": [RUN, ...],            # one entry per file, in the order given
     ...RUN's keys...}              # only with exactly one readable file: its keys at the top too

    RUN = {"path", "rig", "label", "sample_rate_hz", "first_sample", "last_sample",
           "sample_count", "duration_s", "truncated", "damage", "commands", "segments",
           "steps": [STEP, ...], "sines": [SINE, ...], "trajectories": [...],
           "harmonic": [...],       # only when a sweep or a broadband trajectory is present
           "health": {...}}
    or {"path", "error"} for a file that cannot be read

with STEP, SINE, harmonic and health fields as listed in :func:`~piezo_hil.analysis.session.analyze_run`. Numbers
that do not exist (an unsettled step's settling time, a figure that could not be
computed) are ``null``; such a row carries an ``error`` or ``note`` string. Exit status:
0, or 2 if a file could not be read (the others are still analysed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from piezo_hil.analysis.result import AnalysisOptions, RunAnalysis, build_json
from piezo_hil.analysis.session import analyze_files
from piezo_hil.analysis.tables import format_tables
from piezo_hil.errors import ModelError, PiezoHilError, RecordingError

__all__ = ["configure_analyze", "run_analyze"]


def configure_analyze(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil analyze``."""
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN.mcap", help="run files to analyse")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (with 'runs': one entry per file; with one file its "
                             "'steps', 'sines', 'harmonic', 'health' are also at the top level)")
    parser.add_argument("--report", type=Path, metavar="DIR", help="write report.md and PNG plots into DIR")
    parser.add_argument("--step-window-ms", type=float, default=100.0,
                        help="record length of a step from its effect sample (default 100 ms)")
    parser.add_argument("--band", type=float, default=2.0, help="settling band in %% of the step (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (shown only on a terminal)")


def run_analyze(args: argparse.Namespace) -> int:
    """``piezo-hil analyze``: 0 on success, 2 if a file cannot be read (others are still analysed)."""
    try:
        opt = AnalysisOptions(step_window_s=args.step_window_ms / 1e3, band=args.band / 100.0,
                              keep_traces=8 if args.report else 0)
    except ModelError as exc:
        print(f"piezo-hil analyze: error: {exc}", file=sys.stderr)
        return 2
    show = not args.no_progress and sys.stderr.isatty()
    results = analyze_files(args.runs, opt, progress=show)
    code = 0
    for p, r in zip(args.runs, results):
        if isinstance(r, RecordingError):
            print(f"piezo-hil analyze: error: {r}", file=sys.stderr)
            code = 2
        elif r.run.get("truncated"):
            print(f"piezo-hil analyze: warning: {r.run.get('damage')}; analysed the "
                  f"{r.run.get('sample_count')} samples that were read", file=sys.stderr)
    good = [r for r in results if isinstance(r, RunAnalysis)]
    if args.json:
        if good or len(results) > 1:
            print(json.dumps(build_json(results, args.runs), indent=1, allow_nan=False))
    else:
        for i, r in enumerate(good):
            if i:
                print()
            print(format_tables(r))
    if args.report and good:
        try:
            from piezo_hil.analysis.report import write_report

            path = write_report(good, args.report)
        except (OSError, PiezoHilError) as exc:
            print(f"piezo-hil analyze: error: cannot write the report into {args.report}: {exc}", file=sys.stderr)
            return 2
        print(f"report: {path}", file=sys.stderr)
    return code
