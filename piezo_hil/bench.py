"""``piezo-hil bench``: the speed figures, each beside a baseline measured in the same run.

This machine is shared and noisy, so no figure stands alone: every part times its subject
and a baseline one after the other (or interleaved), in the same process or run.

Parts (``--only NAME``):

- ``stages``: the compensation chain (ZVDD shaper -> 15-operator PI inverse -> limiter, as in
  the loop) and the simulated plant in ns/sample, in one large block and per 20-sample
  block (the call overhead separately), against a straightforward per-sample Python chain
  (checked to give the same numbers) and, when a C compiler exists, the same chain in C.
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

Every daemon runs with its own free loopback port, rig name and temporary runs folder,
and is stopped with SIGTERM at the end.

Examples
--------
::

    piezo-hil bench                     # everything, the loop part for 60 s
    piezo-hil bench --only stages --json
    piezo-hil bench --only analysis --hours 1
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = [
    "PARTS",
    "TARGETS",
    "RAW_FLOAT32_BYTES_PER_SAMPLE",
    "configure_bench",
    "run_bench",
    "python_chain",
    "bare_loop",
    "binned_lateness_us",
    "bench_stages",
    "bench_loop",
    "bench_throughput",
    "bench_latency",
    "bench_recording",
    "bench_analysis",
    "bench_startup",
    "format_table",
]

PARTS = ("stages", "loop", "throughput", "latency", "recording", "analysis", "startup")
"""Part names accepted by ``--only``, in the order they run."""

TARGETS = {
    "chain_ns": 25.0,
    "plant_ns": 40.0,
    "loop_p99_margin_us": 100.0,
    "lost_samples": 0,
    "throughput_samples_per_s": 1_000_000.0,
    "command_p99_ms": 3.0,
    "analysis_s_per_hour": 30.0,
    "analysis_rss_growth": 0.10,
    "startup_s": 3.0,
}
"""The targets of issue 5 (analysis memory: at most 10 % more for a run 3 times longer)."""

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


# ====================================================================== the Python chain


def python_chain(x, delays, tap_weights, history: int, thresholds, weights, state, v_min: float,
                 v_max: float, max_step_v: float, last_v: float = 0.0) -> np.ndarray:
    """The compensation chain per sample in plain Python: the benchmark's baseline.

    Shaper (sparse FIR over a ring buffer of zeros) -> PI model (play operators, weighted
    sum) -> limiter (range, then slew), in the same order of operations as the numba
    kernels, so the results agree to rounding.

    Parameters
    ----------
    x : array_like, shape (N,)
        Reference (um).
    delays, tap_weights : array_like, shape (M,)
        Shaper taps: delays (samples, each ``< history``) and weights.
    history : int
        Ring-buffer length (samples).
    thresholds, weights, state : array_like, shape (n,)
        PI model (the inverse, um -> V) and its initial operator outputs.
    v_min, v_max, max_step_v : float
        Voltage range (V) and the largest change per sample (V).
    last_v : float
        Output before the first sample (V).

    Returns
    -------
    ndarray, shape (N,)
        Limited voltage (V).
    """
    ring = [0.0] * int(history)
    taps = list(zip((int(d) for d in delays), (float(w) for w in tap_weights)))
    ops = list(zip((float(r) for r in thresholds), (float(h) for h in weights)))
    z = [float(v) for v in state]
    pos = 0
    last = float(last_v)
    out = []
    for xi in np.asarray(x, dtype=float).tolist():
        pos += 1
        if pos == history:
            pos = 0
        ring[pos] = xi
        s = 0.0
        for d, w in taps:
            s += w * ring[pos - d]  # a negative index wraps around, as the ring does
        y = 0.0
        for i, (r, h) in enumerate(ops):
            zi = z[i]
            if zi < s - r:
                zi = s - r
            elif zi > s + r:
                zi = s + r
            z[i] = zi
            y += h * zi
        v = y
        if not v >= v_min:
            v = v_min if v < v_min else last
        elif v > v_max:
            v = v_max
        if v - last > max_step_v:
            v = last + max_step_v
        elif v - last < -max_step_v:
            v = last - max_step_v
        out.append(v)
        last = v
    return np.array(out)


_C_CHAIN = r"""
void chain(const double *x, long n, const long *delays, const double *sw, long taps,
           double *ring, long size, long *pos_arr, const double *r, const double *h, double *z,
           long nop, double vmin, double vmax, double step, double *last_arr, double *out)
{
    long pos = *pos_arr;
    double last = *last_arr;
    for (long i = 0; i < n; i++) {
        if (++pos == size) pos = 0;
        ring[pos] = x[i];
        double s = 0.0;
        for (long k = 0; k < taps; k++) {
            long j = pos - delays[k];
            if (j < 0) j += size;
            s += sw[k] * ring[j];
        }
        double y = 0.0;
        for (long k = 0; k < nop; k++) {
            double zz = z[k], lo = s - r[k], hi = s + r[k];
            if (zz < lo) zz = lo; else if (zz > hi) zz = hi;
            z[k] = zz;
            y += h[k] * zz;
        }
        double v = y;
        if (!(v >= vmin)) v = v < vmin ? vmin : last; else if (v > vmax) v = vmax;
        double d = v - last;
        if (d > step) v = last + step; else if (d < -step) v = last - step;
        out[i] = v;
        last = v;
    }
    *pos_arr = pos;
    *last_arr = last;
}
"""


def _c_chain(workdir: Path) -> Callable[..., None] | None:
    """The chain compiled by the system C compiler (``cc -O2``), or None without one."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    src, lib = workdir / "chain.c", workdir / "chain.so"
    src.write_text(_C_CHAIN)
    try:
        subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True,
                       capture_output=True, timeout=60)
        fn = ctypes.CDLL(str(lib)).chain
    except (OSError, subprocess.SubprocessError):
        return None
    p, L, D = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    fn.argtypes = [p, L, p, p, L, p, L, p, p, p, p, L, D, D, D, p, p]
    fn.restype = None

    def call(x, delays, sw, ring, pos, r, h, z, vmin, vmax, step, last, out):
        fn(x.ctypes.data, x.shape[0], delays.ctypes.data, sw.ctypes.data, delays.shape[0], ring.ctypes.data,
           ring.shape[0], pos.ctypes.data, r.ctypes.data, h.ctypes.data, z.ctypes.data, r.shape[0],
           vmin, vmax, step, last.ctypes.data, out.ctypes.data)

    return call


# ====================================================================== helpers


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


