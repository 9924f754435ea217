"""The remote driver against a real plant server over Zenoh on loopback (thread and subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.remote import (
    FLAG_GAP_FILLED,
    HEADER,
    RemoteDriver,
    decode_header,
    encode_plant_block,
    plant_key,
)
from piezo_hil.edges.driver import Driver
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ConfigError, DriverError
from piezo_hil.service.plant import PlantServer
from piezo_hil.service.plant import load_plant_options
from piezo_hil.testing import free_port as _free_port
from piezo_hil.service.zenoh_session import open_session

FS = 20_000.0
BLOCK = 20
ROOT = Path(__file__).resolve().parent.parent


def _wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def _drive(u: np.ndarray, n_blocks: int) -> np.ndarray:
    """A voltage sequence exercising hysteresis and dynamics: steps and a sine."""
    t = np.arange(n_blocks * BLOCK) / FS
    return 20.0 * np.sin(2 * np.pi * 50.0 * t) + np.where(t > t[-1] / 2, 10.0, 0.0) + u


def _run(drv, u: np.ndarray, start: int = 0) -> np.ndarray:
    y = np.empty_like(u)
    for i in range(0, u.shape[0], BLOCK):
        drv.write_block(start + i, u[i:i + BLOCK])
        drv.read_block(start + i, y[i:i + BLOCK])
    return y


@pytest.fixture
def plant(request):
    """A plant server hosting the sim driver, in this process, on a free port and its own rig."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    rig = f"t{os.getpid()}_{request.node.name[-24:]}".replace("[", "_").replace("]", "_").replace("-", "_")
    session = open_session(listen=[endpoint])
    server = PlantServer(load_driver("sim", {}), session, rig)
    server.start()
    server.endpoint = endpoint
    server.session = session
    yield server
    server.stop()
    session.close()


@pytest.fixture
def remote(plant):
    drv = load_driver("remote", {"rig": plant.rig, "connect": [plant.endpoint], "open_timeout_s": 10.0,
                                 "block_timeout_ms": 2000.0})
    drv.open(FS, BLOCK)
    yield drv
    drv.close()


# --------------------------------------------------------------------------- codec and options


def test_block_codec_round_trip():
    y = np.array([1.5, np.nan, -3.25])
    payload = encode_plant_block(7, 1234567890123, y, FLAG_GAP_FILLED)
    assert len(payload) == HEADER.size + 3 * 8 == 48
    h = decode_header(payload)
    assert (h.itemsize, h.stream, h.first_sample, h.n, h.flags) == (8, 7, 1234567890123, 3, FLAG_GAP_FILLED)
    np.testing.assert_array_equal(np.frombuffer(payload, "<f8", 3, HEADER.size), y)
    h32 = decode_header(encode_plant_block(1, 0, y, itemsize=4))
    assert (h32.itemsize, h32.n) == (4, 3)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"PB\x01", "shorter than the 24-byte header"),
        (b"XX" + encode_plant_block(1, 0, np.zeros(2))[2:], "magic/version b'XX'/1"),
        (encode_plant_block(1, 0, np.zeros(2))[:-1], "n=2 samples of 8 bytes has 15 bytes of data, expected 16"),
        (encode_plant_block(1, 0, np.zeros(2))[:3] + b"\x03" + encode_plant_block(1, 0, np.zeros(2))[4:], "sample size 3"),
    ],
)
def test_block_codec_rejects(payload, match):
    with pytest.raises(ValueError, match=match):
        decode_header(payload)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"rig": "a/b"}, r"remote\.rig: rig='a/b' must be a non-empty key chunk"),
        ({"block_timeout_ms": 0}, r"remote\.block_timeout_ms: Input should be greater than 0"),
        ({"timeout": 1}, r"remote\.timeout: Extra inputs are not permitted"),
        ({"dtype": "int16"}, r"remote\.dtype: Input should be 'float64' or 'float32'"),
        ({"connect": [], "listen": []}, r"remote\.connect: give at least one endpoint"),
    ],
)
def test_options_errors(options, match):
    with pytest.raises(ConfigError, match=match):
        load_driver("remote", options)


