"""Soak: a real-time 20 kHz daemon for at least 10 minutes, commanded continuously, runs cut and closed.

Opt-in (``pytest --soak`` or ``pytest -m soak``); ``PIEZO_HIL_SOAK_S`` sets the soaked time
(default 600 s, after a 60 s warm-up). While it runs, a client sends a command every
50 ms (steps, sines, trajectories, shaper and compensation changes, status), cuts the run
with ``run_start`` every 30 s and disarms / re-arms every 2 minutes; a subscriber takes
the telemetry. The daemon's resident memory (``VmRSS``) is sampled every 5 s.

Passes when: no sample lost (loop statistics), no fault, resident memory at the end within
5 % of the level after the warm-up, and every run file closed and readable, its samples
contiguous, cut runs adjacent (no gap between them). The figures are printed and written to
``soak.json`` in the test's temporary folder (the path is printed).
"""

from __future__ import annotations

import json
import os
import statistics
import threading
import time

import numpy as np
import pytest

from piezo_hil.edges.runfile import RunFile
from piezo_hil.edges.runfile import list_runs
from tests.conftest import FS, DaemonProcess, Observer, daemon_config, free_port

SOAK_S = float(os.environ.get("PIEZO_HIL_SOAK_S", "600"))
WARM_UP_S = 60.0

# A control for the machine: a separate process that sleeps 1 ms at a time and reports every
# gap over 20 ms (wall time, duration). A daemon overrun that coincides with one of these was
# the machine's (the VM or other jobs), not the daemon's.
_MONITOR = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
last = time.monotonic()
while last < end:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > 0.02:
        print(f"{time.time() - (now - last):.3f} {(now - last) * 1000:.1f}", flush=True)
    last = now
