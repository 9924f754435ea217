"""Crash-safe recording: a daemon killed mid-run, a runs folder that cannot take a run, a disk that fills.

- SIGKILL of a real-time daemon while it records: the file (no footer) reads back with the
  mcap library's own ``NonSeekingReader`` + ROS 2 decoder, with :class:`RunFile` and with
  ``piezo-hil analyze``, up to at most about one chunk before the kill. The samples lost
  are measured against the telemetry received up to the kill.
- A runs folder that cannot be written (read-only, or too little free space): ``arm`` is
  refused with the cause, nothing is armed, the output stays at 0 V.
- A file system that fills during a run (``RLIMIT_FSIZE`` in the daemon process, the
  portable stand-in for a full disk): the loop faults with the cause, ramps to 0 V
  (checked sample by sample in the telemetry, since nothing more can be written), keeps
  serving, and the cleared fault is recorded in the next run.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from piezo_hil.edges import telemetry as T
from piezo_hil.edges.runfile import RunFile
from tests.conftest import (
    BLOCK,
    FS,
    ROOT,
    DaemonProcess,
    Observer,
    assert_limits,
    assert_ramped_to_zero,
    daemon_config,
    free_port,
    telemetry_arrays,
    wait_for,
)

V_MIN, V_MAX, SLEW = -45.0, 45.0, 400_000.0
RAMP_N = 400  # safety.ramp_ms = 20 ms at 20 kHz


@contextlib.contextmanager
def serving(tmp: Path, overrides: dict | None = None, telemetry: bool = False, preexec_fn=None):
    port = free_port()
    rig = f"cs{port}"
    daemon = DaemonProcess(daemon_config(tmp, rig, port, overrides), preexec_fn=preexec_fn)
    obs = None
    try:
        daemon.wait_serving()
        obs = Observer(port, rig, telemetry=telemetry)
        yield daemon, obs
    finally:
        if obs is not None:
            obs.close()
        if daemon.proc.poll() is None:
            daemon.stop()


# ----------------------------------------------------------------------------- kill -9


def read_with_mcap(path: str) -> tuple[list[int], list[int], str]:
    """``first_sample`` and sample count of every ``/samples`` message the mcap library decodes, and how it stopped."""
    from mcap.reader import NonSeekingReader
    from mcap_ros2.decoder import DecoderFactory

    firsts, counts = [], []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        try:
            for _, _, _, msg in reader.iter_decoded_messages(topics=["/samples"], log_time_order=False):
                firsts.append(int(msg.first_sample))
                counts.append(len(msg.voltage_v))
        except Exception as exc:  # the cut: an unfinished chunk, no footer
            return firsts, counts, f"{type(exc).__name__}: {exc}"
    return firsts, counts, "complete"


def test_kill_9_mid_run_loses_at_most_about_one_chunk(tmp_path):
    with serving(tmp_path, telemetry=True) as (daemon, obs):
        arm = obs.send({"type": "arm", "label": "killed"})
        assert arm["ok"], arm
        assert obs.send({"type": "sine", "amplitude_um": 6.0, "frequency_hz": 7.0, "offset_um": 2.0,
                         "cycles": 100})["ok"]
        wait_for(lambda: obs.telemetry and T.peek_block(obs.telemetry[-1])[0] > arm["sample"] + 2.5 * FS,
                 what="2.5 s of the run")
        # near the worst case: kill just before the next chunk is due, 0.65 s after one reached the file
        size = os.stat(arm["run"]).st_size
        wait_for(lambda: os.stat(arm["run"]).st_size != size, step_s=0.002, what="a chunk written")
        time.sleep(0.65)
        daemon.kill()
        time.sleep(0.3)  # telemetry in flight
        tel = telemetry_arrays(obs.telemetry)
    killed_at = int(tel["sample"][-1]) + 1  # the daemon had produced (at least) this many samples

    # the mcap library's own reader, as a crash leaves the file (no summary, no footer)
    firsts, counts, ending = read_with_mcap(arm["run"])
    assert ending != "complete", "a killed run has no footer"
    assert firsts and firsts[0] == arm["sample"]
    assert np.all(np.diff(firsts) == np.array(counts[:-1])), "messages contiguous"
    recorded_end = firsts[-1] + counts[-1]

    run = RunFile(arm["run"])
    s = run.read_samples()
    assert s["truncated"] and run.damage
    assert s["first_sample"] == arm["sample"] and s["first_sample"] + len(s["voltage_v"]) == recorded_end
    assert run.info()["label"] == "killed" and run.config()["rig"] == obs.rig
    assert_limits(s["voltage_v"], V_MIN, V_MAX, SLEW)
    # what was recorded is what was sent (float32 on both paths)
    i0 = int(np.searchsorted(tel["sample"], s["first_sample"]))
    n = len(s["voltage_v"])
    assert np.array_equal(tel["sample"][i0:i0 + n], np.arange(s["first_sample"], recorded_end))
    np.testing.assert_array_equal(tel["voltage_v"][i0:i0 + n], s["voltage_v"])
    np.testing.assert_array_equal(tel["deflection_um"][i0:i0 + n], s["deflection_um"])

    lost = killed_at - recorded_end
    from piezo_hil.edges.recording import default_chunk_bytes
    from piezo_hil.edges.telemetry import block_size_bytes

    m = run.info()["message_samples"]
    chunk_s = default_chunk_bytes(FS, m) // (block_size_bytes(m) + 31) * m / FS
    print(f"\nkill -9 after {(killed_at - arm['sample']) / FS:.2f} s of run: {len(s['voltage_v'])} samples read back, "
          f"{lost} lost ({lost / FS * 1000:.0f} ms; chunks of about {chunk_s:.2f} s); mcap reader stopped with "
          f"{ending[:60]}")
    assert 0 <= lost <= FS, f"{lost} samples lost, more than one chunk (~1 s)"

    # piezo-hil analyze reads it too, and says what was lost
    out = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "analyze", "--json", "--no-progress", arm["run"]],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["truncated"] is True and report["sample_count"] == len(s["voltage_v"])
    assert report["sines"], "the sine is analysed up to the cut"
    assert "warning" in out.stderr


# ----------------------------------------------------------------------------- a runs folder that cannot take a run


@contextlib.contextmanager
def tiny_mount(path: Path, options: str):
    """A tmpfs mounted at ``path`` (needs the privilege to mount: skipped otherwise)."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _assert_arm_refused(tmp_path: Path, runs: Path, message: str) -> None:
    with serving(tmp_path, {"runs_dir": str(runs)}) as (_, obs):
        reply = obs.send({"type": "arm", "label": "nowhere"})
        assert reply["ok"] is False and message in reply["error"] and str(runs) in reply["error"], reply
        status = obs.send({"type": "status"})
        assert status["state"] == "disarmed" and status["run"] is None and status["output_v"] == 0.0
        c = status["loop"]["commands"]
        assert c["invalid"] + c["refused"] >= 1, c  # counted (a run that cannot be prepared is invalid)
        refused = obs.send({"type": "step", "target_um": 5.0})
        assert refused["ok"] is False and "send arm first" in refused["error"]