def test_open_without_plant_names_the_key():
    drv = load_driver("remote", {"rig": "nobody_here", "connect": [f"tcp/127.0.0.1:{_free_port()}"],
                                 "open_timeout_s": 0.3})
    assert isinstance(drv, RemoteDriver) and isinstance(drv, Driver)
    with pytest.raises(DriverError, match=r"no plant liveliness token on piezo/nobody_here/plant/alive within 0.3 s"):
        drv.open(FS, BLOCK)
    assert drv.health().ok is False
    with pytest.raises(DriverError, match="not open"):
        drv.write_block(0, np.zeros(BLOCK))


# --------------------------------------------------------------------------- against the plant server


def test_round_trip_equals_the_sim_in_process(remote):
    assert remote.self_clocked is False
    u = _drive(np.zeros(400 * BLOCK), 400)
    y_remote = _run(remote, u)
    ref = load_driver("sim", {})
    ref.open(FS, BLOCK)
    y_ref = _run(ref, u)
    np.testing.assert_array_equal(y_remote, y_ref)
    assert np.nanmax(np.abs(y_ref)) > 5.0
    h = remote.health()
    assert h.ok, h.message
    d = h.details
    assert d["blocks"] == 400
    for name in ("lost_blocks", "late_blocks", "duplicate_blocks", "out_of_order_blocks", "plant_gap_blocks"):
        assert d[name] == 0, name
    assert d["round_trip_us_max"] >= d["round_trip_us_mean"] > 0.0
    assert d["plant"]["driver"] == "sim"


def test_float32_wire(plant):
    drv = load_driver("remote", {"rig": plant.rig, "connect": [plant.endpoint], "dtype": "float32",
                                 "block_timeout_ms": 2000.0})
    drv.open(FS, BLOCK)
    try:
        u = _drive(np.zeros(50 * BLOCK), 50)
        y_remote = _run(drv, u)
    finally:
        drv.close()
    ref = load_driver("sim", {})
    ref.open(FS, BLOCK)
    y_ref = _run(ref, u.astype(np.float32).astype(np.float64))  # the plant saw float32 voltages
    np.testing.assert_array_equal(y_remote, y_ref.astype(np.float32).astype(np.float64))


def test_stalled_plant_times_out_with_driver_error(plant):
    # generous timeouts: the blocks that must be answered may meet a VM stall
    drv = load_driver("remote", {"rig": plant.rig, "connect": [plant.endpoint], "block_timeout_ms": 500.0,
                                 "retry_timeout_ms": 200.0})
    drv.open(FS, BLOCK)
    try:
        _run(drv, np.zeros(5 * BLOCK))
        assert drv.request("stall", enabled=True) == {"ok": True, "stalled": True}
        drv.write_block(5 * BLOCK, np.zeros(BLOCK))
        with pytest.raises(DriverError, match=r"remote plant did not answer block 100 within 500 ms \(samples 100..119"):
            drv.read_block(5 * BLOCK, np.empty(BLOCK))
        h = drv.health()
        assert not h.ok and "did not answer block 100" in h.message
        assert h.details["lost_blocks"] == 1 and h.details["plant_alive"] is True
        # until the plant answers again, a block waits retry_timeout_ms only
        drv.write_block(6 * BLOCK, np.zeros(BLOCK))
        with pytest.raises(DriverError, match=r"did not answer block 120 within 200 ms"):
            drv.read_block(6 * BLOCK, np.empty(BLOCK))
        # the plant answers again: the loop continues (the plant bridges the lost block)
        drv.request("stall", enabled=False)
        y = _run(drv, np.zeros(2 * BLOCK), start=7 * BLOCK)
        assert np.isfinite(y).all()
        h = drv.health()
        assert h.ok and h.details["plant_gap_blocks"] == 1 and h.details["lost_blocks"] == 2
        # answered again: the full timeout is back
        drv.request("stall", enabled=True)
        drv.write_block(9 * BLOCK, np.zeros(BLOCK))
        with pytest.raises(DriverError, match=r"did not answer block 180 within 500 ms"):
            drv.read_block(9 * BLOCK, np.empty(BLOCK))
    finally:
        drv.close()


