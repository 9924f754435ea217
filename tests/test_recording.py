"""Tests of the MCAP run writer (piezo_hil.recording)."""

from __future__ import annotations

import datetime as dt
import json
import os
import resource
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap.reader import make_reader

from piezo_hil.errors import RecordingError
from piezo_hil.edges.recording import (
    JSON_SCHEMAS,
    TOPICS,
    RunWriter,
    check_writable,
    default_chunk_bytes,
    default_message_samples,
    json_dumps,
    run_path,
)
from piezo_hil.edges.runfile import RunFile
from piezo_hil.edges.telemetry import FLAG_ARMED
from piezo_hil.edges.telemetry import SAMPLE_BLOCK_SCHEMA_NAME
from piezo_hil.edges.telemetry import SIGNALS

mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

FS = 20000.0
RAW_BYTES_PER_SAMPLE = 4 * 4 + 1  # four float32 signals + one uint8 flag


def realistic(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Sine reference, compensated voltage, and a deflection with noise quantised to 10 nm."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    ref = 10.0 * np.sin(2 * np.pi * 5.0 * t)
    shaped = 10.0 * np.sin(2 * np.pi * 5.0 * (t - 2e-4))
    voltage = 2.5 * shaped + 0.3 * np.sin(2 * np.pi * 10.0 * t)
    deflection = np.round((ref + rng.normal(0.0, 0.05, n)) / 0.01) * 0.01
    flags = np.full(n, FLAG_ARMED, np.uint8)
    flags[rng.integers(0, n, n // 100)] |= 4
    return {"reference_um": ref, "shaped_um": shaped, "voltage_v": voltage, "deflection_um": deflection, "flags": flags}


def write_run(path, sig, *, first=0, block=20, **kwargs) -> RunWriter:
    kwargs.setdefault("rig", "rig1")
    kwargs.setdefault("label", "test")
    kwargs.setdefault("sample_rate_hz", FS)
    kwargs.setdefault("config", {"loop": {"block_size": block}})
    kwargs.setdefault("models", {"pi": {"weights": [1.0, 0.5]}})
    n = len(sig["flags"])
    with RunWriter(path, **kwargs) as w:
        for k in range(0, n, block):
            w.write_samples(first + k, *(sig[s][k : k + block] for s in (*SIGNALS, "flags")))
    return w


def test_standard_readers_decode_samples_and_json_channels(tmp_path):
    sig = realistic(23_456)
    path = tmp_path / "run.mcap"
    with RunWriter(path, rig="rig1", label="std", sample_rate_hz=FS, config={"a": 1}, models={"m": {"x": 2}}) as w:
        w.write_event({"event": "arm"}, sample=100)
        for k in range(0, 23_456, 20):
            w.write_samples(500 + k, *(sig[s][k : k + 20] for s in (*SIGNALS, "flags")))
            if k == 2000:
                w.write_command({"op": "set_shaper", "name": "zv"}, {"ok": True}, 500 + k)
                w.write_fault({"code": "sensor", "detail": "nan"}, sample=500 + k)
                w.write_stats({"late_blocks": np.int64(0), "max_lateness_us": np.float32(12.5)})
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert set(topics) == set(TOPICS)
        expected_first = 500
        parts = {s: [] for s in (*SIGNALS, "flags")}
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/samples"], log_time_order=False):
            assert schema.name == SAMPLE_BLOCK_SCHEMA_NAME and schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            assert decoded.first_sample == expected_first, "sample indices must be contiguous"
            assert decoded.sample_rate_hz == FS
            expected_first += len(decoded.reference_um)
            for s in SIGNALS:
                parts[s].append(np.asarray(getattr(decoded, s), np.float32))
            parts["flags"].append(np.frombuffer(bytes(decoded.flags), np.uint8))
        assert expected_first == 500 + 23_456
        for s in SIGNALS:
            np.testing.assert_array_equal(np.concatenate(parts[s]), sig[s].astype(np.float32))
        np.testing.assert_array_equal(np.concatenate(parts["flags"]), sig["flags"])

        json_messages = {}
        for schema, channel, message in reader.iter_messages(topics=list(JSON_SCHEMAS), log_time_order=False):
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            js = json.loads(schema.data)
            assert js["type"] == "object" and schema.name == JSON_SCHEMAS[channel.topic][0]
            json_messages.setdefault(channel.topic, []).append(json.loads(message.data))
        assert json_messages["/commands"] == [{"sample": 2500, "command": {"op": "set_shaper", "name": "zv"}, "reply": {"ok": True}}]
        assert json_messages["/faults"] == [{"code": "sensor", "detail": "nan", "sample": 2500}]
        assert json_messages["/stats"] == [{"late_blocks": 0, "max_lateness_us": 12.5}]
        assert json_messages["/events"] == [{"event": "arm", "sample": 100}]
        (config,) = json_messages["/config"]
        assert config["rig"] == "rig1" and config["label"] == "std" and config["sample_rate_hz"] == FS
        assert config["config"] == {"a": 1} and config["models"] == {"m": {"x": 2}}

        meta = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in reader.iter_metadata()}
    assert meta["piezo_hil.config"] == {"a": 1}
    assert meta["piezo_hil.models"] == {"m": {"x": 2}}
    assert meta["piezo_hil.run"]["rig"] == "rig1"
    assert meta["piezo_hil.run_end"] == {
        "first_sample": 500,
        "last_sample": 500 + 23_456 - 1,
        "sample_count": 23_456,
        "end_time_ns": meta["piezo_hil.run_end"]["end_time_ns"],
    }


def test_config_is_the_first_message_and_on_disk_before_any_sample(tmp_path):
    path = tmp_path / "run.mcap"
    w = RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={"k": [1, 2]}, models={})
    try:
        copy = tmp_path / "copy.mcap"
        copy.write_bytes(path.read_bytes())  # what a crash right now would leave
        run = RunFile(copy)
        assert run.config() == {"k": [1, 2]}
        assert run.truncated and run.summary()["sample_count"] == 0
        assert "not closed" in run.damage
    finally:
        w.close()


@pytest.mark.parametrize("background", [True, False])
def test_message_boundaries_independent_of_blocks(tmp_path, background):
    sig = realistic(1234)
    sizes = [7, 13, 250, 1, 333, 630]
    path = tmp_path / "run.mcap"
    with RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={}, models={}, message_samples=100, background=background) as w:
        k = 0
        while k < 1234:
            n = sizes[k % len(sizes)]
            w.write_samples(10 + k, *(sig[s][k : k + n] for s in (*SIGNALS, "flags")))
            k += n
            assert w.samples_written == min(k, 1234) and w.next_sample == 10 + min(k, 1234)
    blocks = list(RunFile(path).iter_blocks())
    assert [b["first_sample"] for b in blocks] == list(range(10, 1244, 100))
    assert [len(b["flags"]) for b in blocks] == [100] * 12 + [34]
    data = RunFile(path).read_samples()
    for s in SIGNALS:
        np.testing.assert_array_equal(data[s], sig[s].astype(np.float32))


