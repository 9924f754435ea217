"""Tests of the CDR SampleBlock wire format (piezo_hil.telemetry)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from piezo_hil.errors import PiezoHilError
from piezo_hil.edges.telemetry import (
    CDR_LE_HEADER,
    FLAG_ARMED,
    FLAG_FAULT,
    FLAG_LATE,
    FLAG_NAMES,
    SAMPLE_BLOCK_MSGDEF,
    SAMPLE_BLOCK_SCHEMA_NAME,
    SIGNALS,
    TelemetryError,
    block_size_bytes,
    decode_block,
    encode_block,
    flag_names,
    peek_block,
)

mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")
from mcap.records import Schema  # noqa: E402


def _ros2_decoder():
    schema = Schema(id=1, name=SAMPLE_BLOCK_SCHEMA_NAME, encoding="ros2msg", data=SAMPLE_BLOCK_MSGDEF.encode())
    return mcap_ros2_decoder.DecoderFactory().decoder_for("cdr", schema)


def _block(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    sig = {name: rng.normal(scale=10.0, size=n) for name in SIGNALS}
    flags = rng.integers(0, 256, size=n, dtype=np.uint8)
    return sig, flags


def _encode(first, rate, sig, flags):
    return encode_block(first, rate, *(sig[s] for s in SIGNALS), flags)


finite_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 300),
    first=st.integers(0, 2**64 - 1),
    rate=st.floats(1.0, 1e7),
    data=st.data(),
)
def test_round_trip_preserves_float32_values(n, first, rate, data):
    arrays = [data.draw(hnp.arrays(np.float32, n, elements=finite_f32)) for _ in SIGNALS]
    flags = data.draw(hnp.arrays(np.uint8, n))
    payload = encode_block(first, rate, *arrays, flags)
    assert len(payload) == block_size_bytes(n) == 40 + 17 * n
    out = decode_block(payload)
    assert out["first_sample"] == first
    assert out["sample_rate_hz"] == rate
    for name, x in zip(SIGNALS, arrays):
        assert out[name].dtype == np.float32
        # Bit-exact: compare the raw float32 bytes (nan payloads included).
        assert out[name].tobytes() == x.tobytes(), name
    np.testing.assert_array_equal(out["flags"], flags)


def test_float64_input_is_rounded_to_nearest_float32():
    x = np.array([0.1, 1.0 / 3.0, -12.345678901, 1e-9])
    out = decode_block(encode_block(0, 20000.0, x, x, x, x, np.zeros(4, np.uint8)))
    np.testing.assert_array_equal(out["voltage_v"], x.astype(np.float32))


@pytest.mark.parametrize("n", [0, 1, 3, 7, 20, 1001])
def test_standard_ros2_decoder_reads_the_same_bytes(n):
    sig, flags = _block(n, seed=n)
    payload = _encode(123456789012, 20000.0, sig, flags)
    msg = _ros2_decoder()(payload)
    assert msg.first_sample == 123456789012
    assert msg.sample_rate_hz == 20000.0
    for name in SIGNALS:
        np.testing.assert_array_equal(np.asarray(getattr(msg, name), dtype=np.float32), sig[name].astype(np.float32))
    np.testing.assert_array_equal(np.frombuffer(bytes(msg.flags), np.uint8), flags)


@pytest.mark.parametrize("n", [1, 3, 5, 21])
def test_cdr_layout_with_odd_lengths(n):
    """Byte offsets from the CDR rules computed independently of the encoder."""
    sig, flags = _block(n, seed=7)
    payload = _encode(9, 1000.0, sig, flags)
    assert payload[:4] == CDR_LE_HEADER
    body = payload[4:]
    assert struct.unpack_from("<Q", body, 0) == (9,)
    assert struct.unpack_from("<d", body, 8) == (1000.0,)
    off = 16
    for name in SIGNALS:
        assert off % 4 == 0
        assert struct.unpack_from("<I", body, off) == (n,)
        np.testing.assert_array_equal(np.frombuffer(body, "<f4", n, off + 4), sig[name].astype(np.float32))
        off += 4 + 4 * n
    assert struct.unpack_from("<I", body, off) == (n,)
    assert body[off + 4 :] == flags.tobytes()


def test_trailing_padding_up_to_three_zero_bytes_is_accepted():
    sig, flags = _block(3)
    payload = _encode(0, 1.0, sig, flags)
    np.testing.assert_array_equal(decode_block(payload + b"\x00\x00\x00")["flags"], flags)
    with pytest.raises(TelemetryError, match="4 unexpected trailing bytes"):
        decode_block(payload + b"\x00" * 4)
    with pytest.raises(TelemetryError, match="trailing bytes"):
        decode_block(payload + b"\x01")


def test_decode_rejects_short_payload():
    with pytest.raises(TelemetryError, match="too short: 10 bytes"):
        decode_block(b"\x00\x01\x00\x00" + b"\x00" * 6)


def test_decode_rejects_big_endian_header():
    sig, flags = _block(2)
    payload = b"\x00\x00\x00\x00" + _encode(0, 1.0, sig, flags)[4:]
    with pytest.raises(TelemetryError, match="encapsulation header 00 00 00 00.*little-endian"):
        decode_block(payload)


def test_decode_rejects_truncated_payload_naming_the_field():
    sig, flags = _block(10)
    payload = _encode(0, 1.0, sig, flags)
    with pytest.raises(TelemetryError, match="truncated.*'flags'"):
        decode_block(payload[:-1])
    with pytest.raises(TelemetryError, match="truncated.*'shaped_um'"):
        decode_block(payload[: 4 + 16 + 4 + 40 + 4 + 8])


def test_decode_rejects_inconsistent_sequence_lengths():
    sig, flags = _block(4)
    payload = bytearray(_encode(0, 1.0, sig, flags))
    off = 4 + 16 + (4 + 16) * 2  # length of voltage_v
    struct.pack_into("<I", payload, off, 3)
    with pytest.raises(TelemetryError, match="'voltage_v' has 3 elements, reference_um has 4"):
        decode_block(bytes(payload))


def test_encode_rejects_unequal_lengths_and_bad_first_sample():
    x = np.zeros(3)
    with pytest.raises(TelemetryError, match=r"equal length.*voltage_v \(2,\)"):
        encode_block(0, 1.0, x, x, x[:2], x, np.zeros(3, np.uint8))
    with pytest.raises(TelemetryError, match=r"one-dimensional.*reference_um \(3, 1\)"):
        encode_block(0, 1.0, x[:, None], x, x, x, np.zeros(3, np.uint8))
    with pytest.raises(TelemetryError, match="first_sample=-1"):
        encode_block(-1, 1.0, x, x, x, x, np.zeros(3, np.uint8))


def test_telemetry_error_is_a_value_error_of_the_project():
    assert issubclass(TelemetryError, ValueError)
    assert issubclass(TelemetryError, PiezoHilError)


def test_peek_block_reads_header_only():
    sig, flags = _block(11)
    assert peek_block(_encode(77, 20000.0, sig, flags)) == (77, 20000.0, 11)


def test_flag_bits_are_distinct_single_bits_and_named_in_msgdef():
    bits = list(FLAG_NAMES)
    assert sorted(bits) == [1 << i for i in range(8)]
    for bit, name in FLAG_NAMES.items():
        assert f"{bit} {name}" in SAMPLE_BLOCK_MSGDEF
    assert flag_names(FLAG_ARMED | FLAG_FAULT | FLAG_LATE) == ["armed", "fault", "late"]
    assert flag_names(0) == []