def test_answer_after_timeout_is_counted_late(plant):
    drv = load_driver("remote", {"rig": plant.rig, "connect": [plant.endpoint], "block_timeout_ms": 50.0})
    drv.open(FS, BLOCK)
    try:
        drv.request("stall", enabled=True)
        drv.write_block(0, np.zeros(BLOCK))
        with pytest.raises(DriverError, match="did not answer block 0 within 50 ms"):
            drv.read_block(0, np.empty(BLOCK))
        late = encode_plant_block(plant.stream, 0, np.zeros(BLOCK))
        plant.session.put(plant_key(plant.rig, "y"), late)
        assert _wait_for(lambda: drv.health().details["late_blocks"] == 1)
        plant.session.put(plant_key(plant.rig, "y"), late)  # a second copy is a duplicate
        assert _wait_for(lambda: drv.health().details["duplicate_blocks"] == 1)
    finally:
        drv.close()


def test_duplicates_out_of_order_stale_and_garbage_are_counted(plant, remote):
    _run(remote, np.zeros(2 * BLOCK))
    y_key = plant_key(plant.rig, "y")
    put = plant.session.put
    put(y_key, encode_plant_block(plant.stream, 0, np.zeros(BLOCK)))            # block 0 again: duplicate
    put(y_key, encode_plant_block(plant.stream ^ 1, 40, np.zeros(BLOCK)))       # another stream: stale
    put(y_key, b"not a block")                                            # garbage
    assert _wait_for(lambda: remote.health().details["bad_payloads"] == 1)
    d = remote.health().details
    assert (d["duplicate_blocks"], d["stale_blocks"]) == (1, 1)
    # two blocks outstanding, answered in reverse order
    remote.request("stall", enabled=True)
    remote.write_block(40, np.zeros(BLOCK))
    remote.write_block(60, np.zeros(BLOCK))
    put(y_key, encode_plant_block(plant.stream, 60, np.full(BLOCK, 6.0)))
    put(y_key, encode_plant_block(plant.stream, 40, np.full(BLOCK, 4.0)))
    y40, y60 = np.empty(BLOCK), np.empty(BLOCK)
    remote.read_block(40, y40)
    remote.read_block(60, y60)
    assert (y40[0], y60[0]) == (4.0, 6.0)
    assert remote.health().details["out_of_order_blocks"] == 1


def test_repeated_block_is_replayed_not_resimulated(plant, remote):
    u = _drive(np.zeros(3 * BLOCK), 3)
    _run(remote, u[:2 * BLOCK])
    y = np.empty(BLOCK)
    remote.write_block(BLOCK, u[BLOCK:2 * BLOCK])     # block 20 once more
    with pytest.raises(DriverError, match="was not written"):
        remote.read_block(0, y)
    assert _wait_for(lambda: remote.health().details["duplicate_blocks"] == 1)
    assert plant.stats["replayed_blocks"] == 1
    y_last = _run(remote, u[2 * BLOCK:], start=2 * BLOCK)
    ref = load_driver("sim", {})
    ref.open(FS, BLOCK)
    np.testing.assert_array_equal(y_last, _run(ref, u)[2 * BLOCK:])  # physics advanced once


def test_gap_holds_the_last_voltage(plant, remote):
    u = np.concatenate([np.full(BLOCK, 12.0), np.full(BLOCK, -7.0)])
    y = np.empty(BLOCK)
    remote.write_block(0, u[:BLOCK])
    remote.read_block(0, y)
    remote.write_block(3 * BLOCK, u[BLOCK:])          # samples 20..59 never sent
    remote.read_block(3 * BLOCK, y)
    assert remote.health().details["plant_gap_blocks"] == 1
    assert plant.stats["gap_samples"] == 2 * BLOCK
    ref = load_driver("sim", {})
    ref.open(FS, BLOCK)
    held = np.concatenate([np.full(3 * BLOCK, 12.0), np.full(BLOCK, -7.0)])
    np.testing.assert_array_equal(y, _run(ref, held)[3 * BLOCK:])


