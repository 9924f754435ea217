"""``piezo-hil demo``: the command line of :mod:`piezo_hil.apps.demo`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from piezo_hil.apps import demo

__all__ = ["configure_demo", "run_demo"]


def configure_demo(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``piezo-hil demo``."""
    parser.add_argument("--out", type=Path, default=Path("demo_out"),
                        help="folder for the PNG plots and the identified model (default: demo_out)")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    parser.add_argument("--sample-rate", type=float, default=20_000.0, help="loop sample rate, Hz")
    parser.add_argument("--seed", type=int, default=1, help="sensor-noise seed")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo from parsed arguments."""
    if not 1_000 <= args.sample_rate <= 100_000:
        print(f"piezo-hil demo: --sample-rate {args.sample_rate} out of range [1000, 100000] Hz", file=sys.stderr)
        return 2
    result = demo.run_experiments(args.sample_rate, args.seed, None if args.no_plots else args.out)
    if args.json:
        print(json.dumps(result))
    else:
        from piezo_hil.apps.demo_accuracy import format_accuracy

        print(demo.format_table(result))
        print("\n" + format_accuracy(result))
        if "plots" in result:
            print("\nplots: " + ", ".join(result["plots"]))
    return 0