"""


def _cpu_times() -> list[int]:
    return [int(x) for x in open("/proc/stat").readline().split()[1:]]


class Commander(threading.Thread):
    """Sends a command every 50 ms; cuts runs every 30 s; disarms and re-arms every 2 min."""

    def __init__(self, obs: Observer, duration_s: float) -> None:
        super().__init__(daemon=True)
        self.obs, self.duration_s = obs, duration_s
        self.sent = 0
        self.refused: list[dict] = []
        self.runs: list[str] = []
        self.rearms = 0
        self.errors: list[str] = []
        self.stop = threading.Event()

    def _send(self, cmd: dict) -> dict:
        self.sent += 1
        reply = self.obs.send(cmd, timeout=10.0)
        if not reply.get("ok"):
            self.refused.append({"command": cmd, "reply": reply})
        return reply

    def run(self) -> None:
        rng = np.random.default_rng(20)
        t0 = time.monotonic()
        next_cut, next_rearm = t0 + 30.0, t0 + 120.0
        try:
            while not self.stop.is_set() and time.monotonic() - t0 < self.duration_s:
                now = time.monotonic()
                if now >= next_rearm:
                    next_rearm += 120.0
                    self._send({"type": "disarm"})
                    time.sleep(0.1)  # the 20 ms ramp to 0 V
                    arm = self._send({"type": "arm", "label": f"soak-{len(self.runs)}"})
                    if arm.get("ok"):
                        self.runs.append(arm["run"])
                        self.rearms += 1
                elif now >= next_cut:
                    next_cut += 30.0
                    cut = self._send({"type": "run_start", "label": f"soak-{len(self.runs)}"})
                    if cut.get("ok"):
                        self.runs.append(cut["run"])
                else:
                    r = rng.random()
                    if r < 0.5:
                        self._send({"type": "step", "target_um": float(rng.uniform(-12, 12))})
                    elif r < 0.65:
                        self._send({"type": "sine", "amplitude_um": float(rng.uniform(0.5, 5)),
                                    "frequency_hz": float(rng.uniform(1, 200)),
                                    "offset_um": float(rng.uniform(-5, 5)), "cycles": float(rng.uniform(1, 20))})
                    elif r < 0.75:
                        self._send({"type": "trajectory", "points_um": rng.uniform(-10, 10, 20).tolist(),
                                    "dt_s": 0.005})
                    elif r < 0.85:
                        self._send({"type": "shaper", "name": str(rng.choice(["zv", "zvd", "zvdd", "ei", "none"]))})
                    elif r < 0.9:
                        self._send({"type": "hysteresis_compensation", "enabled": bool(rng.random() < 0.8)})
                    else:
                        self._send({"type": "status"})
                time.sleep(0.05)
        except Exception as exc:  # reported by the test
            self.errors.append(f"{type(exc).__name__}: {exc}")


@pytest.mark.soak
@pytest.mark.timeout(int(SOAK_S + WARM_UP_S + 900))
def test_soak_real_time_20_khz(tmp_path):
    import subprocess
    import sys

    port = free_port()
    rig = f"soak{port}"
    daemon = DaemonProcess(daemon_config(tmp_path, rig, port))
    monitor = subprocess.Popen([sys.executable, "-c", _MONITOR, str(WARM_UP_S + SOAK_S + 30)],
                               stdout=subprocess.PIPE, text=True)
    load_start, cpu_start = os.getloadavg(), _cpu_times()
    rss: list[tuple[float, int]] = []
    telemetry_blocks = [0]
    try:
        daemon.wait_serving()
        obs = Observer(port, rig)
        sub = obs.client.subscribe_telemetry(lambda b: telemetry_blocks.__setitem__(0, telemetry_blocks[0] + 1),
                                             raw=True)
        arm = obs.send({"type": "arm", "label": "soak-0"})
        assert arm["ok"], arm
        commander = Commander(obs, WARM_UP_S + SOAK_S)
        commander.runs.append(arm["run"])
        commander.start()
        t0 = time.monotonic()
        while commander.is_alive():
            rss.append((time.monotonic() - t0, daemon.rss_kb()))
            commander.join(5.0)
            assert daemon.proc.poll() is None, "the daemon died"
        assert not commander.errors, commander.errors
        final = obs.send({"type": "status"})
        assert obs.send({"type": "disarm"})["ok"]
        time.sleep(0.5)
        sub.close()
        obs.close()
    finally:
        rc = daemon.stop(60)
        monitor.kill()
    load_end, cpu_end = os.getloadavg(), _cpu_times()
    machine_stalls = [tuple(float(x) for x in line.split()) for line in monitor.communicate()[0].splitlines()]
    cpu = [b - a for a, b in zip(cpu_start, cpu_end)]
    steal_percent = 100.0 * cpu[7] / sum(cpu) if len(cpu) > 7 and sum(cpu) else None
    assert rc == 0, "".join(daemon.stderr)

    loop = final["loop"]
    base = statistics.median(v for t, v in rss if WARM_UP_S <= t < WARM_UP_S + 30)
    end = statistics.median(v for _, v in rss[-6:])
    peak = max(v for _, v in rss)
    # every run: closed, readable, contiguous, and cut runs adjacent
    runs = sorted(list_runs(tmp_path / "runs"), key=lambda r: r["first_sample"])
    unreadable: list[str] = []
    faults: list[dict] = []
    total = 0
    for r in runs:
        f = RunFile(r["path"])
        expected = r["first_sample"]
        for block in f.iter_blocks():
            if block["first_sample"] != expected:
                unreadable.append(f"gap in {r['path']} at {expected}")
                break
            expected += len(block["flags"])
        if r.get("truncated") or r.get("damage") or f.truncated or expected != r["first_sample"] + r["sample_count"]:
            unreadable.append(f"{r['path']}: {r.get('damage')}")
        faults += f.faults()
        total += r["sample_count"]
    adjacent = sum(1 for a, b in zip(runs, runs[1:]) if b["first_sample"] == a["first_sample"] + a["sample_count"])
    figures = {
        "soak_s": SOAK_S, "warm_up_s": WARM_UP_S, "elapsed_s": loop["elapsed_s"], "samples": loop["sample"],
        "samples_per_s": loop["samples_per_s"], "lost_samples": loop["lost_samples"], "overruns": loop["overruns"],
        "late_blocks": loop["late_blocks"], "blocks": loop["blocks"],
        "worst_lateness_ms": loop["worst_lateness_us"] / 1e3,
        "lateness_us": loop["lateness_us"], "faults": loop["faults"], "commands_sent": commander.sent,
        "commands": loop["commands"], "refused": commander.refused[:5], "runs": len(runs), "adjacent_cuts": adjacent,
        "rearms": commander.rearms,
        "recorded_samples": total, "rss_kb_after_warm_up": base, "rss_kb_end": end, "rss_kb_peak": peak,
        "rss_change_percent": 100.0 * (end - base) / base, "telemetry_blocks": telemetry_blocks[0],
        "loadavg_start": load_start, "loadavg_end": load_end, "cpu_steal_percent": steal_percent,
        "machine_stalls_over_20ms": len(machine_stalls),
        "machine_stall_max_ms": max((d for _, d in machine_stalls), default=0.0),
        "machine_stalls_over_100ms": [x for x in machine_stalls if x[1] > 100.0],
        "faults_recorded": [{k: f.get(k) for k in ("kind", "cause", "time")} for f in faults],
        "unreadable_runs": unreadable, "rss_series": rss,
    }
    (tmp_path / "soak.json").write_text(json.dumps(figures, indent=1))
    summary = json.dumps({k: v for k, v in figures.items() if k != "rss_series"})
    print(f"\nsoak: {summary}\nfigures: {tmp_path / 'soak.json'}", flush=True)

    assert not unreadable, unreadable
    assert len(runs) == len(commander.runs), (len(runs), len(commander.runs))
    assert loop["lost_samples"] == 0 and loop["overruns"] == 0, (
        f"samples lost: {figures['faults_recorded']}; the machine monitor's stalls over 100 ms: "
        f"{figures['machine_stalls_over_100ms']}")
    assert loop["faults"] == 0 and final["last_fault"] is None, final["last_fault"]
    assert not commander.refused, commander.refused[:3]
    assert abs(end - base) <= 0.05 * base, f"resident memory {base} kB after warm-up, {end} kB at the end"
    assert adjacent == len(runs) - 1 - commander.rearms, "runs cut by run_start are adjacent (no gap)"
    assert loop["elapsed_s"] >= SOAK_S and loop["samples_per_s"] == pytest.approx(FS, rel=1e-3)
