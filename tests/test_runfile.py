"""Tests of the crash-tolerant run reader (piezo_hil.runfile)."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from piezo_hil.errors import RecordingError
from piezo_hil.edges.recording import RunWriter
from piezo_hil.edges.runfile import MCAP_MAGIC
from piezo_hil.edges.runfile import RunFile
from piezo_hil.edges.runfile import list_runs
from piezo_hil.edges.telemetry import SIGNALS
from piezo_hil.edges.telemetry import decode_block

FS = 20000.0
N = 60_000  # 3 s at 20 kHz: four data chunks with the default chunk size


def _signals(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    t = np.arange(n) / FS
    ref = 5.0 * np.sign(np.sin(2 * np.pi * 2.0 * t))
    return {
        "reference_um": ref,
        "shaped_um": 0.5 * ref,
        "voltage_v": 2.0 * ref,
        "deflection_um": np.round((ref + rng.normal(0, 0.05, n)) / 0.01) * 0.01,
        "flags": (np.arange(n) % 3).astype(np.uint8),
    }


@pytest.fixture(scope="module")
def sig():
    return _signals(N)


@pytest.fixture(scope="module")
def run_file(tmp_path_factory, sig):
    path = tmp_path_factory.mktemp("runs") / "20240101T000000.000Z_rig1_steps.mcap"
    with RunWriter(path, rig="rig1", label="steps", sample_rate_hz=FS, config={"block": 20}, models={"pi": {"n": 15}}) as w:
        w.write_event({"event": "arm"}, sample=1000, log_time_ns=5)
        for k in range(0, N, 20):
            w.write_samples(1000 + k, *(sig[s][k : k + 20] for s in (*SIGNALS, "flags")))
            if k == 20_000:
                w.write_command({"op": "shaper", "name": "zvd"}, {"ok": True}, 1000 + k)
                w.write_fault({"code": "late"}, sample=1000 + k)
            if k % 10_000 == 0:
                w.write_stats({"blocks": k // 20})
    return path


def _chunks(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def _assert_prefix(data, sig, first=1000):
    n = len(data["flags"])
    assert data["first_sample"] == (first if n else None)
    for s in SIGNALS:
        np.testing.assert_array_equal(data[s], sig[s][:n].astype(np.float32), err_msg=s)
    np.testing.assert_array_equal(data["flags"], sig["flags"][:n])
    return n


def test_intact_file_reads_everything(run_file, sig):
    run = RunFile(run_file)
    assert not run.truncated and run.damage is None
    data = run.read_samples()
    assert _assert_prefix(data, sig) == N
    assert data["sample_rate_hz"] == FS and not data["truncated"]
    assert run.config() == {"block": 20}
    assert run.models() == {"pi": {"n": 15}}
    info = run.info()
    assert (info["rig"], info["label"], info["format_version"]) == ("rig1", "steps", 1)


def test_json_channels_with_log_times_and_samples(run_file):
    run = RunFile(run_file)
    (cmd,) = run.commands()
    assert cmd["sample"] == 21_000 and cmd["command"] == {"op": "shaper", "name": "zvd"} and cmd["reply"] == {"ok": True}
    assert isinstance(cmd["log_time_ns"], int) and cmd["log_time_ns"] > 0
    assert run.faults() == [{"log_time_ns": run.faults()[0]["log_time_ns"], "code": "late", "sample": 21_000}]
    assert run.events() == [{"log_time_ns": 5, "event": "arm", "sample": 1000}]
    assert [s["blocks"] for s in run.stats()] == [0, 500, 1000, 1500, 2000, 2500]
    meta = run.metadata()
    assert meta["piezo_hil.config"] == {"block": 20} and meta["piezo_hil.run_end"]["sample_count"] == N


def test_summary_of_a_closed_file(run_file):
    s = RunFile(run_file).summary()
    assert s["rig"] == "rig1" and s["label"] == "steps" and s["sample_rate_hz"] == FS
    assert (s["first_sample"], s["last_sample"], s["sample_count"]) == (1000, 1000 + N - 1, N)
    assert s["duration_s"] == pytest.approx(N / FS, abs=1 / FS)
    assert s["truncated"] is False and s["damage"] is None
    assert s["size_bytes"] == run_file.stat().st_size


def _samples_per_chunk(path):
    """Samples in each chunk of an intact file, read with mcap's own chunk parser."""
    counts, channels = [], {}
    with open(path, "rb") as f:
        for index in _chunks(path):
            f.seek(index.chunk_start_offset + 9)
            records = breakup_chunk(Chunk.read(ReadDataStream(f)))
            channels.update({r.id: r.topic for r in records if isinstance(r, Channel)})
            counts.append(
                sum(len(decode_block(r.data)["flags"]) for r in records if isinstance(r, Message) and channels[r.channel_id] == "/samples")
            )
    return counts


