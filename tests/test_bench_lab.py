"""The ``lab`` part of ``piezo-hil bench``: its sample accounting and its table rows (the part itself
runs daemons for a minute: ``piezo-hil bench --only lab``, figures in docs/lab.md)."""

from __future__ import annotations

import numpy as np

from piezo_hil.bench.lab import SampleSets
from piezo_hil.bench.table import table_rows
from piezo_hil.edges.telemetry import encode_block


def _payload(first: int, n: int) -> bytes:
    z = np.zeros(n)
    return encode_block(first, 20_000.0, z, z, z, z, np.zeros(n, np.uint8))


def test_samples_received_are_counted_inside_the_window_only():
    sets = SampleSets()
    on_block = sets.callback("r")
    for first in (0, 20, 60):  # the block at 40 never arrived
        on_block(_payload(first, 20))
    assert sets.received("r", 0, 80) == 60
    assert sets.received("r", 10, 70) == 10 + 20 + 10
    assert sets.received("r", 40, 60) == 0


def _lab(completeness_4: float, p99_ms: float) -> dict:
    window = {"seconds": 10.0, "p2p_completeness": 1.0, "late_blocks": 3, "router_cpu_percent": 40.0}
    return {"lab": {
        "command_ms": {"p50": 1.0, "p99": p99_ms, "count": 200}, "p2p_command_ms": {"p50": 0.8, "p99": 2.0},
        "telemetry": [{**window, "rigs": 4, "completeness": completeness_4, "lost_samples": 0},
                      {**window, "rigs": 3, "completeness": 1.0, "lost_samples": 0}],
        "largest_complete_rigs": 4 if completeness_4 >= 1.0 else 3,
        "restart_lost_samples": 0, "restart_baseline_lost_samples": 0, "restart_window_s": 5.0, "restarts": 3,
        "restart_rigs": 3,
        "reconnect_s": 2.1, "router_startup_s": 1.6, "load_average": 1.0}}


def test_lab_rows_judge_the_router_against_its_targets():
    rows = table_rows(_lab(1.0, 3.0))
    names = [r[0] for r in rows]
    assert "lab: command round trip p99 ms (router)" in names
    assert "lab: router restarts x3, samples lost by 3 rigs (5 s each)" in names
    assert [r[-1] for r in rows].count("FAIL") == 0
    verdicts = {r[0]: r[-1] for r in table_rows(_lab(0.97, 7.5))}
    assert verdicts["lab: command round trip p99 ms (router)"] == "FAIL"
    assert verdicts["lab: telemetry received, 4 rigs at 20 kHz (router)"] == "FAIL"
    assert verdicts["lab: largest rig count received completely, 0 lost"] == "FAIL"
    assert verdicts["lab: telemetry received, 3 rigs at 20 kHz (router)"] == "-"
