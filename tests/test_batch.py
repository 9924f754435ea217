"""Tests of the block batch and of how the loop hands batches to its sink.

Unpaced, the loop gathers up to ``BATCH_SAMPLES`` samples per sink call; anything else that
reaches the sink (command, event, fault, status, a run opening or closing) first receives
every sample before its own ``sample``, so records and samples keep their order and a run
cut falls on the exact sample. Paced, every block is handed on alone.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from piezo_hil.loop.batch import BATCH_SAMPLES
from piezo_hil.loop.batch import BlockBatch
from piezo_hil.loop.batch import batch_blocks
from piezo_hil.errors import RecordingError
from piezo_hil.loop import NullSink

from tests.test_loop import FS, N, make_loop, running, send


def test_batch_blocks_one_when_paced_else_whole_blocks_within_the_batch():
    assert batch_blocks(20, paced=True) == 1
    assert batch_blocks(20, paced=False) == BATCH_SAMPLES // 20
    assert batch_blocks(300, paced=False, batch_samples=1000) == 3
    assert batch_blocks(4096, paced=False) == 1


def test_rows_are_views_of_contiguous_arrays_and_take_empties_the_batch():
    b = BlockBatch(3, 4)
    assert b.limit == 4 and b.samples == 0
    for i in range(3):
        ref, shaped, volt, defl, flags = b.rows[b.blocks]
        ref[:] = 10 * i + np.arange(3)
        flags[:] = i
        b.blocks += 1
    b.first_sample = 99
    assert b.samples == 9
    first, (ref, shaped, volt, defl, flags) = b.take()
    assert first == 99 and b.blocks == 0
    assert ref.tolist() == [0, 1, 2, 10, 11, 12, 20, 21, 22]
    assert flags.dtype == np.uint8 and flags.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert ref.base is b.reference_um, "a view, not a copy"
    b.set_limit(9)
    assert b.limit == 4
    b.set_limit(0)
    assert b.limit == 1
    with pytest.raises(ValueError, match="block_size=0"):
        BlockBatch(0, 4)


def wait_until(loop, sample: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while loop.sample < sample:
        assert time.monotonic() < deadline, f"the loop did not reach sample {sample}"
        time.sleep(0.002)


class OrderSink(NullSink):
    """Checks, on every call, that the samples handed on so far end exactly at the record's sample."""

    def __init__(self) -> None:
        self.end: int | None = None
        self.last_first: int | None = None
        self.lengths: list[int] = []
        self.records: list[tuple[str, int]] = []
        self.violations: list[str] = []
        self.runs: list[dict] = []
        self.fail_next = False  # the next block handed on while a run is open raises RecordingError
        self.failed_block: tuple[int, int] | None = None
        self.samples = 0
        self.voltage: list[np.ndarray] = []

    def _check(self, what: str, sample: int | None) -> None:
        if sample is None:
            return
        self.records.append((what, sample))
        if self.end is not None and self.end != sample:
            self.violations.append(f"{what} at sample {sample}, samples handed on end at {self.end}")

    def on_block(self, k, ref, shaped, volt, defl, flags):
        n = len(ref)
        assert len(shaped) == len(volt) == len(defl) == len(flags) == n
        if self.end is not None and k != self.end:
            self.violations.append(f"block at {k}, expected {self.end}")
        self.last_first = k
        self.end = k + n
        self.lengths.append(n)
        self.voltage.append(volt.copy())
        self.samples += n
        if self.fail_next and self.runs and self.runs[-1]["last"] is None:
            self.fail_next = False
            self.failed_block = (k, n)
            raise RecordingError("disk full (test)")

    def open_run(self, label, first_sample, models, prepared=None):
        self._check("open_run", first_sample)
        self.runs.append({"label": label, "first": first_sample, "last": None})
        return f"mem://{label}/{len(self.runs)}"

    def close_run(self, last_sample, reason, stats):
        self._check("close_run", last_sample + 1)
        self.runs[-1]["last"] = last_sample
        self.runs[-1]["reason"] = reason

    def on_command(self, record):
        self._check("command", record["sample"])

    def on_fault(self, fault):
        if fault["kind"] == "recording":  # names the first sample of the batch that failed
            if fault["sample"] != self.last_first:
                self.violations.append(f"recording fault at {fault['sample']}, batch at {self.last_first}")
            return
        self._check("fault", fault["sample"])

    def on_event(self, event):
        self._check("event:" + event["event"], event["sample"])

    def on_status(self, status):
        self._check("status", status["sample"])

    def on_stats(self, stats):
        self._check("stats", stats["sample"])