def binned_lateness_us(lateness_s, block_s: float) -> dict[str, float | None]:
    """Percentiles of block lateness the way the loop reports them.

    10 us bins, each percentile the upper edge of its bin (as
    :meth:`piezo_hil.loop.ControlLoop.lateness_percentiles_us`); ``max`` exact for a block
    later than ``block_s``, else the upper edge of the highest occupied bin.

    Parameters
    ----------
    lateness_s : array_like
        Lateness of each block (s).
    block_s : float
        Block period (s).

    Returns
    -------
    dict
        ``p50``, ``p99``, ``p999``, ``max`` (us), None when empty.
    """
    late = np.asarray(lateness_s, dtype=float)
    if late.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    idx = np.minimum((np.maximum(late, 0.0) * 1e5).astype(np.int64), _LATENESS_BINS)
    cum = np.cumsum(np.bincount(idx, minlength=_LATENESS_BINS + 1))
    total = int(cum[-1])
    out: dict[str, float | None] = {}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        out[name] = (int(np.searchsorted(cum, math.ceil(q * total))) + 1) * _LATENESS_BIN_US
    worst = float(late.max())
    out["max"] = worst * 1e6 if worst > block_s else (int(idx.max()) + 1) * _LATENESS_BIN_US
    return out


def bare_loop(seconds: float, sample_rate_hz: float, block_size: int, spin_us: float,
              buffer_ms: float) -> dict[str, Any]:
    """A loop doing no work, paced exactly like the daemon's software clock.

    Block ``k`` is released at ``t0 + (k + n) / fs``: sleep until ``spin_us`` before it,
    then spin; a block later than ``buffer_ms`` counts its samples lost and resynchronises
    the clock (the loop's overrun rule). The collector is frozen as in the loop.

    Returns
    -------
    dict
        ``lateness_s`` (ndarray, one per block), ``lost_samples``, ``blocks``.
    """
    dt = 1.0 / sample_rate_hz
    n = int(block_size)
    spin = spin_us * 1e-6
    buf = buffer_ms * 1e-3
    blocks = max(1, int(seconds * sample_rate_hz / n))
    late = np.empty(blocks)
    mono, sleep = time.monotonic, time.sleep
    lost = 0
    gc.collect()
    gc.freeze()
    try:
        anchor = mono()
        k_anchor = 0
        for b in range(blocks):
            k = b * n
            expected = anchor + (k - k_anchor + n) * dt
            now = mono()
            if now < expected:
                wait = expected - now - spin
                if wait > 0:
                    sleep(wait)
                while mono() < expected:
                    pass
                now = mono()
            lateness = now - expected
            if lateness > buf:
                lost += int(round(lateness * sample_rate_hz))
                anchor, k_anchor = now - n * dt, k
            late[b] = lateness
    finally:
        gc.unfreeze()
    return {"lateness_s": late, "lost_samples": lost, "blocks": blocks}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Daemon:
    """``piezo-hil serve`` in a subprocess: own port, rig and runs folder; SIGTERM at the end."""

    def __init__(self, workdir: Path, rig: str, *, no_pace: bool = False, connect: str | None = None,
                 config: Path | None = None) -> None:
        self.rig = rig
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.runs = workdir / f"runs-{rig}"
        cmd = [sys.executable, "-m", "piezo_hil.cli", "serve", "--rig", rig, "--runs", str(self.runs),
               "--listen", self.endpoint]
        if config is not None:
            cmd += ["--config", str(config)]
        if no_pace:
            cmd.append("--no-pace")
        if connect:
            cmd += ["--connect", connect]
        self.log_path = workdir / f"{rig}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, then wait (kill after ``timeout_s``); returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._log.close()
        return rc

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text().splitlines()[-lines:])
        except OSError:
            return ""

    def __enter__(self) -> _Daemon:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _client(d: _Daemon):
    from .client import Client

    c = Client(d.rig, d.endpoint)
    deadline = time.monotonic() + 90.0
    while not c.alive(0.5):
        if d.proc.poll() is not None or time.monotonic() > deadline:
            c.close()
            raise RuntimeError(f"daemon {d.rig} did not come alive (exit status {d.proc.poll()}):\n{d.log_tail()}")
        time.sleep(0.05)
    return c


def _command(c, cmd: dict[str, Any]) -> dict[str, Any]:
    reply = c.command(cmd, timeout=10.0)
    if not reply.get("ok"):
        raise RuntimeError(f"command {cmd} refused: {reply.get('error')}")
    return reply


_ARM_FAULTS: list[str] = []


def _arm(c, label: str, tries: int = 3) -> dict[str, Any]:
    """Arm and check, a few blocks later, that the loop is still armed.

    Opening the run file runs on the loop thread; when it takes longer than the overrun
    buffer the loop faults at once. Each such fault is kept in ``_ARM_FAULTS`` (reported as
    ``arm_faults``) and the arm retried, so the part can still measure.
    """
    for _ in range(tries):
        reply = _command(c, {"type": "arm", "label": label})
        time.sleep(0.05)
        st = c.status()
        if st["state"] == "armed":
            return reply
        cause = (st.get("fault") or {}).get("cause", st["state"])
        _ARM_FAULTS.append(f"{label}: {cause}")
        _log(f"arm faulted: {cause}; arming again")
    raise RuntimeError(f"the daemon faulted after each of {tries} arms: {_ARM_FAULTS[-tries:]}")


class _TelemetryCounter:
    """Counts telemetry blocks, their samples and gaps; keeps (first_sample, arrival time) when asked.

    An unpaced daemon publishes several loop blocks per telemetry block, so what was received
    is counted in samples.
    """

    def __init__(self, keep_times: bool = False) -> None:
        self.blocks = 0
        self.samples = 0
        self.gaps = 0
        self.next: int | None = None
        self.times: dict[int, float] | None = {} if keep_times else None

    def __call__(self, payload: bytes) -> None:
        from .telemetry import peek_block

        t = time.monotonic()
        k, _, n = peek_block(payload)
        if self.next is not None and k != self.next:
            self.gaps += 1
        self.next = k + n
        self.blocks += 1
        self.samples += n
        if self.times is not None:
            self.times[k] = t


def _config():
    from .config import load_config

    return load_config()


# ====================================================================== 1. stages


