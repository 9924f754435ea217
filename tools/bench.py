"""Run the benchmarks: the same code as ``piezo-hil bench`` (see :mod:`piezo_hil.bench`).

::

    python tools/bench.py                    # every part, the loop part for 60 s
    python tools/bench.py --only stages --json
"""

from __future__ import annotations

import argparse
import sys

from piezo_hil.cli.bench import configure_bench
from piezo_hil.cli.bench import run_bench


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/bench.py", description=__doc__.splitlines()[0])
    configure_bench(parser)
    return run_bench(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