@pytest.mark.parametrize("where", [0.01, 0.5, 0.99])
@pytest.mark.parametrize("which", [1, 2, -1])
def test_cut_inside_a_chunk_reads_all_complete_chunks(tmp_path, run_file, sig, which, where):
    data = run_file.read_bytes()
    chunks = _chunks(run_file)
    per_chunk = _samples_per_chunk(run_file)
    assert sum(per_chunk) == N and len(chunks) >= 4
    k = which % len(chunks)
    c = chunks[k]
    cut_at = c.chunk_start_offset + 9 + int((c.chunk_length - 9) * where)
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut_at])
    run = RunFile(path)
    got = run.read_samples()
    n = _assert_prefix(got, sig)
    assert n == sum(per_chunk[:k]), "every complete chunk is read"
    assert N - n == sum(per_chunk[k:]) and per_chunk[k] <= FS, "at most the cut chunk (<= 1 s) is lost, plus what followed"
    assert run.truncated and got["truncated"]
    assert run.damage == (
        f"cut.mcap: file ends inside a chunk record (at byte {c.chunk_start_offset}, "
        f"{cut_at - c.chunk_start_offset - 9} of {c.chunk_length - 9} bytes present) "
        f"{f'after sample {1000 + n - 1}' if n else 'before any sample'}; the last incomplete chunk was lost"
    )
    assert run.summary()["sample_count"] == n and run.summary()["truncated"]


def test_cut_at_a_chunk_boundary_says_the_file_was_not_closed(tmp_path, run_file, sig):
    chunks = _chunks(run_file)
    path = tmp_path / "boundary.mcap"
    path.write_bytes(run_file.read_bytes()[: chunks[2].chunk_start_offset])
    run = RunFile(path)
    n = _assert_prefix(run.read_samples(), sig)
    assert n == sum(_samples_per_chunk(run_file)[:2])
    assert run.truncated
    assert run.damage == (
        f"boundary.mcap: file ends after sample {1000 + n - 1} without a summary or footer: the recording "
        "was not closed, and samples not yet written when it stopped were lost"
    )


def test_cut_inside_the_header_and_first_chunk(tmp_path, run_file):
    data = run_file.read_bytes()
    path = tmp_path / "tiny.mcap"
    path.write_bytes(data[:12])
    run = RunFile(path)
    assert run.truncated and "file ends inside a record header at byte 8 before any sample" in run.damage
    assert run.read_samples()["first_sample"] is None
    with pytest.raises(RecordingError, match="not a piezo-hil run file"):
        run.config()


def test_corrupt_chunk_stops_with_a_clear_message(tmp_path, run_file, sig):
    data = bytearray(run_file.read_bytes())
    chunk = _chunks(run_file)[2]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    run = RunFile(path)
    got = run.read_samples()
    n = _assert_prefix(got, sig)
    assert n == sum(_samples_per_chunk(run_file)[:2])
    assert run.truncated
    assert run.damage.startswith(f"corrupt.mcap: the chunk at byte {chunk.chunk_start_offset} is corrupt (")
    assert run.damage.endswith(f"reading stopped after sample {1000 + n - 1}, the rest of the file was not read")


def test_read_samples_range_and_iter_blocks(run_file, sig):
    run = RunFile(run_file)
    part = run.read_samples(start=2500, stop=4321)
    assert part["first_sample"] == 2500 and len(part["flags"]) == 4321 - 2500
    np.testing.assert_array_equal(part["voltage_v"], sig["voltage_v"][1500:3321].astype(np.float32))
    blocks = run.iter_blocks(start=2500, stop=4321)
    assert [b["first_sample"] for b in blocks] == [2000, 3000, 4000]
    sizes = {len(b["flags"]) for b in run.iter_blocks()}
    assert sizes == {1000}, "messages are bounded in size, so iteration memory is bounded"


def test_not_an_mcap_file(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match=r"junk.mcap is not an MCAP file \(it starts with 68 65 6c 6c 6f 20 77 6f"):
        RunFile(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty.mcap is not an MCAP file \(it is empty"):
        RunFile(empty)
    with pytest.raises(RecordingError, match="cannot read run file .*missing.mcap: No such file"):
        RunFile(tmp_path / "missing.mcap")


def test_foreign_mcap_file_has_no_run_description(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/x", "json", 0)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    run = RunFile(path)
    assert not run.truncated
    with pytest.raises(RecordingError, match="other.mcap has no /config message and no piezo_hil.run metadata"):
        run.info()
    s = run.summary()
    assert s["rig"] is None and s["sample_count"] == 0 and not s["truncated"]


def test_empty_run(tmp_path):
    path = tmp_path / "empty-run.mcap"
    RunWriter(path, rig="r", label="nothing", sample_rate_hz=FS, config={}, models={}).close()
    s = RunFile(path).summary()
    assert s["sample_count"] == 0 and s["first_sample"] is None and s["last_sample"] is None
    assert s["label"] == "nothing" and s["duration_s"] == 0.0


def test_list_runs(tmp_path, run_file):
    folder = tmp_path / "runs"
    folder.mkdir()
    (folder / "b.mcap").write_bytes(run_file.read_bytes())
    (folder / "a.mcap").write_bytes(run_file.read_bytes()[: len(run_file.read_bytes()) // 2])
    (folder / "c.mcap").write_bytes(b"not mcap")
    (folder / "notes.txt").write_text("ignored")
    runs = list_runs(folder)
    assert [r["path"].rsplit("/", 1)[1] for r in runs] == ["a.mcap", "b.mcap", "c.mcap"]
    assert runs[0]["truncated"] and 0 < runs[0]["sample_count"] < N
    assert not runs[1]["truncated"] and runs[1]["sample_count"] == N
    assert "is not an MCAP file" in runs[2]["error"]
    assert list_runs(tmp_path / "nowhere") == []


def test_magic_constant():
    assert MCAP_MAGIC == bytes([137, 77, 67, 65, 80, 48, 13, 10])