def bench_stages(workdir: Path, n_block: int = 1_000_000, n_python: int = 40_000, n_small: int = 200_000,
                 repeats: int = 5) -> dict[str, Any]:
    """Stage costs (ns/sample): the chain and the plant, numba against Python (and C).

    Parameters
    ----------
    workdir : Path
        Where the C baseline is compiled.
    n_block : int
        Samples of the large-block measurement.
    n_python : int
        Samples of the Python baselines (also compared with the numba results).
    n_small : int
        Samples processed in 20-sample blocks.
    repeats : int
        Timings per figure; the shortest is reported.
    """
    from drivers._cantilever import CantileverParams, CantileverPlant, _plant_kernel_py

    from .modelfile import load_model
    from .shaping import shaper
    from .stages import LimiterStage, PIStage, ShaperStage

    cfg = _config()
    model = load_model(cfg.model)
    fs = float(cfg.sample_rate_hz)
    lim = cfg.limits
    design = shaper("zvdd", float(model.dynamics.omega_n), float(model.dynamics.zeta))
    lo, hi = model.output_range_um
    t = np.arange(max(n_block, n_python, n_small)) / fs
    x_all = 0.8 * hi * np.sin(2 * np.pi * 20.0 * t) + 0.1 * hi * np.sin(2 * np.pi * 310.0 * t)
    x_all = np.clip(x_all, lo, hi)

    def stages():
        return (ShaperStage(design, fs), PIStage.inverse_of(model.pi),
                LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs))

    sh, pi, li = stages()
    x = x_all[:n_block].copy()
    a, b, v = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    flags = np.zeros(x.shape[0], np.uint8)
    sh.process(x, a), pi.process(a, b), li.process(b, v, flags)  # warm: compiled, pages touched
    t_sh = _best(lambda: sh.process(x, a), repeats)
    t_pi = _best(lambda: pi.process(a, b), repeats)
    t_li = _best(lambda: li.process(b, v, flags), repeats)

    # per 20-sample block, as the loop calls them: preallocated block buffers
    n = int(cfg.block_size)
    blocks = [x_all[i:i + n].copy() for i in range(0, n_small - n + 1, n)]
    ba, bb, bv, bf = np.empty(n), np.empty(n), np.empty(n), np.zeros(n, np.uint8)

    def chain_blocks():
        for blk in blocks:
            sh.process(blk, ba)
            pi.process(ba, bb)
            li.process(bb, bv, bf)

    chain_blocks()
    t_blocks = _best(chain_blocks, repeats)
    samples_small = len(blocks) * n
    t_loop_fused, t_loop_separate = _loop_chain_blocks(model, design, cfg, n, len(blocks), repeats)

    # the Python chain, compared with the numba chain from the same (rest) state
    sh2, pi2, li2 = stages()
    xp = x_all[:n_python].copy()
    ap, bp, vp = np.empty_like(xp), np.empty_like(xp), np.empty_like(xp)
    sh2.process(xp, ap), pi2.process(ap, bp), li2.process(bp, vp, np.zeros(xp.shape[0], np.uint8))
    inv = model.pi.inverse()
    t0 = time.perf_counter()
    vpy = python_chain(xp, sh2.delays, sh2.weights, sh2.history, inv.thresholds, inv.weights,
                       np.zeros(inv.n_operators), lim.v_min, lim.v_max, lim.slew_v_per_s / fs)
    t_py = time.perf_counter() - t0
    py_diff = float(np.max(np.abs(vpy - vp)))

    # the chain in C, when a compiler exists
    c_ns = c_diff = None
    c_fn = _c_chain(workdir)
    if c_fn is not None:
        cd, cw = np.ascontiguousarray(sh2.delays, np.int64), np.ascontiguousarray(sh2.weights)
        cr, ch = np.ascontiguousarray(inv.thresholds, float), np.ascontiguousarray(inv.weights, float)

        def c_run(xin, out):
            ring, pos, z, last = np.zeros(sh2.history), np.zeros(1, np.int64), np.zeros(cr.shape[0]), np.zeros(1)
            c_fn(xin, cd, cw, ring, pos, cr, ch, z, lim.v_min, lim.v_max, lim.slew_v_per_s / fs, last, out)

        cout = np.empty_like(xp)
        c_run(xp, cout)
        c_diff = float(np.max(np.abs(cout - vp)))
        cbig = np.empty_like(x)
        c_run(x, cbig)
        c_ns = _best(lambda: c_run(x, cbig), repeats) / x.shape[0] * 1e9

    # the plant: numba, per 20-sample block, and its own pure-Python kernel
    params = CantileverParams()
    plant = CantileverPlant(params, fs, seed=1, capacity=x.shape[0])
    y = np.empty_like(x)
    plant.step_block(v, y)
    t_plant = _best(lambda: plant.step_block(v, y), repeats)
    small = CantileverPlant(params, fs, seed=1, capacity=n)
    vblocks = [v[i:i + n].copy() for i in range(0, n_small - n + 1, n)]
    yb = np.empty(n)

    def plant_blocks():
        for blk in vblocks:
            small.step_block(blk, yb)

    plant_blocks()
    t_plant_blocks = _best(plant_blocks, repeats)
    ref_plant = CantileverPlant(params, fs, seed=1, capacity=n_python)
    py_plant = CantileverPlant(params, fs, seed=1, capacity=n_python)
    vin = v[:n_python].copy()
    y_nb = np.empty(n_python)
    ref_plant.step_block(vin, y_nb)
    noise = np.zeros(n_python)
    if py_plant._sensor[1] > 0.0:
        py_plant._rng.standard_normal(out=noise)
    y_py, t_true, v_out = np.empty(n_python), np.empty(n_python), np.empty(n_python)
    p = py_plant
    t0 = time.perf_counter()
    _plant_kernel_py(vin, noise, p._state, p._op_state, p._creep_state, p._amp, p._hyst, p._op_r, p._op_w,
                     p._creep_frac, p._creep_rate, p._a, p._g0, p._g1, p._sensor, y_py, t_true, v_out)
    t_py_plant = time.perf_counter() - t0
    ok = np.isfinite(y_nb) & np.isfinite(y_py)
    plant_diff = float(np.max(np.abs(y_nb[ok] - y_py[ok]))) if ok.any() else None

    per = 1e9 / x.shape[0]
    chain_ns = (t_sh + t_pi + t_li) * per
    block_ns = t_blocks / samples_small * 1e9
    n_blocks = len(blocks)
    return {
        "stage_ns_per_sample": {
            "chain": chain_ns,
            "plant": t_plant * per,
            "python_chain": t_py / n_python * 1e9,
            "python_plant": t_py_plant / n_python * 1e9,
            "c_chain": c_ns,
            "shaper": t_sh * per,
            "pi": t_pi * per,
            "limiter": t_li * per,
            "chain_block20": block_ns,
            "plant_block20": t_plant_blocks / samples_small * 1e9,
        },
        "stage_call_overhead_us": {
            "chain_block": (t_blocks - chain_ns * 1e-9 * samples_small) / n_blocks * 1e6,
            "per_stage_call": (t_blocks - chain_ns * 1e-9 * samples_small) / n_blocks / 3 * 1e6,
            "plant_block": (t_plant_blocks - t_plant * per * 1e-9 * samples_small) / n_blocks * 1e6,
            "loop_chain_fused_block": t_loop_fused / n_blocks * 1e6,
            "loop_chain_separate_block": t_loop_separate / n_blocks * 1e6,
        },
        "stage_check": {
            "python_chain_max_abs_diff_v": py_diff,
            "c_chain_max_abs_diff_v": c_diff,
            "python_plant_max_abs_diff_um": plant_diff,
        },
        "stage_chain": (f"{design.name} shaper ({design.impulses} impulses, {sh.delays.shape[0]} taps after "
                        f"discretisation) -> PI inverse ({inv.n_operators} operators) -> limiter "
                        f"(range, slew); block size {n}; best of {repeats}"),
    }