def test_plant_driver_error_is_forwarded(remote):
    _run(remote, np.zeros(BLOCK))
    reply = remote.request("inject", fault="read_error")
    assert reply["ok"] and reply["fault"]["kind"] == "read_error"
    remote.write_block(BLOCK, np.zeros(BLOCK))
    with pytest.raises(DriverError, match=r"remote plant failed block 20: sim: injected read_error on samples 20..39"):
        remote.read_block(BLOCK, np.empty(BLOCK))
    assert remote.health().ok is False
    assert remote.request("clear_faults") == {"ok": True}
    _run(remote, np.zeros(BLOCK), start=2 * BLOCK)
    assert remote.health().ok
    bad = remote.request("inject", fault="meltdown")
    assert not bad["ok"] and "meltdown" in bad["error"]
    assert "unknown operation 'nope'" in remote.request("nope")["error"]


def test_plant_restart_opens_a_new_stream_from_rest(plant, remote):
    u = np.full(10 * BLOCK, 20.0)
    _run(remote, u)
    plant.stop()
    assert _wait_for(lambda: not remote.health().details["plant_alive"])
    remote.write_block(10 * BLOCK, u[:BLOCK])
    with pytest.raises(DriverError, match="its liveliness token piezo/.*/plant/alive is gone"):
        remote.read_block(10 * BLOCK, np.empty(BLOCK))
    restarted = PlantServer(load_driver("sim", {}), plant.session, plant.rig)
    restarted.start()
    try:
        assert _wait_for(lambda: remote.health().details["plant_alive"])
        # blocks fail at once (not sent) while a helper thread opens the new stream
        k = 11 * BLOCK
        y0 = np.empty(BLOCK)
        deadline = time.monotonic() + 30.0
        while True:
            remote.write_block(k, u[:BLOCK])
            try:
                remote.read_block(k, y0)
                break
            except DriverError as exc:
                assert "remote plant restarted: block" in str(exc) and time.monotonic() < deadline
                k += BLOCK
                time.sleep(0.001)
        y = _run(remote, u[BLOCK:], start=k + BLOCK)
        assert remote.health().details["plant_restarts"] == 1 and remote.health().ok
        ref = load_driver("sim", {})
        ref.open(FS, BLOCK)
        np.testing.assert_array_equal(np.concatenate([y0, y]), _run(ref, u))  # a fresh plant, from rest
    finally:
        restarted.stop()


def test_close_releases_the_plant(plant, remote):
    _run(remote, np.zeros(BLOCK))
    stream = plant.stream
    assert stream is not None
    remote.close()
    assert _wait_for(lambda: plant.stream is None)
    assert remote.health().ok is False


def test_load_plant_options_resolves_config_relative_to_the_file(tmp_path):
    f = tmp_path / "plant.toml"
    f.write_text('config = "cantilever.toml"\nseed = 4\n[amplifier]\ngain_v_per_v = 1.02\n')
    opts = load_plant_options(f)
    assert opts == {"config": str(tmp_path / "cantilever.toml"), "seed": 4, "amplifier": {"gain_v_per_v": 1.02}}
    with pytest.raises(ConfigError, match="not valid TOML"):
        (tmp_path / "bad.toml").write_text("x = ")
        load_plant_options(tmp_path / "bad.toml")


# --------------------------------------------------------------------------- piezo-hil plant, a real process


