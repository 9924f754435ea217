"""The rig's run catalogue (piezo_hil.service.runs) on real run files, without Zenoh.

Listing, chunk reads checked against the file's bytes, confirmation, and the
paths a query must never reach (traversal, absolute paths, symlinks, a run being written).
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from piezo_hil.edges.config import DaemonConfig, RunsConfig
from piezo_hil.edges.recording import RunWriter, run_path
from piezo_hil.errors import RecordingError
from piezo_hil.service.runs import MARK_SUFFIX, RunCatalog, parse_range

FS = 20_000.0


def write_run(folder: Path, label: str, seconds: float, start: float, close: bool = True) -> Path:
    """A run file of ``seconds`` of a noisy sine, written by the project's RunWriter."""
    path = run_path(folder, "rig1", label, start)
    w = RunWriter(path, rig="rig1", label=label, sample_rate_hz=FS, config={}, models={}, background=False)
    rng = np.random.default_rng(len(label))
    n, k = int(seconds * FS), 0
    while k < n:
        m = min(2000, n - k)
        ref = np.sin(np.arange(k, k + m) / FS * 40.0)
        w.write_samples(k, ref, ref, ref * 3, ref + rng.normal(0, 0.01, m), np.zeros(m, np.uint8))
        k += m
    if close:
        w.close()
    else:
        w.flush()
    return path


@pytest.fixture
def folder(tmp_path):
    runs = tmp_path / "runs"
    paths = [write_run(runs, f"r{i}", 0.5 + 0.25 * i, 1.7e9 + 100 * i) for i in range(3)]
    return runs, paths


def confirm(cat: RunCatalog, path: Path) -> dict:
    data = path.read_bytes()
    return cat.confirm(path.name, json.dumps({"size": len(data), "crc32": zlib.crc32(data), "archive": "t"}).encode())


def test_listing_names_sizes_summaries_and_the_run_being_written(folder):
    runs, paths = folder
    open_path = write_run(runs, "open", 0.3, 1.8e9, close=False)
    cat = RunCatalog(runs, writing=lambda: frozenset({open_path.name}))
    listing = cat.listing()
    assert [r["name"] for r in listing] == sorted(p.name for p in [*paths, open_path])
    by = {r["name"]: r for r in listing}
    for i, p in enumerate(paths):
        r = by[p.name]
        assert r["finished"] and r["bytes"] == p.stat().st_size and r["label"] == f"r{i}"
        assert r["summary"]["sample_count"] == int((0.5 + 0.25 * i) * FS) and r["truncated"] is False
        assert r["start_time_ns"] == r["summary"]["start_time_ns"] > 0
        assert r["end_time_ns"] >= r["start_time_ns"] and r["archived"] is None
        assert "path" not in r["summary"]
    w = by[open_path.name]
    assert w["finished"] is False and w["summary"] is None and w["label"] == "open"


def test_chunks_are_the_file_bytes_with_their_crc(folder):
    runs, paths = folder
    cat = RunCatalog(runs)
    data = paths[1].read_bytes()
    got, offset = b"", 0
    while offset < len(data):
        chunk, header = cat.read_chunk(paths[1].name, offset, 5000)
        assert header == {"name": paths[1].name, "offset": offset, "length": len(chunk), "size": len(data),
                          "crc32": zlib.crc32(data[offset:offset + 5000])}
        got += chunk
        offset += len(chunk)
    assert got == data
    assert cat.read_chunk(paths[1].name, len(data), 100)[1]["length"] == 0
    with pytest.raises(RecordingError, match="beyond the end"):
        cat.read_chunk(paths[1].name, len(data) + 1, 100)
    with pytest.raises(RecordingError, match="max_chunk_bytes"):
        cat.read_chunk(paths[1].name, 0, (1 << 20) + 1)


@pytest.mark.parametrize("name", ["../secret.mcap", "..", "/etc/passwd", "sub/x.mcap", "x.mcap/../../y.mcap",
                                  "missing.mcap", "", ".hidden.mcap", "a\x00.mcap"])
def test_no_name_reaches_outside_the_listed_runs(folder, name):
    runs, _ = folder
    (runs.parent / "secret.mcap").write_bytes(b"\x89MCAP0\r\nsecret")
    cat = RunCatalog(runs)
    with pytest.raises(RecordingError):
        cat.read_chunk(name, 0, 100)
    with pytest.raises(RecordingError):
        cat.file_crc32(name)