def _loop_chain_blocks(model, design, cfg, n: int, blocks: int, repeats: int) -> tuple[float, float]:
    """Seconds for ``blocks`` armed blocks of the loop's whole chain (sine reference -> shaper ->
    PI inverse -> limiter -> tracker): one fused call per block (:func:`piezo_hil.chain.compensate_block`,
    as the loop runs it) and the same stages called one by one (the baseline)."""
    from . import telemetry as T
    from .chain import chain_scratch, compensate_block
    from .reference import ReferenceGenerator, sine_program
    from .stages import LimiterStage, PIStage, ShaperStage

    fs, lim = float(cfg.sample_rate_hz), cfg.limits
    lo, hi = (float(v) for v in model.output_range_um)

    def stages():
        ref = ReferenceGenerator(fs, (lo, hi), T.FLAG_REFERENCE_LIMITED)
        ref.start(sine_program(0.4 * (hi - lo), 20.0, 0.5 * (hi + lo), 1000.0, fs), 0)
        return (ref, ShaperStage(design, fs), PIStage.inverse_of(model.pi),
                LimiterStage(lim.v_min, lim.v_max, lim.slew_v_per_s, fs), PIStage(model.pi))

    ref, shaped, vcmd, volt, track = (np.empty(n) for _ in range(5))
    flags = np.zeros(n, np.uint8)
    rg, sh, pi, li, tr = stages()
    scratch = chain_scratch(n, tr)

    def fused():
        for i in range(blocks):
            compensate_block(rg, sh, pi, 1.0, li, tr, i * n, T.FLAG_ARMED, ref, shaped, volt, flags, scratch)

    rg2, sh2, pi2, li2, tr2 = stages()

    def separate():
        for i in range(blocks):
            rg2.generate(i * n, ref, flags, T.FLAG_ARMED)
            sh2.process(ref, shaped)
            pi2.process(shaped, vcmd)
            li2.process(vcmd, volt, flags)
            tr2.process(volt, track)

    fused(), separate()
    return _best(fused, repeats), _best(separate, repeats)


# ====================================================================== 2. loop


def bench_loop(workdir: Path, seconds: float = 60.0) -> dict[str, Any]:
    """Real-time daemon for ``seconds`` between two bare loops of ``seconds / 2`` each."""
    cfg = _config()
    fs, n = float(cfg.sample_rate_hz), int(cfg.block_size)
    pace = (fs, n, float(cfg.pacing.spin_us), float(cfg.overrun.buffer_ms))
    _log(f"loop: bare loop {seconds / 2:g} s")
    first = bare_loop(seconds / 2, *pace)
    rig = f"bench-loop-{os.getpid()}"
    _log(f"loop: daemon, real time, armed, {seconds:g} s")
    with _Daemon(workdir, rig) as d:
        c = _client(d)
        try:
            counter = _TelemetryCounter()
            sub = c.subscribe_telemetry(counter, raw=True)
            _arm(c, "bench-loop")
            sine_s = min(seconds, 55.0)
            _command(c, {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 10.0, "offset_um": 0.0,
                         "cycles": max(1.0, math.floor(sine_s * 10.0))})
            s1 = c.status()["loop"]
            time.sleep(seconds)
            s2 = c.status()["loop"]
            _command(c, {"type": "disarm"})
            sub.close()
        finally:
            c.close()
    _log(f"loop: bare loop {seconds / 2:g} s")
    second = bare_loop(seconds / 2, *pace)
    late = np.concatenate([first["lateness_s"], second["lateness_s"]])
    window_blocks = (s2["sample"] - s1["sample"]) // n
    return {
        "loop": {
            "seconds": seconds,
            "sample_rate_hz": fs,
            "block_size": n,
            "lost_samples": int(s2["lost_samples"] - s1["lost_samples"]),
            "lost_samples_since_start": int(s2["lost_samples"]),
            "late_blocks": int(s2["late_blocks"] - s1["late_blocks"]),
            "overruns": int(s2["overruns"] - s1["overruns"]),
            "lateness_us": {k: s2["lateness_us"].get(k) for k in ("p50", "p99", "p999", "max")},
            "work_us_mean": s2["work_us_mean"],
            "work_us_max": s2["work_us_max"],
            "telemetry_blocks": counter.blocks,
            "telemetry_gaps": counter.gaps,
            "window_blocks": int(window_blocks),
            "bare_lateness_us": binned_lateness_us(late, n / fs),
            "bare_lost_samples": first["lost_samples"] + second["lost_samples"],
            "bare_late_blocks": int(np.count_nonzero(late > n / fs)),
        }
    }


# ====================================================================== 3. throughput (+ run generation)


def _scaled(cmd: dict[str, Any], hold: int, scale: float) -> tuple[dict[str, Any], int]:
    if cmd["type"] == "sine":
        cmd = {**cmd, "cycles": cmd["cycles"] * scale}
    return cmd, int(round(hold * scale))