def test_gap_overlap_and_unequal_lengths_raise(tmp_path):
    x = np.zeros(20)
    f = np.zeros(20, np.uint8)
    with RunWriter(tmp_path / "r.mcap", rig="r", label="l", sample_rate_hz=FS, config={}, models={}) as w:
        w.write_samples(20, x, x, x, x, f)
        with pytest.raises(RecordingError, match=r"starts at sample 60, expected 40 \(samples 40\.\.59 are missing\)"):
            w.write_samples(60, x, x, x, x, f)
        with pytest.raises(RecordingError, match="starts at sample 30, expected 40 .*overlaps 10 samples"):
            w.write_samples(30, x, x, x, x, f)
        with pytest.raises(RecordingError, match="unequal block lengths .*voltage_v 19"):
            w.write_samples(40, x, x, x[:19], x, f)
        w.write_samples(40, x, x, x, x, f)  # still usable after refused blocks
    assert RunFile(tmp_path / "r.mcap").summary()["sample_count"] == 40


def test_bytes_per_sample_at_most_raw_float32(tmp_path):
    n = 100_000  # 5 s at 20 kHz
    w = write_run(tmp_path / "run.mcap", realistic(n))
    per_sample = os.path.getsize(w.path) / n
    assert per_sample <= RAW_BYTES_PER_SAMPLE, f"{per_sample:.2f} B/sample on disk > {RAW_BYTES_PER_SAMPLE} raw"


