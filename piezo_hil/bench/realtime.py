"""Parts ``loop``, ``latency`` and ``startup``: the daemon in real time, against bare loops and bare Zenoh."""

from __future__ import annotations

import gc
import math
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from piezo_hil.testing import free_port
from piezo_hil.bench.common import _LATENESS_BIN_US, _LATENESS_BINS, _config, _log, _pct
from piezo_hil.bench.harness import _arm, _client, _command, _daemon, _TelemetryCounter

CHILDREN = Path(__file__).with_name("children")
"""The child programs, run by path so that they import only what they measure."""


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


def bench_loop(workdir: Path, seconds: float = 60.0) -> dict[str, Any]:
    """Real-time daemon for ``seconds`` between two bare loops of ``seconds / 2`` each."""
    cfg = _config()
    fs, n = float(cfg.sample_rate_hz), int(cfg.block_size)
    pace = (fs, n, float(cfg.pacing.spin_us), float(cfg.overrun.buffer_ms))
    _log(f"loop: bare loop {seconds / 2:g} s")
    first = bare_loop(seconds / 2, *pace)
    rig = f"bench-loop-{os.getpid()}"
    _log(f"loop: daemon, real time, armed, {seconds:g} s")
    with _daemon(workdir, rig) as d:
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


def bench_latency(workdir: Path, commands: int = 400) -> dict[str, Any]:
    """Command round trip and effect at 20 kHz real time, and a bare Zenoh query round trip."""
    from piezo_hil.service.zenoh_session import open_session

    cfg = _config()
    fs, n = float(cfg.sample_rate_hz), int(cfg.block_size)
    rng = random.Random(5)
    rig = f"bench-lat-{os.getpid()}"
    sent, replies, effects = [], [], []
    _log(f"latency: {commands} step commands to a real-time daemon")
    with _daemon(workdir, rig) as d:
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
    port = free_port()
    ep, k = f"tcp/127.0.0.1:{port}", f"bench/ping-{os.getpid()}"
    ping = subprocess.Popen([sys.executable, str(CHILDREN / "child_ping.py"), ep, k], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE,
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
    from piezo_hil.service.zenoh_session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(listen=[ep])
    serve, bare = [], []
    try:
        for i in range(launches + 1):  # the first one warms the numba cache
            rig = f"bench-start-{os.getpid()}-{i}"
            t = _time_to_token(session, f"piezo/{rig}/alive", lambda: _daemon(workdir, rig, connect=ep),
                               lambda d: d.stop(60.0, check=False))
            if t is None:
                raise RuntimeError(f"daemon {rig} never declared its liveliness token")
            if i > 0:
                serve.append(t)
        for i in range(launches):
            key = f"bench/token-{os.getpid()}-{i}"

            def start(key=key):
                child = [sys.executable, str(CHILDREN / "child_token.py"), f"tcp/127.0.0.1:{free_port()}", ep, key]
                return subprocess.Popen(child, stdin=subprocess.PIPE)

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
