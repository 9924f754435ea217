"""Part ``console``: ``piezo-hil web`` with one headless browser attached to a 20 kHz daemon.

Three real-time daemons in turn, each armed and running the same sine for the same time:
without the console, with the console and one headless Chromium page showing a 1 s window,
and without again (the two runs without give the noise). Figures:

- the console process's CPU use (% of one core, from ``/proc/<pid>/stat`` over the window);
- sample-to-screen latency: from a telemetry block's arrival at a subscriber of this process
  to the console's receipt of the page's ``drawn`` report naming a sample of that block
  (the page reports after drawing; both times are ``CLOCK_MONOTONIC`` of this machine);
- frames drawn a second by the page, and the browser's own CPU use (Playwright's driver and
  Chromium, started at nice :data:`BROWSER_NICE`: in the lab the browser is on another machine);
- the daemon's loop lateness (p50, p99, max since its start, and late blocks in the window)
  with and without the console.

The browser is Debian's ``chromium`` driven by Playwright (as in the tests).
"""

from __future__ import annotations

import bisect
import json
import math
import os
import time
import urllib.request
from pathlib import Path
from typing import Any

from piezo_hil.bench.common import _config, _log, _pct
from piezo_hil.paths import config_path
from piezo_hil.bench.harness import _arm, _client, _command, _daemon, _TelemetryCounter
from piezo_hil.testing import ConsoleProcess, free_port

__all__ = ["bench_console", "CHROMIUM", "BROWSER_NICE"]