def _generate_run(workdir: Path, seconds_of_samples: float, tag: str, scale: float = 1.0) -> dict[str, Any]:
    """Run the experiment program on ``piezo-hil serve --no-pace`` until ``seconds_of_samples``.

    ``scale`` stretches every step's hold and every sine's cycles. Returns the run file's
    path, its samples, the loop's rate while armed and the fraction of its samples a
    telemetry subscriber received.
    """
    from .runfile import RunFile

    cfg = _config()
    fs = float(cfg.sample_rate_hz)
    rig = f"bench-{tag}-{os.getpid()}"
    with _Daemon(workdir, rig, no_pace=True) as d:
        c = _client(d)
        try:
            counter = _TelemetryCounter()
            sub = c.subscribe_telemetry(counter, raw=True)
            arm = _arm(c, f"bench-{tag}")
            k0, t0 = arm["sample"], time.monotonic()
            target = k0 + int(seconds_of_samples * fs)
            rate, k, i, commands = 1e6, k0, 0, 0
            samples0 = counter.samples
            while k < target:
                cmd, hold = _scaled(*_PROGRAM[i % len(_PROGRAM)], scale)
                i += 1
                reply = _command(c, cmd)
                commands += 1
                k = reply["sample"]
                now = time.monotonic()
                if now - t0 > 0.2 and k > k0:
                    rate = (k - k0) / (now - t0)
                if hold:  # samples at 20 kHz
                    time.sleep(min(hold * fs / 20_000.0, max(0, target - k)) * 1.05 / rate)
            stop = _command(c, {"type": "disarm"})
            t1 = time.monotonic()
            received = counter.samples - samples0
            sub.close()
        finally:
            c.close()
    path = Path(arm["run"])
    count = int(RunFile(path).summary().get("sample_count") or 0)
    armed_samples = stop["sample"] - k0
    return {"path": str(path), "samples": count, "seconds_of_samples": count / fs, "commands": commands,
            "wall_s": t1 - t0, "samples_per_s": armed_samples / (t1 - t0),
            "telemetry_received": received / max(1, armed_samples), "bytes": path.stat().st_size}


def _bare_throughput(samples: int) -> float:
    """Samples/s of the loop in-process: sim driver and stages, no telemetry, no recording."""
    from .commands import parse_command
    from .driver import load_driver
    from .loop import ControlLoop, NullSink
    from .modelfile import load_model

    from .config import load_config

    cfg = load_config(overrides={"pacing.enabled": False, "rig": "bench-bare"})
    loop = ControlLoop(cfg, load_driver(cfg.driver.name, cfg.driver.options), load_model(cfg.model), NullSink())
    marks: dict[str, Any] = {}

    def drive() -> None:
        while not loop.running:
            time.sleep(0.01)
        loop.submit(parse_command(json.dumps({"type": "arm"}), loop.command_limits))
        loop.submit(parse_command(json.dumps(_PROGRAM[2][0]), loop.command_limits))
        time.sleep(0.2)
        k1 = loop.submit(parse_command(b'{"type": "status"}', loop.command_limits))["sample"]
        t1 = time.monotonic()
        while loop.sample < k1 + samples:
            time.sleep(0.05)
        k2 = loop.submit(parse_command(b'{"type": "status"}', loop.command_limits))["sample"]
        marks["rate"] = (k2 - k1) / (time.monotonic() - t1)
        loop.request_stop("bench")

    th = threading.Thread(target=drive, daemon=True)
    th.start()
    loop.run()
    th.join(10.0)
    return float(marks.get("rate", math.nan))


_RUNS: dict[tuple[str, float, float], dict[str, Any]] = {}


def _run_of(workdir: Path, seconds: float, scale: float = 1.0) -> dict[str, Any]:
    key = (str(workdir), float(seconds), float(scale))
    if key not in _RUNS:
        _log(f"generating a {seconds:g} s run with piezo-hil serve --no-pace (segments x{scale:g} long)")
        _RUNS[key] = _generate_run(workdir, seconds, f"gen{int(seconds)}", scale)
    return _RUNS[key]


def _block_config(workdir: Path, block_size: int) -> Path:
    """The shipped config with another ``block_size`` (model path made absolute)."""
    from .config import DEFAULT_CONFIG

    cfg = _config()
    text = Path(DEFAULT_CONFIG).read_text()
    lines = []
    for line in text.splitlines():
        key = line.split("=", 1)[0].strip()
        if key == "block_size":
            line = f"block_size = {int(block_size)}"
        elif key == "model":
            line = f"model = {json.dumps(str(Path(cfg.model).resolve()))}"
        lines.append(line)
    path = workdir / f"daemon_block{block_size}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _rate(c, seconds: float) -> tuple[float, int]:
    """Samples/s of a daemon over ``seconds`` (two status replies), and the samples."""
    k1, t1 = c.status()["sample"], time.monotonic()
    time.sleep(seconds)
    k2, t2 = c.status()["sample"], time.monotonic()
    return (k2 - k1) / (t2 - t1), k2 - k1


def bench_throughput(workdir: Path, window_s: float = 5.0, block_sizes: tuple[int, ...] = (200,)) -> dict[str, Any]:
    """``piezo-hil serve --no-pace`` samples/s, armed and recording, while a long sine runs.

    Measured over ``window_s`` with telemetry published and no subscriber, then with one
    subscriber in this process (which shares the machine's cores with the daemon); the
    baseline is the same loop in-process without telemetry and recording. ``block_sizes``:
    the same measurement with other ``block_size`` configs, which shows the per-block cost.
    """
    cfg = _config()
    n = int(cfg.block_size)
    sine = {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 20.0, "offset_um": 0.0,
            "cycles": math.floor(cfg.commands.max_trajectory_samples * 20.0 / cfg.sample_rate_hz)}
    out: dict[str, Any] = {}
    for size in (n, *block_sizes):
        rig = f"bench-tp{size}-{os.getpid()}"
        config = None if size == n else _block_config(workdir, size)
        _log(f"throughput: daemon --no-pace, {size}-sample blocks, {window_s:g} s")
        with _Daemon(workdir, rig, no_pace=True, config=config) as d:
            c = _client(d)
            try:
                _arm(c, "bench-throughput")
                _command(c, sine)
                time.sleep(0.3)
                rate, _ = _rate(c, window_s)
                if size != n:
                    out.setdefault("throughput_block_samples_per_s", {})[str(size)] = rate
                    continue
                counter = _TelemetryCounter()
                sub = c.subscribe_telemetry(counter, raw=True)
                time.sleep(0.3)
                s0 = counter.samples
                rate_sub, samples = _rate(c, window_s)
                received = (counter.samples - s0) / max(1, samples)
                sub.close()
                _command(c, {"type": "disarm"})
            finally:
                c.close()
        out.update({"throughput_samples_per_s": rate, "throughput_subscriber_samples_per_s": rate_sub,
                    "throughput_subscriber_received_fraction": received})
    _log("throughput: the same loop in-process, no telemetry, no recording")
    out["throughput_bare_samples_per_s"] = _bare_throughput(3_000_000)
    return out