def _start_plant(rig: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "piezo_hil.cli", "plant", "--rig", rig, "--listen", endpoint,
         "--config", str(ROOT / "configs" / "sim_cantilever.toml")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_plant_process_round_trip_then_sigterm_exits_cleanly():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    rig = f"proc{os.getpid()}a"
    proc = _start_plant(rig, endpoint)
    drv = load_driver("remote", {"rig": rig, "connect": [endpoint], "open_timeout_s": 60.0,
                                 "block_timeout_ms": 5000.0})
    try:
        drv.open(FS, BLOCK)
        u = _drive(np.zeros(200 * BLOCK), 200)
        y_remote = _run(drv, u)
        ref = load_driver("sim", {"config": str(ROOT / "configs" / "sim_cantilever.toml")})
        ref.open(FS, BLOCK)
        np.testing.assert_array_equal(y_remote, _run(ref, u))
        drv.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "stopped after 200 blocks" in err
    finally:
        drv.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_killed_plant_process_makes_read_block_raise():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    rig = f"proc{os.getpid()}b"
    proc = _start_plant(rig, endpoint)
    drv = load_driver("remote", {"rig": rig, "connect": [endpoint], "open_timeout_s": 60.0,
                                 "block_timeout_ms": 1000.0})
    try:
        drv.open(FS, BLOCK)
        _run(drv, np.zeros(20 * BLOCK))
        proc.kill()
        proc.wait(timeout=30)
        drv.write_block(20 * BLOCK, np.zeros(BLOCK))
        # at once if the token's loss was seen, else after the timeout
        with pytest.raises(DriverError, match=r"remote plant did not answer block 400 (within 1000 ms|\(its liveliness "
                                              r"token piezo/proc\d+b/plant/alive is gone\))"):
            drv.read_block(20 * BLOCK, np.empty(BLOCK))
        assert _wait_for(lambda: not drv.health().details["plant_alive"])
        assert drv.health().ok is False
    finally:
        drv.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_plant_refuses_a_request_with_a_key_given_twice(plant):
    """Issue 9, finding 12: the last "op" would have won."""
    replies = list(plant.session.get(plant_key(plant.rig, "ctl"), payload='{"op": "nope", "op": "clear_faults"}',
                                     timeout=5.0))
    reply = json.loads(replies[0].ok.payload.to_bytes())
    assert reply["ok"] is False and "duplicate key 'op' in a JSON object" in reply["error"], reply


def test_a_late_answer_gives_the_next_block_the_full_timeout_again(plant):
    """Issue 9, finding 13: a slow plant that answers an expired block is alive; with only
    retry_timeout_ms for the next blocks it would never catch up (every block expiring)."""
    drv = load_driver("remote", {"rig": plant.rig, "connect": [plant.endpoint], "block_timeout_ms": 300.0,
                                 "retry_timeout_ms": 5.0})
    drv.open(FS, BLOCK)
    try:
        assert drv.read_timeout_ms() == 300.0
        drv.request("stall", enabled=True)
        drv.write_block(0, np.zeros(BLOCK))
        with pytest.raises(DriverError, match="did not answer block 0 within 300 ms"):
            drv.read_block(0, np.empty(BLOCK))
        assert drv.read_timeout_ms() == 5.0  # a hung plant costs the loop retry_timeout_ms per block
        plant.session.put(plant_key(plant.rig, "y"), encode_plant_block(plant.stream, 0, np.zeros(BLOCK)))
        assert _wait_for(lambda: drv.health().details["late_blocks"] == 1)
        assert drv.read_timeout_ms() == 300.0
        drv.write_block(BLOCK, np.zeros(BLOCK))  # still stalled: it expires after the full timeout
        with pytest.raises(DriverError, match="did not answer block 20 within 300 ms"):
            drv.read_block(BLOCK, np.empty(BLOCK))
        assert drv.read_timeout_ms() == 5.0
    finally:
        drv.close()


def test_realtime_priority_is_inherited_by_threads_started_afterwards():
    """The daemon (pacing.realtime_priority) and the plant (--rt-priority) set it before their
    Zenoh sessions start, so the sessions' threads run under SCHED_FIFO too (finding 13)."""
    code = ("import os, threading; from piezo_hil.realtime import set_realtime_priority as s\n"
            "assert s(0) is None and os.sched_getscheduler(0) == os.SCHED_OTHER\n"
            "w = s(7)\n"
            "if w: print('WARN', w)\n"
            "else:\n"
            "    r = []; t = threading.Thread(target=lambda: r.append(os.sched_getscheduler(0))); t.start(); t.join()\n"
            "    print(r[0] == os.SCHED_FIFO, os.sched_getparam(0).sched_priority)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("WARN"):  # no root, CAP_SYS_NICE or rtprio limit here: the warning says so
        assert "realtime priority 7 (SCHED_FIFO) not granted" in out.stdout and "CAP_SYS_NICE" in out.stdout
    else:
        assert out.stdout.split() == ["True", "7"]


def test_the_shipped_remote_setup_runs_realtime_with_the_plant_told_so():
    from piezo_hil.edges.config import load_config

    cfg = load_config(ROOT / "configs" / "daemon_remote.toml")
    assert cfg.pacing.realtime_priority > 0
    header = (ROOT / "configs" / "daemon_remote.toml").read_text()
    assert f"piezo-hil plant --rt-priority {cfg.pacing.realtime_priority}" in header
