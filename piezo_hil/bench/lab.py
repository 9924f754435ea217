"""Part ``lab``: rigs behind ``piezo-hil router`` against the same rigs peer-to-peer, in one run.

Four daemons (real time, 20 kHz, armed, recording; the shipped config with
``overrun.action = "resync"``, so a stall is counted as lost samples instead of a fault) connect
to a router on loopback and also listen on their own port. Measured, each through the router and, as the baseline,
straight to the daemon, interleaved or at the same time:

- command round trip (``step`` commands, alternating router / direct);
- telemetry completeness: the samples received of every sample each rig made in a window
  (by the daemons' own sample counters), one subscriber through the router and one direct;
  when 4 rigs do not all arrive (or a daemon loses samples), the same with one rig fewer,
  down to the largest count that does;
- the router's CPU (``/proc``, % of one core) over that window;
- router restart (SIGKILL, started again), three times: samples lost by the rigs (their
  counters, read directly) in the 5 s from the kill, against the 5 s just before each kill
  (on a shared machine the loop loses samples without any restart too), and the longest time
  from the new router's launch to telemetry of every rig, against the router's own start-up
  (launch to its serving line).
"""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path
from typing import Any

from piezo_hil.bench.common import _log, _pct
from piezo_hil.bench.harness import _arm, _command, _daemon
from piezo_hil.paths import config_path
from piezo_hil.testing import RouterProcess, free_port

__all__ = ["bench_lab", "SampleSets"]


class SampleSets:
    """The first sample of every telemetry block received, per rig (a Zenoh callback, thread safe)."""

    def __init__(self) -> None:
        self.blocks: dict[str, dict[int, int]] = {}
        self.first_seen: dict[str, float] = {}
        self._lock = threading.Lock()

    def callback(self, rig: str):
        from piezo_hil.edges.telemetry import peek_block

        self.blocks.setdefault(rig, {})

        def on_block(payload: bytes) -> None:
            k, _, n = peek_block(payload)
            with self._lock:
                self.blocks[rig][k] = n
                self.first_seen.setdefault(rig, time.monotonic())
        return on_block

    def received(self, rig: str, start: int, stop: int) -> int:
        """Samples in ``[start, stop)`` received."""
        with self._lock:
            items = list(self.blocks[rig].items())
        return sum(max(0, min(k + n, stop) - max(k, start)) for k, n in items)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _window(direct: dict, rigs: list[str], via: SampleSets, p2p: SampleSets, router_pid: int,
            seconds: float) -> dict[str, Any]:
    s1 = {r: direct[r].status()["loop"] for r in rigs}
    cpu0, t0 = _cpu_s(router_pid), time.monotonic()
    time.sleep(seconds)
    cpu1, t1 = _cpu_s(router_pid), time.monotonic()
    s2 = {r: direct[r].status()["loop"] for r in rigs}
    time.sleep(0.5)  # the window's last blocks in flight
    made = {r: s2[r]["sample"] - s1[r]["sample"] for r in rigs}
    got = {r: via.received(r, s1[r]["sample"], s2[r]["sample"]) for r in rigs}
    got_p2p = {r: p2p.received(r, s1[r]["sample"], s2[r]["sample"]) for r in rigs}
    return {
        "rigs": len(rigs),
        "seconds": seconds,
        "completeness": sum(got.values()) / max(1, sum(made.values())),
        "p2p_completeness": sum(got_p2p.values()) / max(1, sum(made.values())),
        "per_rig": {r: got[r] / max(1, made[r]) for r in rigs},
        "lost_samples": sum(s2[r]["lost_samples"] - s1[r]["lost_samples"] for r in rigs),
        "late_blocks": sum(s2[r]["late_blocks"] - s1[r]["late_blocks"] for r in rigs),
        "router_cpu_percent": 100.0 * (cpu1 - cpu0) / (t1 - t0),
    }


