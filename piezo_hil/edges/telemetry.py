"""The sample-block wire format: ROS 2 CDR of ``piezo_hil/msg/SampleBlock``.

One block carries ``n`` consecutive samples of the loop: the four signals of
:data:`SIGNALS` as float32 and one uint8 of :data:`FLAG_NAMES` bits per sample.
The same bytes are published on the Zenoh key ``piezo/<rig>/telemetry`` and
recorded on the MCAP ``/samples`` channel (``cdr`` message encoding,
``ros2msg`` schema :data:`SAMPLE_BLOCK_MSGDEF`), so any ROS 2 CDR decoder
(``mcap_ros2``, Foxglove, rosbag2) reads them. ``docs/wire-format.md`` gives
the byte layout for clients in other languages.

Layout (little-endian, offsets after the 4-byte encapsulation header
``00 01 00 00``; CDR aligns each primitive to its own size relative to the end
of that header; because the two 8-byte fields come first and the only 1-byte
sequence comes last, no padding ever occurs)::

    0        uint64   first_sample
    8        float64  sample_rate_hz
    16       uint32   n, then n float32  reference_um
    20+4n    uint32   n, then n float32  shaped_um
    24+8n    uint32   n, then n float32  voltage_v
    28+12n   uint32   n, then n float32  deflection_um
    32+16n   uint32   n, then n uint8    flags
    36+17n   end      (payload length 40 + 17 n bytes)

Encoding costs about 2 us for a 20-sample block and 4 us for 1000 samples
on the project machine (numpy conversion to float32, ``tobytes`` and one
``bytes.join``), against about 45 us for JSON of one 20-sample block.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from piezo_hil.errors import PiezoHilError
from piezo_hil.flags import (  # noqa: F401  (defined once there; re-exported: telemetry is where readers look)
    FLAG_ARMED,
    FLAG_FAULT,
    FLAG_LATE,
    FLAG_NAMES,
    FLAG_RAMPING,
    FLAG_REFERENCE_LIMITED,
    FLAG_SENSOR_INVALID,
    FLAG_SLEW_LIMITED,
    FLAG_VOLTAGE_CLAMPED,
)

__all__ = [
    "SIGNALS",
    "SAMPLE_BLOCK_SCHEMA_NAME",
    "SAMPLE_BLOCK_MSGDEF",
    "CDR_LE_HEADER",
    "FLAG_ARMED",
    "FLAG_VOLTAGE_CLAMPED",
    "FLAG_SLEW_LIMITED",
    "FLAG_REFERENCE_LIMITED",
    "FLAG_SENSOR_INVALID",
    "FLAG_FAULT",
    "FLAG_RAMPING",
    "FLAG_LATE",
    "FLAG_NAMES",
    "flag_names",
    "TelemetryError",
    "block_size_bytes",
    "encode_block",
    "decode_block",
    "peek_block",
]

SIGNALS: tuple[str, ...] = ("reference_um", "shaped_um", "voltage_v", "deflection_um")
"""Float signals of a block, in wire order (float32 on the wire)."""

SAMPLE_BLOCK_SCHEMA_NAME = "piezo_hil/msg/SampleBlock"
"""ROS 2 type name of the block message (MCAP schema name)."""

SAMPLE_BLOCK_MSGDEF = """\
# One block of consecutive loop samples (piezo-hil telemetry and recording).
# Sample k of the block is loop sample first_sample + k, at time
# (first_sample + k) / sample_rate_hz seconds after the loop's sample 0.
uint64 first_sample
float64 sample_rate_hz
float32[] reference_um
float32[] shaped_um
float32[] voltage_v
float32[] deflection_um
# Status bits per sample: 1 armed, 2 voltage_clamped, 4 slew_limited,
# 8 reference_limited, 16 sensor_invalid, 32 fault, 64 ramping, 128 late.
uint8[] flags
"""
"""ROS 2 ``.msg`` definition of the block (MCAP schema data, ``ros2msg``)."""

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""Encapsulation header: representation CDR_LE (0x0001), options 0."""

_HEAD = struct.Struct("<4sQdI")  # header, first_sample, sample_rate_hz, len(reference_um)
_FIXED = struct.Struct("<Qd")
_U32 = struct.Struct("<I")
_FIXED_BYTES = 16  # first_sample + sample_rate_hz, after the encapsulation header
_F4 = np.dtype("<f4")
_U1 = np.dtype("u1")


class TelemetryError(PiezoHilError, ValueError):
    """A sample block that cannot be encoded, or a payload that is not a valid block."""


def flag_names(flags: int) -> list[str]:
    """Names of the bits set in one ``flags`` value.

    Examples
    --------
    >>> flag_names(FLAG_ARMED | FLAG_LATE)
    ['armed', 'late']
    """
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


def block_size_bytes(n: int) -> int:
    """Payload length in bytes of a block of ``n`` samples (``40 + 17 n``)."""
    return len(CDR_LE_HEADER) + _FIXED_BYTES + 4 * (4 + 4 * n) + 4 + n