CHROMIUM = Path("/usr/bin/chromium")
"""The browser the part drives (Debian's ``chromium`` package)."""
BROWSER_NICE = 10
"""Niceness of the browser here: in the lab it runs on another machine; on the daemon's machine it
yields the CPU to the loop, as ``piezo-hil web`` itself does (:data:`piezo_hil.apps.web.server.NICE`)."""
RT_PRIORITY = 10
"""The daemon's SCHED_FIFO priority in the ``console_rt`` phases (as ``configs/daemon_remote.toml``)."""


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (from /proc's parent links)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _cpu_total_s(pids) -> float:
    total = 0.0
    for p in pids:
        try:
            total += _cpu_s(p)
        except (OSError, IndexError, ValueError):  # ended meanwhile
            pass
    return total


def _browser():
    """Playwright's driver and Chromium, started at the console's niceness (BROWSER_NICE)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise RuntimeError("the console part needs Playwright: pip install -e '.[test]'") from None
    if not CHROMIUM.exists():
        raise RuntimeError(f"the console part needs {CHROMIUM}: apt-get install -y chromium")
    old = os.getpriority(os.PRIO_PROCESS, 0)
    os.setpriority(os.PRIO_PROCESS, 0, old + BROWSER_NICE)  # inherited by the driver and the browser
    try:
        pw = sync_playwright().start()
        return pw, pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
    finally:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, old)
        except PermissionError:  # not root: this process stays niced, which only slows the bench
            pass


def _rt_config(workdir: Path, priority: int) -> Path:
    """The shipped daemon config with ``[pacing] realtime_priority`` set (SCHED_FIFO; root or CAP_SYS_NICE)."""
    text = config_path("daemon_sim.toml").read_text()
    assert "[pacing]\n" in text and 'model = "model_sim.json"' in text
    config = workdir / f"daemon_console_rt{priority}.toml"
    config.write_text(text.replace("[pacing]\n", f"[pacing]\nrealtime_priority = {priority}\n").replace(
        'model = "model_sim.json"', f'model = "{config_path("model_sim.json")}"'))
    return config


def _phase(workdir: Path, label: str, seconds: float, with_console: bool,
           config: Path | None = None) -> dict[str, Any]:
    rig = f"bench-console-{label}-{os.getpid()}"
    _log(f"console: daemon {label}, real time, armed, {seconds:g} s" + (" with the console and a browser"
                                                                          if with_console else ""))
    out: dict[str, Any] = {}
    with _daemon(workdir, rig, config=config) as d:
        c = _client(d)
        console = pw = browser = None
        try:
            counter = _TelemetryCounter(keep_times=True)
            sub = c.subscribe_telemetry(counter, raw=True)
            _arm(c, f"bench-console-{label}")
            _command(c, {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 10.0, "offset_um": 0.0,
                         "cycles": max(1.0, math.ceil((seconds + 30.0) * 10.0))})
            if with_console:
                console = ConsoleProcess(rig, d.endpoint, free_port(), log_path=workdir / f"{rig}-console.log")
                console.wait_serving(60)
                pw, browser = _browser()
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(console.url)
                deadline = time.monotonic() + 30.0
                while page.evaluate("window.piezoConsole ? window.piezoConsole.drawnSample() : -1") <= 0:
                    if time.monotonic() > deadline:
                        raise RuntimeError("the console page drew nothing within 30 s")
                    time.sleep(0.1)
                page.select_option("[data-testid=window]", "1")
                time.sleep(1.0)
            time.sleep(0.5)
            s1 = c.status()["loop"]
            browser_pids = _descendants(os.getpid()) - {d.pid} - ({console.pid} if console else set())
            cpu0, t0 = (_cpu_s(console.pid) if console else 0.0), time.monotonic()
            bcpu0 = _cpu_total_s(browser_pids)
            time.sleep(seconds)
            cpu1, t1 = (_cpu_s(console.pid) if console else 0.0), time.monotonic()
            bcpu1 = _cpu_total_s(browser_pids)
            s2 = c.status()["loop"]
            if console:
                with urllib.request.urlopen(f"http://127.0.0.1:{console.port}/api/stats?last=8192", timeout=10) as r:
                    stats = json.load(r)
                drawn = [(t, k) for t, k in stats["drawn"] if t0 <= t <= t1]
                firsts = sorted((counter.times or {}).keys())
                lat = []
                for t, k in drawn:
                    i = bisect.bisect_right(firsts, k) - 1
                    if i >= 0:
                        lat.append((t - counter.times[firsts[i]]) * 1e3)
                out.update(cpu_percent=100.0 * (cpu1 - cpu0) / (t1 - t0), latency_ms=_pct(lat),
                           browser_cpu_percent=100.0 * (bcpu1 - bcpu0) / (t1 - t0),
                           latency_samples=len(lat), frames_per_s=len(drawn) / (t1 - t0))
            _command(c, {"type": "disarm"})
            sub.close()
        finally:
            if browser is not None:
                browser.close()
            if pw is not None:
                pw.stop()
            if console is not None:
                console.stop()
            c.close()
    out["load_average"] = os.getloadavg()[0]
    out.update(lateness_us={k: s2["lateness_us"].get(k) for k in ("p50", "p99", "max")},
               late_blocks=int(s2["late_blocks"] - s1["late_blocks"]),
               lost_samples=int(s2["lost_samples"] - s1["lost_samples"]), seconds=seconds)
    return out


def bench_console(workdir: Path, seconds: float = 60.0) -> dict[str, Any]:
    """The console part: three daemons of ``seconds / 4`` (5 to 30 s) each, the middle one with the console;
    as root, the same three again with the daemon under SCHED_FIFO (``console_rt``: how a rig that shares
    its machine with a browser is run, ``[pacing] realtime_priority``)."""
    cfg = _config()
    phase_s = min(30.0, max(5.0, seconds / 4.0))
    before = _phase(workdir, "without-1", phase_s, False)
    with_console = _phase(workdir, "with", phase_s, True)
    after = _phase(workdir, "without-2", phase_s, False)
    out = {"console": {"sample_rate_hz": float(cfg.sample_rate_hz), "seconds": phase_s,
                       "with": with_console, "without": [before, after]}}
    if os.geteuid() == 0:
        rt = _rt_config(workdir, RT_PRIORITY)
        before = _phase(workdir, "rt-without-1", phase_s, False, rt)
        with_console = _phase(workdir, "rt-with", phase_s, True, rt)
        after = _phase(workdir, "rt-without-2", phase_s, False, rt)
        out["console_rt"] = {"sample_rate_hz": float(cfg.sample_rate_hz), "seconds": phase_s,
                             "realtime_priority": RT_PRIORITY, "with": with_console, "without": [before, after]}
    return out
