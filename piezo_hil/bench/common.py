"""What the parts of the benchmark share: part names, targets, the experiment program, timing helpers."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable

import numpy as np

PARTS = ("stages", "shapers", "loop", "throughput", "latency", "recording", "analysis", "startup", "lab", "console")
"""Part names accepted by ``--only``, in the order they run."""

TARGETS = {
    "chain_ns": 25.0,
    "plant_ns": 40.0,
    "full_chain_ns": 60.0,  # issue 11: the chain with the new stages, one block
    "loop_p99_margin_us": 100.0,
    "lost_samples": 0,
    "throughput_samples_per_s": 1_000_000.0,
    "command_p99_ms": 3.0,
    "analysis_s_per_hour": 30.0,
    "analysis_rss_growth": 0.10,
    "startup_s": 3.0,
    "lab_command_p99_ms": 5.0,
    "lab_completeness": 1.0,
    "lab_restart_lost_samples": 0,
    "console_cpu_percent": 15.0,
    "console_latency_p99_ms": 150.0,
    "console_frames_per_s": 20.0,
    "robust_design_s": 1.0,
}
"""The targets of issue 5 (analysis memory: at most 10 % more for a run 3 times longer), issue 11's full chain,
issue 13's console (CPU % of one core, sample-to-screen p99, frames a second) and issue 14 (``lab_*``: through
the router), issue 12 (designing ``robust``)."""

RAW_FLOAT32_BYTES_PER_SAMPLE = 4 * 4 + 1
"""Raw size of one sample: four float32 signals and one uint8 of flags (bytes)."""

_LATENESS_BIN_US = 10.0  # the loop's histogram resolution (piezo_hil.loop.LATENESS_BIN_US)
_LATENESS_BINS = 10_000

# An experiment program for generated runs: (command, samples it should last at 20 kHz).
_PROGRAM: tuple[tuple[dict[str, Any], int], ...] = (
    ({"type": "step", "target_um": 5.0}, 4000),
    ({"type": "step", "target_um": -5.0}, 4000),
    ({"type": "sine", "amplitude_um": 5.0, "frequency_hz": 20.0, "offset_um": 0.0, "cycles": 10}, 10400),
    ({"type": "step", "target_um": 0.0}, 4000),
    ({"type": "sine", "amplitude_um": 2.0, "frequency_hz": 200.0, "offset_um": 1.0, "cycles": 40}, 4400),
    ({"type": "shaper", "name": "none"}, 0),
    ({"type": "step", "target_um": 8.0}, 4000),
    ({"type": "step", "target_um": 0.0}, 4000),
    ({"type": "shaper", "name": "zvd"}, 0),
)


def _log(msg: str) -> None:
    print(f"piezo-hil bench: {msg}", file=sys.stderr, flush=True)


def _best(fn: Callable[[], None], repeats: int) -> float:
    """Shortest of ``repeats`` timings of ``fn()`` (s): the least disturbed one."""
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _pct(values, qs=(50, 99)) -> dict[str, float | None]:
    if len(values) == 0:
        return {f"p{q:g}".replace(".", ""): None for q in qs}
    a = np.asarray(values, dtype=float)
    return {f"p{q:g}".replace(".", ""): float(np.percentile(a, q)) for q in qs}


def _config():
    from piezo_hil.edges.config import load_config

    return load_config()