def test_unpaced_loop_hands_on_batches_and_every_record_follows_exactly_its_samples():
    sink = OrderSink()
    loop, _ = make_loop(sink=sink)
    with running(loop):
        arm = send(loop, {"type": "arm", "label": "a"})
        sine = send(loop, {"type": "sine", "amplitude_um": 3.0, "frequency_hz": 50.0, "cycles": 20})
        wait_until(loop, loop.sample + 20 * BATCH_SAMPLES)
        cut = send(loop, {"type": "run_start", "label": "b"})
        step = send(loop, {"type": "step", "target_um": 5.0})
        off = send(loop, {"type": "disarm"})
        wait_until(loop, off["ramp_end_sample"] + 5 * BATCH_SAMPLES)
    assert sink.violations == []
    assert max(sink.lengths) == BATCH_SAMPLES and min(sink.lengths) >= N
    assert all(n % N == 0 for n in sink.lengths)
    assert sum(1 for n in sink.lengths if n > N) >= 20, "blocks are gathered while nothing else happens"
    # a command's sample starts a sink block: telemetry shows its effect from the first sample
    starts = set(np.cumsum([0] + sink.lengths[:-1]).tolist())
    for reply in (arm, sine, cut, step, off):
        assert reply["ok"] and reply["sample"] in starts
    runs = sink.runs
    assert [r["label"] for r in runs] == ["a", "b"]
    assert runs[0]["first"] == arm["sample"] and runs[0]["last"] + 1 == cut["sample"] == runs[1]["first"]
    assert runs[1]["reason"] == "disarm" and runs[1]["last"] + 1 >= off["ramp_end_sample"]


def test_paced_loop_hands_on_every_block_alone():
    sink = OrderSink()
    loop, _ = make_loop({"pacing": {"enabled": True}}, sink=sink)
    with running(loop):
        send(loop, {"type": "arm"})
        send(loop, {"type": "step", "target_um": 2.0})
        wait_until(loop, int(0.1 * FS))
    assert sink.violations == []
    assert set(sink.lengths) == {N}


def test_a_recording_error_on_a_batch_faults_and_ramps_from_the_next_sample_out():
    sink = OrderSink()
    loop, _ = make_loop(config={"safety": {"ramp_ms": 10.0}}, sink=sink)
    with running(loop):
        send(loop, {"type": "arm"})
        step = send(loop, {"type": "step", "target_um": 10.0})
        wait_until(loop, step["sample"] + 2 * BATCH_SAMPLES)
        sink.fail_next = True
        deadline = time.monotonic() + 30.0
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        fault = loop.status()["fault"]
        wait_until(loop, fault["sample"] + 10 * BATCH_SAMPLES)
    assert sink.violations == []
    assert fault["kind"] == "recording" and "disk full" in fault["cause"]
    assert sink.runs[-1]["reason"] == "recording error"
    first, n = sink.failed_block
    assert fault["sample"] == first and n >= N
    v = np.concatenate(sink.voltage)
    # the shaped step (a few ms) has settled; the 10 um hold lasts to the failed batch's end
    assert np.all(abs(v[step["sample"] + 200:first + n]) > 25.0), "the step holds until the failed batch's end"
    # every sample of the failed batch went out: the 10 ms ramp (200 samples) starts after it
    ramp = np.flatnonzero(v[first + n:] == 0.0)[0]
    assert ramp == 199 and v[-1] == 0.0, "ramp sample j commands v0 (1 - (j + 1) / 200)"
    assert np.all(np.diff(abs(v[first + n - 1:first + n + 200])) < 0), "a monotonic ramp to 0 V"
