"""The console's telemetry ring: blocks by absolute sample index, gaps as NaN, wrap-around, restarts."""

from __future__ import annotations

import numpy as np

from piezo_hil.apps.web.ring import SampleRing
from piezo_hil.edges.telemetry import SIGNALS, decode_block, encode_block


def _block(first: int, n: int = 20, fs: float = 20_000.0) -> dict:
    k = np.arange(first, first + n, dtype=np.float64)
    payload = encode_block(first, fs, k, k + 0.5, -k, k * 2, np.zeros(n, np.uint8))
    return decode_block(payload)


def test_blocks_read_back_by_sample_index_across_the_wrap():
    ring = SampleRing(100)
    for first in range(1000, 1400, 20):
        ring.add(_block(first))
    assert (ring.start, ring.end) == (1300, 1400)
    got = ring.read(1250, 1390)  # clipped to what is held
    assert got["first_sample"] == 1300
    k = np.arange(1300, 1390, dtype=np.float32)
    np.testing.assert_array_equal(got["reference_um"], k)
    np.testing.assert_array_equal(got["shaped_um"], k + np.float32(0.5))
    np.testing.assert_array_equal(got["voltage_v"], -k)
    np.testing.assert_array_equal(got["deflection_um"], 2 * k)
    assert ring.gaps == 0


def test_a_gap_reads_as_nan_and_is_counted():
    ring = SampleRing(1000)
    ring.add(_block(0))
    ring.add(_block(60))  # samples 20..59 never arrived
    assert ring.gaps == 1 and ring.lost_samples == 40 and ring.last_gap == (20, 60)
    got = ring.read(0, 80)
    for name in SIGNALS:
        assert np.all(np.isnan(got[name][20:60])) and not np.any(np.isnan(got[name][:20]))
    ring.add(_block(60))  # a repeat changes nothing
    ring.add(_block(70))  # an overlap keeps its new part
    assert ring.end == 90 and ring.gaps == 1
    np.testing.assert_array_equal(ring.read(80, 90)["reference_um"], np.arange(80, 90, dtype=np.float32))


def test_a_restarted_daemon_starts_the_ring_again():
    ring = SampleRing(1000)
    ring.add(_block(5000))
    ring.add(_block(0))
    assert (ring.start, ring.end, ring.restarts) == (0, 20, 1)


def test_a_gap_longer_than_the_ring_leaves_only_nan_and_the_new_block():
    ring = SampleRing(50)
    ring.add(_block(0))
    ring.add(_block(1000))
    got = ring.read(0, 2000)
    assert got["first_sample"] == 970
    assert np.all(np.isnan(got["reference_um"][:30]))
    np.testing.assert_array_equal(got["reference_um"][30:], np.arange(1000, 1020, dtype=np.float32))


def _payload(first: int, n: int = 20) -> bytes:
    k = np.arange(first, first + n, dtype=np.float64)
    return encode_block(first, 20_000.0, k, k + 0.5, -k, k * 2, np.zeros(n, np.uint8))


def test_pushed_payloads_decode_in_a_batch_like_blocks_one_by_one():
    batched, single = SampleRing(500), SampleRing(500)
    firsts = [0, 20, 40, 100, 120, 80, 140]  # a gap (60..99), then a late block from the past
    for k in firsts:
        batched.push(_payload(k))
        single.add(decode_block(_payload(k)))
    batched.push(_payload(160, 7))  # another block size
    single.add(decode_block(_payload(160, 7)))
    batched.push(b"\x00\x01\x00\x00garbage")
    assert batched.bounds() == single.bounds() == (0, 167)
    assert (batched.gaps, batched.lost_samples, batched.bad_payloads) == (single.gaps, single.lost_samples, 1)
    a, b = batched.read(0, 167), single.read(0, 167)
    for name in SIGNALS:
        np.testing.assert_array_equal(a[name], b[name])
    np.testing.assert_array_equal(a["voltage_v"][120:167], -np.arange(120, 167, dtype=np.float32))


def test_a_ring_nobody_reads_decodes_on_the_zenoh_thread_instead_of_piling_up():
    ring = SampleRing(100_000)
    for i in range(2500):
        ring.push(_payload(20 * i))
    assert len(ring._pending) < 1000
    assert ring.bounds() == (0, 50_000)