def _experiment_rate(workdir: Path) -> dict[str, Any] | None:
    """The rate of the longest run generated in ``workdir`` (steps and sines, many commands)."""
    gen = [r for (wd, _, _), r in _RUNS.items() if wd == str(workdir)]
    if not gen:
        return None
    g = max(gen, key=lambda r: r["samples"])
    return {"samples_per_s": g["samples_per_s"], "commands_per_s": g["commands"] / g["wall_s"],
            "samples": g["samples"], "telemetry_received_fraction": g["telemetry_received"]}


# ====================================================================== 4. latency


_PING = r"""
import sys
from piezo_hil.zenoh_session import open_session
s = open_session(listen=[sys.argv[1]])
def on_query(q):
    q.reply(q.key_expr, b'{"ok": true}')
    q.drop()
qa = s.declare_queryable(sys.argv[2], on_query)
print("ready", flush=True)
sys.stdin.read()
"""


def bench_latency(workdir: Path, commands: int = 400) -> dict[str, Any]:
    """Command round trip and effect at 20 kHz real time, and a bare Zenoh query round trip."""
    from .zenoh_session import open_session

    cfg = _config()
    fs, n = float(cfg.sample_rate_hz), int(cfg.block_size)
    rng = random.Random(5)
    rig = f"bench-lat-{os.getpid()}"
    sent, replies, effects = [], [], []
    _log(f"latency: {commands} step commands to a real-time daemon")
    with _Daemon(workdir, rig) as d:
        c = _client(d)
        try:
            counter = _TelemetryCounter(keep_times=True)
            sub = c.subscribe_telemetry(counter, raw=True)
            _arm(c, "bench-latency")
            time.sleep(0.3)
            for i in range(commands):
                t0 = time.monotonic()
                reply = _command(c, {"type": "step", "target_um": 1.0 if i % 2 else -1.0})
                t1 = time.monotonic()
                sent.append((t0, reply["sample"]))
                replies.append((t1 - t0) * 1e3)
                time.sleep(rng.uniform(0.005, 0.02))
            time.sleep(0.1)
            _command(c, {"type": "disarm"})
            sub.close()
        finally:
            c.close()
    times = counter.times or {}
    for t0, k in sent:
        if k in times:
            effects.append((times[k] - t0) * 1e3)
    # baseline: a bare queryable in another process
    port = _free_port()
    ep, k = f"tcp/127.0.0.1:{port}", f"bench/ping-{os.getpid()}"
    ping = subprocess.Popen([sys.executable, "-c", _PING, ep, k], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    rtt = []
    try:
        ping.stdout.readline()
        s = open_session(connect=[ep])
        try:
            for _ in range(50):  # until the route exists
                if any(r.ok is not None for r in s.get(k, payload=b"{}", timeout=1.0)):
                    break
                time.sleep(0.05)
            for _ in range(commands):
                t0 = time.monotonic()
                list(s.get(k, payload=b'{"type": "step"}', timeout=5.0))
                rtt.append((time.monotonic() - t0) * 1e3)
                time.sleep(rng.uniform(0.005, 0.02))
        finally:
            s.close()
    finally:
        ping.stdin.close()
        ping.terminate()
        ping.wait(10)
    return {
        "command_latency_ms": {**_pct(replies), "max": max(replies) if replies else None, "count": len(replies)},
        "command_effect_ms": {**_pct(effects), "count": len(effects)},
        "zenoh_roundtrip_ms": {**_pct(rtt), "count": len(rtt)},
        "block_ms": n / fs * 1e3,
    }


# ====================================================================== 5. recording


def bench_recording(workdir: Path, seconds_of_samples: float = 540.0) -> dict[str, Any]:
    """Bytes per sample of a generated run file (the whole file: an upper bound of ``/samples``)."""
    from .recording import default_message_samples
    from .telemetry import block_size_bytes

    run = _run_of(workdir, seconds_of_samples, 3.0)
    fs = float(_config().sample_rate_hz)
    m = default_message_samples(fs)
    return {
        "bytes_per_sample": run["bytes"] / max(1, run["samples"]),
        "raw_float32_bytes_per_sample": RAW_FLOAT32_BYTES_PER_SAMPLE,
        "recording": {"file_bytes": run["bytes"], "samples": run["samples"], "message_samples": m,
                      "uncompressed_message_bytes_per_sample": (block_size_bytes(m) + 31) / m},
    }


# ====================================================================== 6. analysis


_ANALYZE = r"""
import json, sys, time
t = time.perf_counter()
mode, path = sys.argv[1], sys.argv[2]
if mode == "analyze":
    from piezo_hil.analysis.session import analyze_run
    imp = time.perf_counter() - t
    r = analyze_run(path)
    out = {"s": r.analysis_s, "samples": r.run.get("sample_count"), "steps": len(r.steps), "sines": len(r.sines)}
elif mode == "read":
    from piezo_hil.runfile import RunFile
    imp = time.perf_counter() - t
    t = time.perf_counter()
    n = 0
    for b in RunFile(path).iter_blocks():
        n += b["flags"].shape[0]
    out = {"s": time.perf_counter() - t, "samples": n}
else:
    import piezo_hil.analysis.session, piezo_hil.runfile
    imp = time.perf_counter() - t
    out = {"s": 0.0, "samples": 0}
out["import_s"] = imp
with open("/proc/self/status") as f:  # the peak of this process's own memory (after exec)
    out["vm_hwm_kb"] = next((int(l.split()[1]) for l in f if l.startswith("VmHWM:")), None)
print(json.dumps(out))
"""


def _child_measure(mode: str, path: str) -> dict[str, Any]:
    """Run an analysis child; its peak RSS (MB).

    The child reports ``VmHWM`` of its own address space; ``ru_maxrss`` from ``wait4`` is
    the fallback, but a forked child starts it at the parent's RSS, so it cannot show a
    child smaller than the bench process.
    """
    p = subprocess.Popen([sys.executable, "-c", _ANALYZE, mode, path], stdout=subprocess.PIPE, text=True)
    out = p.stdout.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    p.stdout.close()
    if p.returncode != 0:
        raise RuntimeError(f"analysis child ({mode} {path}) failed with {p.returncode}")
    res = json.loads(out.strip().splitlines()[-1])
    hwm = res.get("vm_hwm_kb")
    res["peak_rss_mb"] = (hwm if hwm else usage.ru_maxrss) / 1024.0  # kB on Linux
    return res


def bench_analysis(workdir: Path, long_s: float = 540.0) -> dict[str, Any]:
    """Analysis time per hour of run, and peak memory against the run's length.

    Two runs of the same experiment program and so the same number of segments (result
    rows): ``long_s / 3`` seconds, and ``long_s`` seconds with every segment 3 times longer.
    Memory that does not grow with the samples is equal for both. The time per hour is the
    long run's, scaled in proportion to an hour (per-segment costs scaled too).
    """
    runs = {"short": _run_of(workdir, long_s / 3.0, 1.0), "long": _run_of(workdir, long_s, 3.0)}
    out: dict[str, Any] = {}
    for name, run in runs.items():
        _log(f"analysis: {run['seconds_of_samples']:.0f} s run")
        a = _child_measure("analyze", run["path"])
        r = _child_measure("read", run["path"])
        out[name] = {"seconds_of_samples": run["seconds_of_samples"], "samples": run["samples"],
                     "commands": run["commands"], "analysis_s": a["s"], "peak_rss_mb": a["peak_rss_mb"],
                     "steps": a["steps"], "sines": a["sines"], "read_only_s": r["s"],
                     "read_only_peak_rss_mb": r["peak_rss_mb"]}
    base = _child_measure("import", runs["short"]["path"])
    long, short = out["long"], out["short"]
    per_hour = 3600.0 / long["seconds_of_samples"]
    return {
        "analysis_s_per_hour": long["analysis_s"] * per_hour,
        "analysis": {
            **out,
            "extrapolated": abs(long["seconds_of_samples"] - 3600.0) > 1.0,
            "read_only_s_per_hour": long["read_only_s"] * per_hour,
            "import_only_peak_rss_mb": base["peak_rss_mb"],
            "rss_growth": long["peak_rss_mb"] / short["peak_rss_mb"] - 1.0,
        },
    }


# ====================================================================== 7. startup


_TOKEN = r"""
import sys
from piezo_hil.zenoh_session import open_session
s = open_session(listen=[sys.argv[1]], connect=[sys.argv[2]])
tok = s.liveliness().declare_token(sys.argv[3])
sys.stdin.read()
"""


def _time_to_token(session, key: str, start: Callable[[], Any], stop: Callable[[Any], None],
                   timeout_s: float = 90.0) -> float | None:
    import zenoh

    seen = threading.Event()
    when: list[float] = []

    def on_token(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and not seen.is_set():
            when.append(time.monotonic())
            seen.set()

    sub = session.liveliness().declare_subscriber(key, on_token)
    try:
        t0 = time.monotonic()
        handle = start()
        try:
            ok = seen.wait(timeout_s)
        finally:
            stop(handle)
        return when[0] - t0 if ok else None
    finally:
        sub.undeclare()


def bench_startup(workdir: Path, launches: int = 3) -> dict[str, Any]:
    """``piezo-hil serve`` launch to liveliness token, warm cache (median of ``launches``)."""
    from .zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(listen=[ep])
    serve, bare = [], []
    try:
        for i in range(launches + 1):  # the first one warms the numba cache
            rig = f"bench-start-{os.getpid()}-{i}"
            t = _time_to_token(session, f"piezo/{rig}/alive", lambda: _Daemon(workdir, rig, connect=ep),
                               lambda d: d.stop())
            if t is None:
                raise RuntimeError(f"daemon {rig} never declared its liveliness token")
            if i > 0:
                serve.append(t)
        for i in range(launches):
            key = f"bench/token-{os.getpid()}-{i}"

            def start(key=key):
                return subprocess.Popen([sys.executable, "-c", _TOKEN, f"tcp/127.0.0.1:{_free_port()}", ep, key],
                                        stdin=subprocess.PIPE)

            def stop(p):
                p.stdin.close()
                p.terminate()
                p.wait(10)

            t = _time_to_token(session, key, start, stop)
            if t is not None:
                bare.append(t)
    finally:
        session.close()
    numba_s = []
    for _ in range(launches):
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-c", "import numba"], check=True)
        numba_s.append(time.monotonic() - t0)
    return {"startup_s": statistics.median(serve),
            "startup": {"launches_s": serve, "bare_zenoh_token_s": statistics.median(bare) if bare else None,
                        "import_numba_s": statistics.median(numba_s)}}


# ====================================================================== table and CLI


def _f(v: Any, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("pass" if ok else "FAIL")


def _ratio(a: Any, b: Any) -> float | None:
    try:
        return a / b if a is not None and b else None
    except TypeError:
        return None


def _rows(r: dict[str, Any]) -> list[list[str]]:
    rows: list[list[str]] = []
    T = TARGETS
    st = r.get("stage_ns_per_sample")
    if st:
        ov = r["stage_call_overhead_us"]
        c = f", C {_f(st['c_chain'], '.1f')}" if st.get("c_chain") is not None else ""
        rows.append(["chain ns/sample (one block)", _f(st["chain"], ".1f"), f"< {T['chain_ns']:g}",
                     f"Python {_f(st['python_chain'], '.0f')}{c}",
                     _f(_ratio(st["python_chain"], st["chain"]), ".0f") + "x",
                     _verdict(st["chain"] < T["chain_ns"])])
        rows.append(["chain ns/sample (20-sample blocks)", _f(st["chain_block20"], ".1f"), "-",
                     f"call {_f(ov['per_stage_call'], '.2f')} us x3/block", "-", "-"])
        if ov.get("loop_chain_fused_block") is not None:
            rows.append(["loop chain us/block (ref->...->tracker, fused)", _f(ov["loop_chain_fused_block"], ".2f"),
                         "-", f"stage by stage {_f(ov['loop_chain_separate_block'], '.2f')}",
                         _f(_ratio(ov["loop_chain_fused_block"], ov["loop_chain_separate_block"]), ".2f"), "-"])
        rows.append(["plant ns/sample (one block)", _f(st["plant"], ".1f"), f"< {T['plant_ns']:g}",
                     f"Python {_f(st['python_plant'], '.0f')}",
                     _f(_ratio(st["python_plant"], st["plant"]), ".0f") + "x",
                     _verdict(st["plant"] < T["plant_ns"])])
        rows.append(["plant ns/sample (20-sample blocks)", _f(st["plant_block20"], ".1f"), "-",
                     f"call {_f(ov['plant_block'], '.2f')} us/block", "-", "-"])
    lp = r.get("loop")
    if lp:
        la, ba = lp["lateness_us"], lp["bare_lateness_us"]
        rows.append([f"loop lost samples ({lp['seconds']:g} s window / since start)",
                     f"{lp['lost_samples']} / {lp['lost_samples_since_start']}", "0",
                     f"bare {lp['bare_lost_samples']}", "-", _verdict(lp["lost_samples_since_start"] == 0)])
        for q in ("p50", "p99", "p999", "max"):
            ok = None
            target = "-"
            if q == "p99" and la[q] is not None and ba[q] is not None:
                ok = la[q] <= ba[q] + T["loop_p99_margin_us"]
                target = f"<= bare + {T['loop_p99_margin_us']:g}"
            rows.append([f"loop lateness {q} us", _f(la[q], ".0f"), target, f"bare {_f(ba[q], '.0f')}",
                         _f(_ratio(la[q], ba[q]), ".2f"), _verdict(ok)])
    if r.get("arm_faults"):
        rows.append(["overrun faults right after arm (all parts)", str(len(r["arm_faults"])), "0", "-", "-",
                     _verdict(False)])
    if "throughput_samples_per_s" in r:
        v, b = r["throughput_samples_per_s"], r.get("throughput_bare_samples_per_s")
        rows.append(["throughput samples/s (telemetry+MCAP)", _f(v, ",.0f"), f">= {T['throughput_samples_per_s']:,.0f}",
                     f"bare loop {_f(b, ',.0f')}", _f(_ratio(v, b), ".2f"),
                     _verdict(v >= T["throughput_samples_per_s"])])
        vs = r.get("throughput_subscriber_samples_per_s")
        rows.append(["  same, 1 telemetry subscriber", _f(vs, ",.0f"), "-",
                     f"received {_f(r.get('throughput_subscriber_received_fraction'), '.0%')}",
                     _f(_ratio(vs, b), ".2f"), "-"])
        for size, vb in (r.get("throughput_block_samples_per_s") or {}).items():
            rows.append([f"  same, {size}-sample blocks", _f(vb, ",.0f"), "-", "-", _f(_ratio(vb, b), ".2f"), "-"])
        ex = r.get("throughput_experiment")
        if ex:
            rows.append([f"  same, experiment run ({ex['commands_per_s']:.0f} commands/s)",
                         _f(ex["samples_per_s"], ",.0f"), "-", "-", _f(_ratio(ex["samples_per_s"], b), ".2f"), "-"])
    cl = r.get("command_latency_ms")
    if cl:
        zr, ce = r["zenoh_roundtrip_ms"], r["command_effect_ms"]
        for q in ("p50", "p99"):
            rows.append([f"command reply {q} ms", _f(cl[q], ".2f"), f"< {T['command_p99_ms']:g}" if q == "p99" else "-",
                         f"zenoh query {_f(zr[q], '.2f')}", _f(_ratio(cl[q], zr[q]), ".1f"),
                         _verdict(cl[q] < T["command_p99_ms"]) if q == "p99" else "-"])
            rows.append([f"command effect (telemetry) {q} ms", _f(ce[q], ".2f"), "-", f"block {r['block_ms']:g} ms",
                         "-", "-"])
    if "bytes_per_sample" in r:
        v, raw = r["bytes_per_sample"], r["raw_float32_bytes_per_sample"]
        rows.append(["run file bytes/sample", _f(v, ".2f"), f"<= {raw}", f"raw float32 {raw}",
                     _f(_ratio(v, raw), ".2f"), _verdict(v <= raw)])
    an = r.get("analysis")
    if an:
        v = r["analysis_s_per_hour"]
        rows.append(["analysis s per hour of run" + (" (extrapolated)" if an["extrapolated"] else ""), _f(v, ".1f"),
                     f"< {T['analysis_s_per_hour']:g}", f"read only {_f(an['read_only_s_per_hour'], '.1f')}",
                     _f(_ratio(v, an["read_only_s_per_hour"]), ".1f"), _verdict(v < T["analysis_s_per_hour"])])
        rows.append([f"analysis peak RSS MB ({an['short']['seconds_of_samples']:.0f} s / "
                     f"{an['long']['seconds_of_samples']:.0f} s run, same segments)",
                     f"{an['short']['peak_rss_mb']:.0f} / {an['long']['peak_rss_mb']:.0f}",
                     f"growth <= {T['analysis_rss_growth']:.0%}", f"imports {an['import_only_peak_rss_mb']:.0f}",
                     f"{an['rss_growth']:+.1%}", _verdict(an["rss_growth"] <= T["analysis_rss_growth"])])
    if "startup_s" in r:
        su = r["startup"]
        rows.append(["startup s (serve -> liveliness token)", _f(r["startup_s"], ".2f"), f"< {T['startup_s']:g}",
                     f"python+zenoh token {_f(su['bare_zenoh_token_s'], '.2f')}; import numba "
                     f"{_f(su['import_numba_s'], '.2f')}", _f(_ratio(r["startup_s"], su["bare_zenoh_token_s"]), ".1f"),
                     _verdict(r["startup_s"] < T["startup_s"])])
    return rows


def format_table(result: dict[str, Any]) -> str:
    """The readable table: figure, value, target, baseline, ratio, pass/fail."""
    head = ["figure", "value", "target", "baseline (same run)", "ratio", "result"]
    rows = [head] + _rows(result)
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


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
    workdir = Path(tempfile.mkdtemp(prefix="piezo-hil-bench-"))
    result: dict[str, Any] = {}
    jobs: dict[str, Callable[[], dict[str, Any]]] = {
        "stages": lambda: bench_stages(workdir),
        "loop": lambda: bench_loop(workdir, args.seconds),
        "throughput": lambda: bench_throughput(workdir),
        "latency": lambda: bench_latency(workdir, args.commands),
        "recording": lambda: bench_recording(workdir, long_s),
        "analysis": lambda: bench_analysis(workdir, long_s),
        "startup": lambda: bench_startup(workdir),
    }
    failed: list[str] = []
    try:
        for part in PARTS:
            if part in parts:
                _log(f"part {part}")
                try:
                    result.update(jobs[part]())
                except Exception as err:  # one broken part must not hide the others
                    failed.append(part)
                    result.setdefault("errors", {})[part] = f"{type(err).__name__}: {err}"
                    _log(f"part {part} failed: {type(err).__name__}: {err}")
        if _ARM_FAULTS:
            result["arm_faults"] = list(_ARM_FAULTS)
        if "throughput" in parts and "throughput_samples_per_s" in result:
            exp = _experiment_rate(workdir)
            if exp is not None:
                result["throughput_experiment"] = exp
    finally:
        if args.keep:
            _log(f"kept {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
        _RUNS.clear()
        _ARM_FAULTS.clear()
    result["targets"] = TARGETS
    table = format_table(result)
    if args.json:
        print(table, file=sys.stderr)
        print(json.dumps(result, indent=2, default=float))
    else:
        print(table)
        for part, err in result.get("errors", {}).items():
            print(f"{part}: {err}")
    verdicts = [row[-1] for row in _rows(result)]
    return 1 if failed or "FAIL" in verdicts else 0