def test_default_chunks_hold_at_most_about_one_second(tmp_path):
    n = 60_000
    w = write_run(tmp_path / "run.mcap", realistic(n))
    with open(w.path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 3
    assert all(c.compression == "zstd" for c in chunks)
    bound = default_chunk_bytes(FS, default_message_samples(FS))
    per_message = 17 * 1000 + 40 + 31
    for c in chunks:
        assert c.uncompressed_size <= bound + per_message
        assert c.uncompressed_size / RAW_BYTES_PER_SAMPLE <= FS, "a chunk must hold at most 1 s of samples"


def test_default_sizes_scale_with_the_sample_rate():
    assert default_message_samples(20000.0) == 1000
    assert default_message_samples(1000.0) == 50
    assert default_message_samples(5.0) == 1
    # At 1 kHz one second of messages is 20 * (50 * 17 + 71) bytes, below the 256 KiB bound.
    assert default_chunk_bytes(1000.0, 50) == 20 * (40 + 17 * 50 + 31)


def test_sync_and_background_write_identical_samples(tmp_path):
    sig = realistic(9_000)
    a = RunFile(write_run(tmp_path / "a.mcap", sig, background=True).path).read_samples()
    b = RunFile(write_run(tmp_path / "b.mcap", sig, background=False).path).read_samples()
    for s in (*SIGNALS, "flags"):
        np.testing.assert_array_equal(a[s], b[s])


def test_flush_puts_everything_on_disk(tmp_path):
    sig = realistic(3_000)
    path = tmp_path / "run.mcap"
    w = RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={}, models={})
    try:
        for k in range(0, 2_990, 10):
            w.write_samples(k, *(sig[s][k : k + 10] for s in (*SIGNALS, "flags")))
        w.flush()
        copy = tmp_path / "copy.mcap"
        copy.write_bytes(path.read_bytes())
    finally:
        w.close()
    data = RunFile(copy).read_samples()
    assert data["first_sample"] == 0 and len(data["flags"]) == 2_990 and data["truncated"]
    np.testing.assert_array_equal(data["deflection_um"], sig["deflection_um"][:2_990].astype(np.float32))


def test_kill_without_close_loses_at_most_one_second(tmp_path):
    """A process killed mid-run (no close, no atexit) leaves a readable file."""
    path = tmp_path / "crash.mcap"
    n = 70_000
    child = textwrap.dedent(
        f"""
        import os, sys
        import numpy as np
        from piezo_hil.edges.recording import RunWriter
        n = {n}
        x = (np.arange(n) % 977) * 0.01
        f = np.ones(n, np.uint8)
        w = RunWriter(sys.argv[1], rig="r", label="crash", sample_rate_hz={FS}, config={{}}, models={{}},
                      background=False)
        for k in range(0, n, 20):
            w.write_samples(k, x[k:k+20], x[k:k+20], x[k:k+20], x[k:k+20], f[k:k+20])
        os._exit(3)
        """
    )
    proc = subprocess.run([sys.executable, "-c", child, str(path)], capture_output=True, timeout=120)
    assert proc.returncode == 3, proc.stderr.decode()
    run = RunFile(path)
    data = run.read_samples()
    assert run.truncated and "not closed" in run.damage
    kept = len(data["flags"])
    assert data["first_sample"] == 0
    assert 0 < n - kept <= FS, f"lost {n - kept} samples, more than 1 s at 20 kHz"
    np.testing.assert_array_equal(data["voltage_v"], ((np.arange(kept) % 977) * 0.01).astype(np.float32))


def test_disk_full_at_open_is_a_recording_error():
    with pytest.raises(RecordingError, match="/dev/full failed: No space left on device") as info:
        RunWriter("/dev/full", rig="r", label="l", sample_rate_hz=FS, config={}, models={}, overwrite=True)
    assert info.value.errno == 28


@pytest.mark.parametrize("background", [True, False])
def test_write_error_mid_run_is_raised_and_file_stays_readable(tmp_path, background):
    """A file-size limit makes writes fail with EFBIG part-way, like a full disk."""
    path = tmp_path / "run.mcap"
    sig = realistic(20_000)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    w = RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={}, models={}, background=background)
    raised = None
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (120_000, hard))
        try:
            for rep in range(200):
                for k in range(0, 20_000, 20):
                    w.write_samples(rep * 20_000 + k, *(sig[s][k : k + 20] for s in (*SIGNALS, "flags")))
        except RecordingError as exc:
            raised = exc
        w.close()  # the error was already reported: close cleans up quietly
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)
    assert raised is not None, "writing past the file-size limit must raise"
    assert str(path) in str(raised) and "File too large" in str(raised)
    with pytest.raises(RecordingError, match="File too large"):
        w.write_event({"event": "after"})
    run = RunFile(path)
    data = run.read_samples()
    assert run.truncated and data["first_sample"] == 0 and len(data["flags"]) > 0
    reps = np.tile(sig["reference_um"].astype(np.float32), 10)[: len(data["flags"])]
    np.testing.assert_array_equal(data["reference_um"], reps)


