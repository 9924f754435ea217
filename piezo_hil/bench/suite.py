"""Run the selected parts of the benchmark in one temporary folder: :func:`run_parts`."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable

from piezo_hil.bench import harness, runs
from piezo_hil.bench.common import PARTS, TARGETS, _log
from piezo_hil.bench.console import bench_console
from piezo_hil.bench.kernels import bench_shapers, bench_stages
from piezo_hil.bench.lab import bench_lab
from piezo_hil.bench.realtime import bench_latency, bench_loop, bench_startup
from piezo_hil.bench.runs import bench_analysis, bench_recording, bench_throughput

__all__ = ["run_parts"]


def run_parts(parts: Iterable[str], *, seconds: float = 60.0, long_s: float = 540.0, commands: int = 400,
              keep: bool = False) -> tuple[dict[str, Any], list[str]]:
    """Run ``parts`` (names of :data:`PARTS`, each once, in the order of :data:`PARTS`).

    Parameters
    ----------
    parts : iterable of str
        The parts to run.
    seconds : float
        Length of the loop part's real-time run (s); the console part runs three daemons of a
        quarter of it each (5 to 30 s).
    long_s : float
        Length of the long generated run of the recording and analysis parts (s of samples).
    commands : int
        Commands of the latency part.
    keep : bool
        Keep the temporary folder (runs, daemon logs) instead of deleting it.

    Returns
    -------
    result : dict
        Every part's figures, ``errors`` (part -> message) for the parts that raised,
        ``arm_faults`` when an arm faulted, and ``targets``.
    failed : list of str
        The parts that raised (one broken part does not hide the others).
    """
    selected = set(parts)
    workdir = Path(tempfile.mkdtemp(prefix="piezo-hil-bench-"))
    result: dict[str, Any] = {}
    jobs: dict[str, Callable[[], dict[str, Any]]] = {
        "stages": lambda: bench_stages(workdir),
        "shapers": lambda: bench_shapers(workdir),
        "loop": lambda: bench_loop(workdir, seconds),
        "throughput": lambda: bench_throughput(workdir),
        "latency": lambda: bench_latency(workdir, commands),
        "recording": lambda: bench_recording(workdir, long_s),
        "analysis": lambda: bench_analysis(workdir, long_s),
        "startup": lambda: bench_startup(workdir),
        "lab": lambda: bench_lab(workdir, commands=min(commands, 200)),
        "console": lambda: bench_console(workdir, seconds),
    }
    failed: list[str] = []
    try:
        for part in PARTS:
            if part in selected:
                _log(f"part {part}")
                try:
                    result.update(jobs[part]())
                except Exception as err:  # one broken part must not hide the others
                    failed.append(part)
                    result.setdefault("errors", {})[part] = f"{type(err).__name__}: {err}"
                    _log(f"part {part} failed: {type(err).__name__}: {err}")
        if harness._ARM_FAULTS:
            result["arm_faults"] = list(harness._ARM_FAULTS)
        if "throughput" in selected and "throughput_samples_per_s" in result:
            exp = runs._experiment_rate(workdir)
            if exp is not None:
                result["throughput_experiment"] = exp
    finally:
        if keep:
            _log(f"kept {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
        runs._RUNS.clear()
        harness._ARM_FAULTS.clear()
    result["targets"] = TARGETS
    return result, failed
