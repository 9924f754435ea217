"""``piezo-hil bench``: the speed figures, each beside a baseline measured in the same run.

This machine is shared and noisy, so no figure stands alone: every part times its subject
and a baseline one after the other (or interleaved), in the same process or run.

Parts (``--only NAME``):

- ``stages``: the compensation chain (ZVDD shaper -> 15-operator PI inverse -> limiter, as in
  the loop) and the simulated plant in ns/sample, in one large block and per 20-sample
  block (the call overhead separately), against a straightforward per-sample Python chain
  (checked to give the same numbers) and, when a C compiler exists, the same chain in C.
- ``shapers``: designing ``robust`` (with the model's lag) and ``si`` for the configured model,
  memo cleared, wall and CPU seconds; baseline: the numerical 3-hump EI design.
- ``loop``: ``piezo-hil serve`` in real time (20 kHz, 1 ms blocks, armed, recording) for
  ``--seconds``: lost samples and block lateness from the daemon's own statistics, against
  a bare sleep-until-deadline loop with the same pacing, run for half the time before and
  half after the daemon.
- ``throughput``: ``piezo-hil serve --no-pace`` armed (telemetry with a subscriber, MCAP
  recording) while an experiment program of steps and sines runs; baseline: the same loop
  in-process with no telemetry and no recording.
- ``latency``: a client's ``cmd`` query to its reply, and to the telemetry block of the
  reply's ``sample``, at 20 kHz real time; baseline: a Zenoh query to a bare queryable.
- ``recording``: bytes per sample of the run file against the raw float32 size.
- ``analysis``: ``analyze_run`` on two generated runs (time per hour, peak RSS of a
  subprocess each), against a pass that only reads and decodes the samples.
- ``startup``: ``piezo-hil serve`` launch to its liveliness token (warm numba cache),
  against a bare Python + Zenoh process declaring a token, and ``import numba``.
- ``lab``: four real-time daemons behind ``piezo-hil router``: command round trip,
  telemetry completeness and router CPU through the router against peer-to-peer in the
  same run, and a router restart (samples lost, time to telemetry again) (:mod:`.lab`).
- ``console``: ``piezo-hil web`` with one headless Chromium page at 20 kHz: its CPU use,
  sample-to-screen latency, frames a second, and the loop's lateness with and without it
  (three daemons in turn: without, with, without; :mod:`.console`).

Every daemon runs with its own free loopback port, rig name and temporary runs folder,
and is stopped with SIGTERM at the end.

Modules: :mod:`.common` (targets, the experiment program, timing helpers), :mod:`.harness`
(daemons and clients, on :mod:`piezo_hil.testing`), :mod:`.kernels` (``stages``; the C
baseline is ``chain.c``), :mod:`.realtime` (``loop``, ``latency``, ``startup``), :mod:`.runs`
(``throughput``, ``recording``, ``analysis``), :mod:`.table`, :mod:`.suite`; the child
programs are ordinary files in ``children/``; the command line is :mod:`piezo_hil.cli.bench`.

Examples
--------
::

    piezo-hil bench                     # everything, the loop part for 60 s
    piezo-hil bench --only stages --json
    piezo-hil bench --only analysis --hours 1
"""

from __future__ import annotations


from piezo_hil.bench.common import PARTS, RAW_FLOAT32_BYTES_PER_SAMPLE, TARGETS
from piezo_hil.bench.console import bench_console
from piezo_hil.bench.kernels import C_SOURCE, bench_shapers, bench_stages, c_chain, python_chain
from piezo_hil.bench.lab import bench_lab
from piezo_hil.bench.realtime import bare_loop, bench_latency, bench_loop, bench_startup, binned_lateness_us
from piezo_hil.bench.runs import bench_analysis, bench_recording, bench_throughput, child_measure
from piezo_hil.bench.suite import run_parts
from piezo_hil.bench.table import format_table, table_rows

__all__ = [
    "PARTS",
    "TARGETS",
    "RAW_FLOAT32_BYTES_PER_SAMPLE",
    "run_parts",
    "python_chain",
    "c_chain",
    "C_SOURCE",
    "bare_loop",
    "binned_lateness_us",
    "bench_stages",
    "bench_shapers",
    "bench_loop",
    "bench_throughput",
    "bench_latency",
    "bench_recording",
    "bench_analysis",
    "bench_startup",
    "bench_lab",
    "bench_console",
    "child_measure",
    "format_table",
    "table_rows",
]

# the names these had when the benchmark was one module
_c_chain = c_chain
_child_measure = child_measure
_rows = table_rows