def test_arm_refused_when_the_runs_folder_is_read_only(tmp_path):
    runs = tmp_path / "ro"
    if os.geteuid() == 0:  # root writes through permissions: a read-only file system it is
        with tiny_mount(runs, "ro,size=1m"):
            _assert_arm_refused(tmp_path, runs, "is not writable: Read-only file system")
    else:
        runs.mkdir()
        runs.chmod(0o500)
        try:
            _assert_arm_refused(tmp_path, runs, "is not writable: Permission denied")
        finally:
            runs.chmod(0o700)


def test_arm_refused_when_the_runs_folder_is_nearly_full(tmp_path):
    with tiny_mount(tmp_path / "small", "size=2m") as runs:
        _assert_arm_refused(tmp_path, runs, "MiB free, below the minimum of 100.0 MiB")


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # Python ignores SIGXFSZ: writes fail EFBIG
    return apply


def test_arm_refused_when_no_file_can_be_written(tmp_path):
    """No byte may be written (``RLIMIT_FSIZE`` 0): the portable stand-in for a full disk.

    Zenoh's shared-memory segment is a file too, so the session goes without it here.
    """
    with serving(tmp_path, {"zenoh": {"options": {"transport/shared_memory/enabled": False}}},
                 preexec_fn=_limit_file_size(0)) as (_, obs):
        reply = obs.send({"type": "arm"})
        assert reply["ok"] is False and "is not writable: File too large" in reply["error"], reply
        assert obs.send({"type": "status"})["state"] == "disarmed"


