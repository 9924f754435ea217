"""The cost of a ``shaper`` command on each thread, beside one block of the chain (issue 9).

The caller's thread designs the shaper and builds its stage (``ControlLoop._prepare``); the
loop thread only takes the history over (an in-place copy of the ring) and swaps the stage
in (the ``shaper`` handler in :mod:`piezo_hil.loop.handlers`). This times both for every
registry shaper at the edges of the design band (a quarter, 1 and 4 times the model's
omega_n), the first design (the EI family solves its design then, cached after) and the best
of repeats, against one armed 20-sample block through the fused chain, and prints the
largest ring a command can allocate.

Usage::

    .venv/bin/python tools/bench_shaper_switch.py [--repeats 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.sim import create as create_sim  # noqa: E402
from piezo_hil import telemetry as T  # noqa: E402
from piezo_hil.stages.chain import compensate_block  # noqa: E402
from piezo_hil.edges.commands import parse_command  # noqa: E402
from piezo_hil.edges.config import config_from_dict  # noqa: E402
from piezo_hil.loop import ControlLoop  # noqa: E402
from piezo_hil.edges.modelfile import load_model  # noqa: E402
from piezo_hil.numerics.shaping import SHAPERS  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _best_us(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    model = load_model(ROOT / "configs" / "model_sim.json")
    loop = ControlLoop(config_from_dict({"pacing": {"enabled": False}}), create_sim({}), model)
    limits = loop.command_limits
    n = loop.config.block_size
    wn = float(model.dynamics.omega_n)
    rows = []
    for name in SHAPERS:
        for ratio in (0.25, 1.0, 4.0):
            omega = min(max(wn * ratio, limits.shaper_omega_n_rad_s[0]), limits.shaper_omega_n_rad_s[1])
            cmd = parse_command(json.dumps({"type": "shaper", "name": name, "omega_n_rad_s": omega}), limits)
            t0 = time.perf_counter()
            stage = loop._prepare(cmd)
            first_us = (time.perf_counter() - t0) * 1e6
            prepare_us = _best_us(lambda: loop._prepare(cmd), args.repeats)
            current = loop._shaper_stage
            swap_us = _best_us(lambda: stage.take_history(current), args.repeats * 10)
            rows.append({"shaper": name, "omega_ratio": ratio, "delay_samples": int(stage.delays[-1]),
                         "prepare_first_us": first_us, "prepare_us": prepare_us, "loop_thread_us": swap_us})
    # baseline: one armed block through the fused chain, as the loop computes it
    ref, shaped, volt, flags = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.uint8)
    comp = loop._comp.compensator()
    k = [0]

    def block():
        compensate_block(loop._refgen, loop._shaper_stage, comp, loop._limiter, loop._tracker, k[0],
                         T.FLAG_ARMED, ref, shaped, volt, flags, loop._scratch)
        k[0] += n

    block()
    block_us = _best_us(block, args.repeats * 10)
    result = {"history_samples": loop._shaper_stage.history, "history_bytes": loop._shaper_stage.history * 8,
              "max_shaper_delay_ms": limits.max_shaper_delay_s * 1e3, "block_us": block_us, "rows": rows}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"ring per stage: {result['history_samples']} samples ({result['history_bytes']} B), "
          f"max shaper delay {result['max_shaper_delay_ms']:.2f} ms; one armed {n}-sample block: {block_us:.2f} us")
    print(f"{'shaper':>9} {'ratio':>5} {'delay':>6} {'prepare first':>14} {'prepare best':>13} {'loop thread':>12}")
    for r in rows:
        print(f"{r['shaper']:>9} {r['omega_ratio']:>5g} {r['delay_samples']:>6d} {r['prepare_first_us']:>11.0f} us "
              f"{r['prepare_us']:>10.0f} us {r['loop_thread_us']:>9.2f} us")
    worst = max(r["loop_thread_us"] for r in rows)
    print(f"worst loop-thread cost {worst:.2f} us = {worst / block_us:.2f} blocks of chain work "
          f"(the block period is {n / loop.config.sample_rate_hz * 1e6:.0f} us)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
