"""What the archive checks of a stored file (verify_mcap) and what it indexes of it (run_figures)."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from piezo_hil.apps.archive.figures import run_figures, verify_mcap
from piezo_hil.errors import RecordingError
from tests.test_runs import write_run


def test_every_chunk_of_a_clean_run_is_read_back(tmp_path):
    path = write_run(tmp_path, "clean", 3.0, 1.7e9)
    with open(path, "rb") as f:
        expected = len(make_reader(f).get_summary().chunk_indexes)
    assert verify_mcap(path) == expected > 1


def test_a_flipped_byte_inside_a_chunk_fails_its_crc(tmp_path):
    path = write_run(tmp_path, "flip", 3.0, 1.7e9)
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF  # in the compressed records
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError):
        verify_mcap(path)


def test_a_run_cut_by_a_crash_passes_only_when_listed_truncated(tmp_path):
    path = write_run(tmp_path, "cut", 2.0, 1.7e9, close=False)
    with pytest.raises(RecordingError, match="not a complete MCAP file"):
        verify_mcap(path)
    assert verify_mcap(path, truncated=True) > 0


def test_the_figures_of_a_run_without_commands(tmp_path):
    run, steps, sines = run_figures(write_run(tmp_path, "quiet", 1.0, 1.7e9))
    assert run["analysis_error"] is None and steps == [] and sines == []
    run, steps, _ = run_figures(tmp_path / "missing.mcap")
    assert "missing.mcap" in run["analysis_error"] and steps == []
