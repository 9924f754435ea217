"""Restart after a crash: SIGKILL mid-run, then the same daemon started again on the same port and folder.

- the crashed daemon's liveliness token goes with its session: a liveliness subscriber
  sees it deleted and a liveliness query finds nothing, before the restart;
- the restarted daemon serves disarmed at 0 V, with no run, no fault, and one token;
- the runs recorded before are untouched (same bytes): the one closed cleanly reads back
  complete, the one cut by the kill reads back truncated; ``piezo-hil runs`` lists both;
- a new run goes into a new file.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from piezo_hil.edges.runfile import RunFile
from piezo_hil.edges.runfile import list_runs
from piezo_hil.service.zenoh_session import open_session
from tests.conftest import FS, ROOT, DaemonProcess, Observer, closed_run, daemon_config, free_port, wait_for


def sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def alive_tokens(session, rig: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(f"piezo/{rig}/alive", timeout=2.0) if r.ok]


def test_restart_after_kill_9_is_clean_and_earlier_runs_are_intact(tmp_path):
    import zenoh

    port = free_port()
    rig = f"rs{port}"
    cfg = daemon_config(tmp_path, rig, port)
    runs = tmp_path / "runs"
    first = DaemonProcess(cfg)
    second = None
    watcher = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    token_events: list[str] = []
    sub = watcher.liveliness().declare_subscriber(
        f"piezo/{rig}/alive", lambda s: token_events.append("put" if s.kind == zenoh.SampleKind.PUT else "delete"),
        history=True)
    try:
        first.wait_serving()
        obs = Observer(port, rig)
        wait_for(lambda: alive_tokens(watcher, rig) == [f"piezo/{rig}/alive"], what="the token")
        # a run closed cleanly
        one = obs.send({"type": "arm", "label": "before-crash"})
        assert one["ok"], one
        assert obs.send({"type": "step", "target_um": 7.0})["ok"]
        time.sleep(0.3)
        assert obs.send({"type": "disarm"})["ok"]
        closed_run(one["run"])
        # a run cut by the crash
        two = obs.send({"type": "arm", "label": "crashed"})
        assert two["ok"], two
        assert obs.send({"type": "step", "target_um": 11.0})["ok"]
        wait_for(lambda: obs.send({"type": "status"})["sample"] > two["sample"] + 1.5 * FS, what="1.5 s of run")
        obs.close()
        t_kill = time.monotonic()
        first.kill()
        assert first.proc.returncode == -9
        wait_for(lambda: "delete" in token_events, timeout_s=30, what="the token's deletion", step_s=0.001)
        gone_s = time.monotonic() - t_kill
        assert alive_tokens(watcher, rig) == [], "no stale liveliness token after the crash"
        hashes = {one["run"]: sha256(one["run"]), two["run"]: sha256(two["run"])}

        t_start = time.monotonic()
        second = DaemonProcess(cfg)
        line = second.wait_serving()
        print(f"\nrestart: token deleted {gone_s * 1000:.0f} ms after SIGKILL; serving again "
              f"{time.monotonic() - t_start:.2f} s after the restart")
        wait_for(lambda: token_events.count("put") == 2, timeout_s=30, what="the new token")
        assert alive_tokens(watcher, rig) == [f"piezo/{rig}/alive"], "exactly one token, the new daemon's"
        assert "zenoh id" in line
        obs = Observer(port, rig)
        status = obs.send({"type": "status"})
        assert status["state"] == "disarmed" and not status["ramping"] and status["output_v"] == 0.0
        assert status["run"] is None and status["fault"] is None and status["last_fault"] is None
        assert status["sample"] < two["sample"] + 1.5 * FS, "a fresh loop, not the crashed one"
        assert status["loop"]["commands"]["received"] == 1, "a fresh daemon: this status is its first command"

        # the earlier runs: same bytes, readable
        for path, digest in hashes.items():
            assert sha256(path) == digest, f"{path} changed by the restart"
        a, b = RunFile(one["run"]), RunFile(two["run"])
        sa, sb = a.read_samples(), b.read_samples()
        assert not sa["truncated"] and sa["first_sample"] == one["sample"] and sa["voltage_v"][-1] == 0.0
        assert sb["truncated"] and sb["first_sample"] == two["sample"] and len(sb["voltage_v"]) >= 0.5 * FS
        assert np.all(sb["reference_um"][-1000:] == np.float32(11.0))
        listed = {r["path"]: r for r in list_runs(runs)}
        assert set(listed) == set(hashes)
        assert listed[one["run"]]["truncated"] is False and listed[two["run"]]["truncated"] is True
        out = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "runs", "--runs", str(runs)], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "before-crash" in out.stdout and "crashed" in out.stdout
        assert "complete" in out.stdout and "truncated" in out.stdout

        # a new run goes into a file of its own
        three = obs.send({"type": "arm", "label": "after-restart"})
        assert three["ok"], three
        assert three["run"] not in hashes
        assert obs.send({"type": "disarm"})["ok"]
        assert not closed_run(three["run"]).truncated
        assert len(list_runs(runs)) == 3 and all(sha256(p) == d for p, d in hashes.items())
        obs.close()
        rc = second.stop()
        assert rc == 0, "".join(second.stderr)
    finally:
        sub.undeclare()
        watcher.close()
        first.kill()
        if second is not None and second.proc.poll() is None:
            second.kill()