def test_existing_file_and_closed_writer(tmp_path):
    path = tmp_path / "run.mcap"
    w = RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={}, models={})
    w.close()
    w.close()  # idempotent
    assert w.closed
    with pytest.raises(RecordingError, match="is closed"):
        w.write_stats({"x": 1})
    with pytest.raises(RecordingError, match="already exists"):
        RunWriter(path, rig="r", label="l", sample_rate_hz=FS, config={}, models={})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sample_rate_hz": 0.0}, r"sample_rate_hz=0\.0 must be a finite number > 0"),
        ({"compression": "gzip"}, r"compression='gzip' must be one of \['lz4', 'none', 'zstd'\]"),
        ({"message_samples": 0}, r"message_samples=0 must be an integer in \[1, "),
        ({"chunk_bytes": 10}, "chunk_bytes=10 must be an integer >= 1024"),
        ({"config": {"bad": object()}}, "config is not JSON-serialisable"),
    ],
)
def test_invalid_parameters(tmp_path, kwargs, match):
    base = {"rig": "r", "label": "l", "sample_rate_hz": FS, "config": {}, "models": {}}
    with pytest.raises(RecordingError, match=match):
        RunWriter(tmp_path / "r.mcap", **{**base, **kwargs})


def test_json_channels_are_strict_json(tmp_path):
    assert json_dumps({"a": float("nan"), "b": [np.float64("inf"), 1.5], "c": np.arange(2)}, "x") == '{"a":null,"b":[null,1.5],"c":[0,1]}'
    with pytest.raises(RecordingError, match="/events is not JSON-serialisable"):
        with RunWriter(tmp_path / "r.mcap", rig="r", label="l", sample_rate_hz=FS, config={}, models={}) as w:
            w.write_event({"x": object()})


def test_lz4_and_uncompressed_files_read_back(tmp_path):
    sig = realistic(5_000)
    for compression in ("lz4", "none"):
        w = write_run(tmp_path / f"{compression}.mcap", sig, compression=compression)
        np.testing.assert_array_equal(RunFile(w.path).read_samples()["shaped_um"], sig["shaped_um"].astype(np.float32))


def test_check_writable(tmp_path):
    free = check_writable(tmp_path / "new" / "runs")
    assert free > 0 and (tmp_path / "new" / "runs").is_dir()
    assert list((tmp_path / "new" / "runs").iterdir()) == [], "the probe file must be removed"
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(RecordingError, match=f"runs folder {blocker}/runs cannot be created: Not a directory"):
        check_writable(blocker / "runs")
    with pytest.raises(RecordingError, match=r"MiB free, below the minimum of .* MiB"):
        check_writable(tmp_path, min_free_bytes=2**62)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_check_writable_read_only_folder(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(RecordingError, match=f"runs folder {folder} is not writable: Permission denied"):
            check_writable(folder)
    finally:
        folder.chmod(0o700)


def test_check_writable_read_only_file_system():
    if not os.path.isdir("/proc/sys"):
        pytest.skip("no /proc")
    with pytest.raises(RecordingError, match="runs folder /proc/sys is not writable"):
        check_writable("/proc/sys", min_free_bytes=0)


def test_run_path_sorts_by_time_and_sanitises():
    t0 = dt.datetime(2024, 5, 6, 7, 8, 9, 123456, tzinfo=dt.timezone.utc)
    a = run_path("runs", "rig/1", "step 10 µm / zv!", t0)
    assert a.name == "20240506T070809.123Z_rig-1_step-10-m-zv.mcap"
    assert a.parent.name == "runs"
    later = run_path("runs", "rig-1", "a", t0 + dt.timedelta(milliseconds=1))
    much_later = run_path("runs", "rig-1", "a", t0 + dt.timedelta(days=400))
    assert sorted([much_later.name, later.name, a.name]) == [a.name, later.name, much_later.name]
    assert run_path("r", "", "..", 0.0).name == "19700101T000000.000Z_rig_run.mcap"
    tz = dt.timezone(dt.timedelta(hours=2))
    assert run_path("r", "x", "y", dt.datetime(2024, 1, 1, 2, 0, tzinfo=tz)).name.startswith("20240101T000000.000Z")
    assert len(run_path("r", "x", "y" * 500, t0).name) < 100


def test_full_queue_without_waiting_raises_instead_of_blocking(tmp_path):
    """put_timeout_s=0: a paced loop gets an error rather than a stall when the writer lags."""
    w = RunWriter(tmp_path / "r.mcap", rig="r", label="l", sample_rate_hz=FS, config={}, models={}, queue_messages=1, put_timeout_s=0)
    with pytest.raises(RecordingError, match=r"r.mcap cannot keep up: 1 messages queued"):
        for i in range(1_000_000):  # the writer thread cannot drain 1 message per put for long
            w.write_stats({"i": i})
    assert w.status()["error"] is not None
    w.close()