def encode_block(
    first_sample: int,
    sample_rate_hz: float,
    reference_um: Any,
    shaped_um: Any,
    voltage_v: Any,
    deflection_um: Any,
    flags: Any,
) -> bytes:
    """Serialise one block of samples as a CDR ``SampleBlock`` payload.

    Parameters
    ----------
    first_sample : int
        Loop index of the block's first sample, ``0 <= first_sample < 2**64``.
    sample_rate_hz : float
        Loop sample rate (Hz).
    reference_um, shaped_um, voltage_v, deflection_um : array_like, shape (n,)
        The block's signals (um, um, V, um); converted to float32.
    flags : array_like of uint8, shape (n,)
        Status bits per sample (:data:`FLAG_NAMES`). Values are taken modulo
        256 by the uint8 conversion, so pass uint8.

    Returns
    -------
    bytes
        The payload, ``block_size_bytes(n)`` bytes long.

    Raises
    ------
    TelemetryError
        If an array is not one-dimensional, the lengths differ, or
        ``first_sample`` is out of the uint64 range.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.zeros(3)
    >>> payload = encode_block(0, 20000.0, x, x, x, x, np.zeros(3, np.uint8))
    >>> len(payload) == block_size_bytes(3)
    True
    """
    ref = np.asarray(reference_um, dtype=_F4)
    shp = np.asarray(shaped_um, dtype=_F4)
    vol = np.asarray(voltage_v, dtype=_F4)
    dfl = np.asarray(deflection_um, dtype=_F4)
    flg = np.asarray(flags, dtype=_U1)
    n = ref.shape[0] if ref.ndim == 1 else -1
    if n < 0 or shp.shape != ref.shape or vol.shape != ref.shape or dfl.shape != ref.shape or flg.shape != ref.shape:
        raise TelemetryError(
            "encode_block: signals must be one-dimensional arrays of equal length, got shapes "
            f"reference_um {ref.shape}, shaped_um {shp.shape}, voltage_v {vol.shape}, "
            f"deflection_um {dfl.shape}, flags {flg.shape}"
        )
    try:
        head = _HEAD.pack(CDR_LE_HEADER, first_sample, sample_rate_hz, n)
    except struct.error as exc:
        raise TelemetryError(
            f"encode_block: first_sample={first_sample!r} must be an integer in [0, 2**64) and "
            f"sample_rate_hz={sample_rate_hz!r} a float ({exc})"
        ) from None
    ln = _U32.pack(n)
    return b"".join(
        (head, ref.tobytes(), ln, shp.tobytes(), ln, vol.tobytes(), ln, dfl.tobytes(), ln, flg.tobytes())
    )


def _check_header(payload: bytes) -> None:
    if len(payload) < len(CDR_LE_HEADER) + _FIXED_BYTES + 4:
        raise TelemetryError(
            f"SampleBlock payload too short: {len(payload)} bytes, a block has at least "
            f"{block_size_bytes(0)} bytes"
        )
    if payload[:2] != CDR_LE_HEADER[:2]:
        raise TelemetryError(
            f"SampleBlock payload has encapsulation header {bytes(payload[:4]).hex(' ')}, "
            f"expected {CDR_LE_HEADER.hex(' ')} (little-endian CDR); big-endian or XCDR2 is not supported"
        )


def peek_block(payload: bytes) -> tuple[int, float, int]:
    """Read ``(first_sample, sample_rate_hz, n)`` of a payload without decoding the arrays.

    Only the header is checked; use :func:`decode_block` to validate the
    whole payload.

    Raises
    ------
    TelemetryError
        If the payload is too short or its encapsulation header is not CDR_LE.
    """
    _check_header(payload)
    _, first_sample, sample_rate_hz, n = _HEAD.unpack_from(payload, 0)
    return first_sample, sample_rate_hz, n


def decode_block(payload: bytes) -> dict[str, Any]:
    """Parse and validate a CDR ``SampleBlock`` payload.

    Parameters
    ----------
    payload : bytes-like
        Bytes produced by :func:`encode_block` or any ROS 2 CDR serialiser of
        :data:`SAMPLE_BLOCK_MSGDEF`. Up to 3 zero bytes of trailing padding
        (as some DDS serialisers append) are accepted.

    Returns
    -------
    dict
        ``first_sample`` (int), ``sample_rate_hz`` (float), one read-only
        float32 array per name in :data:`SIGNALS` and ``flags`` (read-only
        uint8 array), all of the same length ``n``. The arrays are views
        into ``payload``; ``.copy()`` them to modify.

    Raises
    ------
    TelemetryError
        Naming what is wrong: length, encapsulation header, a sequence whose
        length differs from the first one or runs past the end of the
        payload, or unexpected trailing bytes.
    """
    payload = bytes(payload) if not isinstance(payload, bytes) else payload
    _check_header(payload)
    size = len(payload)
    base = len(CDR_LE_HEADER)
    first_sample, sample_rate_hz = _FIXED.unpack_from(payload, base)
    body = _FIXED_BYTES  # offset relative to the end of the encapsulation header
    out: dict[str, Any] = {"first_sample": first_sample, "sample_rate_hz": sample_rate_hz}
    n = -1
    for name, dtype in (*((s, _F4) for s in SIGNALS), ("flags", _U1)):
        body += -body % 4  # uint32 length is 4-aligned
        if base + body + 4 > size:
            raise TelemetryError(
                f"SampleBlock payload truncated: {size} bytes end before the length of {name!r} "
                f"at byte {base + body}"
            )
        (count,) = _U32.unpack_from(payload, base + body)
        body += 4
        if n < 0:
            n = count
        elif count != n:
            raise TelemetryError(
                f"SampleBlock sequence {name!r} has {count} elements, reference_um has {n}"
            )
        body += -body % dtype.itemsize
        end = base + body + count * dtype.itemsize
        if end > size:
            raise TelemetryError(
                f"SampleBlock payload truncated: {name!r} needs bytes {base + body}..{end} "
                f"but the payload has {size} bytes (expected {block_size_bytes(n)} for n={n})"
            )
        out[name] = np.frombuffer(payload, dtype=dtype, count=count, offset=base + body)
        body = end - base
    trailing = payload[base + body :]
    if len(trailing) > 3 or trailing.strip(b"\x00"):
        raise TelemetryError(
            f"SampleBlock payload has {len(trailing)} unexpected trailing bytes after flags "
            f"(payload {size} bytes, expected {block_size_bytes(n)} for n={n})"
        )
    return out