def bench_lab(workdir: Path, rigs: int = 4, commands: int = 200, seconds: float = 10.0,
              restarts: int = 3) -> dict[str, Any]:
    """Router against peer-to-peer: round trip, completeness, router CPU, router restart."""
    from piezo_hil.service.client import Client

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    names = [f"bench-lab{i}-{os.getpid()}" for i in range(rigs)]

    def start_router(i: int) -> RouterProcess:
        r = RouterProcess(None, "--listen", endpoint, log_path=workdir / f"router{i}.log")
        r.wait_serving(60)
        return r

    _log(f"lab: a router and {rigs} real-time daemons behind it")
    load = os.getloadavg()[0]
    routers = [start_router(0)]
    # the shipped config, but a stall beyond overrun.buffer_ms is counted and resynchronised, not
    # a fault: the part counts lost samples on a shared machine instead of stopping at the first
    text = config_path("daemon_sim.toml").read_text()
    assert 'action = "fault"' in text and 'model = "model_sim.json"' in text
    config = workdir / "daemon_lab_bench.toml"
    config.write_text(text.replace('action = "fault"', 'action = "resync"').replace(
        'model = "model_sim.json"', f'model = "{config_path("model_sim.json")}"'))
    daemons = {n: _daemon(workdir, n, connect=endpoint, config=config) for n in names}
    clients: list[Any] = []
    try:
        direct = {n: d.client() for n, d in daemons.items()}
        clients += direct.values()
        via = {n: Client(n, endpoint) for n in names}
        clients += via.values()
        via_sets, p2p_sets = SampleSets(), SampleSets()
        subs = [via[n].subscribe_telemetry(via_sets.callback(n), raw=True) for n in names]
        subs += [direct[n].subscribe_telemetry(p2p_sets.callback(n), raw=True) for n in names]
        for n in names:
            _arm(direct[n], "bench-lab")
        time.sleep(0.5)

        _log(f"lab: {commands} commands, alternating through the router and direct")
        rng = random.Random(14)
        rtt: dict[str, list[float]] = {"router": [], "p2p": []}
        for i in range(commands):
            for how, c in (("router", via[names[0]]), ("p2p", direct[names[0]])):
                t0 = time.perf_counter()
                _command(c, {"type": "step", "target_um": 1.0 if i % 2 else -1.0})
                rtt[how].append((time.perf_counter() - t0) * 1e3)
                time.sleep(rng.uniform(0.005, 0.02))

        windows = []
        active = list(names)
        while active:
            _log(f"lab: telemetry of {len(active)} rigs for {seconds:g} s")
            w = _window(direct, active, via_sets, p2p_sets, routers[-1].pid, seconds)
            windows.append(w)
            if (w["completeness"] >= 1.0 and w["lost_samples"] == 0) or len(active) == 1:
                break
            gone = active.pop()
            _command(direct[gone], {"type": "disarm"})
            daemons[gone].stop(30.0, check=False)

        _log(f"lab: the router killed and started again ({restarts} times), each against the same time "
             "without a restart")
        span_s = 5.0
        lost, baseline_lost, startup, from_spawn = 0, 0, [], []

        def lost_now() -> int:
            return sum(direct[n].status()["loop"]["lost_samples"] for n in active)

        for i in range(restarts):
            l0 = lost_now()
            time.sleep(span_s)
            l1 = lost_now()
            t_kill = time.monotonic()
            routers[-1].kill()
            time.sleep(1.0)
            restarted = SampleSets()
            t_spawn = time.monotonic()
            routers.append(start_router(len(routers)))
            t_serving = time.monotonic()
            subs += [via[n].subscribe_telemetry(restarted.callback(n), raw=True) for n in active]
            deadline = time.monotonic() + 30.0
            while len(restarted.first_seen) < len(active) and time.monotonic() < deadline:
                time.sleep(0.01)
            back = [restarted.first_seen[n] for n in active if n in restarted.first_seen]
            startup.append(t_serving - t_spawn)
            if len(back) == len(active):
                from_spawn.append(max(back) - t_spawn)
            time.sleep(max(0.0, t_kill + span_s - time.monotonic()))
            lost += lost_now() - l1
            baseline_lost += l1 - l0
        for n in active:
            _command(direct[n], {"type": "disarm"})
        for s in subs:
            s.close()
    finally:
        for c in clients:
            c.close()
        for d in daemons.values():
            d.stop(30.0, check=False)
        for r in routers:
            r.stop(10.0, check=False)
    keeps_up = [w["rigs"] for w in windows if w["completeness"] >= 1.0 and w["lost_samples"] == 0]
    return {"lab": {
        "command_ms": {**_pct(rtt["router"]), "count": len(rtt["router"])},
        "p2p_command_ms": {**_pct(rtt["p2p"]), "count": len(rtt["p2p"])},
        "telemetry": windows,
        "largest_complete_rigs": max(keeps_up) if keeps_up else 0,
        "restart_lost_samples": lost,
        "restart_baseline_lost_samples": baseline_lost,
        "restart_window_s": span_s,
        "restarts": restarts,
        "restart_rigs": len(active),
        "reconnect_s": max(from_spawn) if len(from_spawn) == restarts else None,
        "router_startup_s": max(startup),
        "load_average": load,
    }}