def test_a_symlink_is_neither_listed_nor_served(folder, tmp_path):
    runs, paths = folder
    outside = tmp_path / "outside.mcap"
    outside.write_bytes(paths[0].read_bytes())
    link = runs / "20990101T000000.000Z_rig1_link.mcap"
    link.symlink_to(outside)
    (runs / "20990101T000000.000Z_rig1_dir.mcap").mkdir()
    cat = RunCatalog(runs)
    assert link.name not in [r["name"] for r in cat.listing()]
    assert "20990101T000000.000Z_rig1_dir.mcap" not in [r["name"] for r in cat.listing()]
    with pytest.raises(RecordingError, match="no such run"):
        cat.read_chunk(link.name, 0, 100)
    with pytest.raises(RecordingError):
        cat.read_chunk("20990101T000000.000Z_rig1_dir.mcap", 0, 100)


def test_a_run_being_written_is_not_served_nor_confirmed(folder):
    runs, paths = folder
    cat = RunCatalog(runs, writing=lambda: frozenset({paths[2].name}))
    with pytest.raises(RecordingError, match="still being written"):
        cat.read_chunk(paths[2].name, 0, 100)
    with pytest.raises(RecordingError, match="still being written"):
        confirm(cat, paths[2])
    assert not (runs / (paths[2].name + MARK_SUFFIX)).exists()


def test_range_parameters_are_checked():
    assert parse_range({}, 1000) == (0, 1000)
    assert parse_range({"offset": "5", "length": "7"}, 1000) == (5, 7)
    for bad in ({"offset": "-1"}, {"offset": "1e3"}, {"length": "0x10"}, {"offset": "9" * 20}):
        with pytest.raises(RecordingError, match="not a non-negative integer"):
            parse_range(bad, 1000)
    with pytest.raises(RecordingError, match="length: 1001 exceeds runs.max_chunk_bytes = 1000"):
        parse_range({"length": "1001"}, 1000)


def test_a_confirmation_is_recorded_only_when_size_and_crc_match(folder):
    runs, paths = folder
    cat = RunCatalog(runs)
    data = paths[0].read_bytes()
    for claim, match in (({"size": len(data), "crc32": zlib.crc32(data) ^ 1, "archive": "a"}, "CRC-32"),
                         ({"size": len(data) - 1, "crc32": zlib.crc32(data), "archive": "a"}, "bytes"),
                         ({"size": len(data), "crc32": zlib.crc32(data)}, "exactly the keys"),
                         ({"size": "1", "crc32": 0, "archive": "a"}, "size"),
                         ({"size": 1, "crc32": 0, "archive": ""}, "archive")):
        with pytest.raises(RecordingError, match=match):
            cat.confirm(paths[0].name, json.dumps(claim).encode())
    with pytest.raises(RecordingError, match="not JSON"):
        cat.confirm(paths[0].name, b"{")
    assert cat.listing()[0]["archived"] is None
    mark = confirm(cat, paths[0])
    assert mark["size"] == len(data) and mark["crc32"] == zlib.crc32(data)
    assert cat.listing()[0]["archived"] == mark
    with open(paths[0], "ab") as f:  # the file changed after the confirmation: not archived any more
        f.write(b"x")
    assert cat.listing()[0]["archived"] is None


def test_runs_config_bounds_name_the_field():
    with pytest.raises(ValidationError, match="retention_gb"):
        RunsConfig(retention_gb=0)
    with pytest.raises(ValidationError, match="keep_free_gb"):
        RunsConfig(keep_free_gb=-1)
    with pytest.raises(ValidationError, match="max_chunk_bytes"):
        RunsConfig(max_chunk_bytes=1 << 30)
    with pytest.raises(ValidationError, match=r"runs\.unknown"):
        DaemonConfig.model_validate({"runs": {"unknown": 1}})
    assert DaemonConfig.model_validate({"runs": {"keep_free_gb": 5}}).runs.keep_free_gb == 5


def test_a_missing_runs_folder_lists_nothing(tmp_path):
    cat = RunCatalog(tmp_path / "not-yet")
    assert cat.listing() == [] and cat.files() == {}
    with pytest.raises(RecordingError, match="No such file"):
        cat.read_chunk("20240101T000000.000Z_rig1_x.mcap", 0, 10)
    assert not os.path.exists(tmp_path / "not-yet")