# ----------------------------------------------------------------------------- a disk that fills during a run


def test_a_run_whose_disk_fills_stops_safely_and_the_daemon_keeps_serving(tmp_path):
    limit = 1_000_000  # bytes: some seconds of a 20 kHz run with a sine (a hold compresses to ~0.5 byte/sample)
    with serving(tmp_path, telemetry=True, preexec_fn=_limit_file_size(limit)) as (daemon, obs):
        arm = obs.send({"type": "arm", "label": "filling"})
        assert arm["ok"], arm
        mark = obs.mark()
        assert obs.send({"type": "sine", "amplitude_um": 6.0, "frequency_hz": 13.0, "offset_um": 3.0,
                         "cycles": 700})["ok"]
        published = obs.wait_status(lambda s: s["state"] == "fault", timeout_s=60, what="the recording fault",
                                    since=mark)
        fault = published["fault"]
        assert fault["kind"] == "recording" and "File too large" in fault["cause"], fault
        assert Path(arm["run"]).stat().st_size == limit, "the file grew to the limit"
        # the output ramps to 0 V: nothing more can be recorded, so the telemetry shows it
        wait_for(lambda: T.peek_block(obs.telemetry[-1])[0] > fault["sample"] + BLOCK + RAMP_N + 2000,
                 what="telemetry past the ramp")
        tel = telemetry_arrays(obs.telemetry)
        i0 = int(np.searchsorted(tel["sample"], arm["sample"]))
        k = tel["sample"][i0:]
        assert np.array_equal(k, np.arange(k[0], k[0] + k.size)), "telemetry contiguous"
        samples = {"first_sample": int(k[0]), "voltage_v": tel["voltage_v"][i0:]}
        assert np.ptp(samples["voltage_v"][:fault["sample"] - k[0]]) > 10.0, "the sine moved the output"
        assert_ramped_to_zero(samples, fault["sample"], RAMP_N)
        assert_limits(samples["voltage_v"], V_MIN, V_MAX, SLEW, start_v=0.0)
        # keeps serving; the file reads back up to its last complete chunk
        status = obs.send({"type": "status"})
        assert status["state"] == "fault" and status["output_v"] == 0.0 and status["run"] is None
        assert "File too large" in (status["last_run_error"] or status["fault"]["cause"])
        run = RunFile(arm["run"])
        s = run.read_samples()
        assert s["truncated"] and s["first_sample"] == arm["sample"] and len(s["voltage_v"]) > 0.5 * FS
        np.testing.assert_array_equal(tel["voltage_v"][i0:i0 + len(s["voltage_v"])], s["voltage_v"])
        # the next run (a new file, below the limit again) records the fault it cleared
        again = obs.send({"type": "arm", "label": "after-full"})
        assert again["ok"], again
        assert obs.send({"type": "disarm"})["ok"]
        wait_for(lambda: (lambda r: not r.truncated)(RunFile(again["run"])), what="the next run closed")
        arm_event = next(e for e in RunFile(again["run"]).events() if e["event"] == "arm")
        assert arm_event["cleared_fault"]["kind"] == "recording"
        assert "File too large" in arm_event["cleared_fault"]["cause"]
        assert daemon.proc.poll() is None
    assert daemon.proc.returncode == 0, "".join(daemon.stderr)
