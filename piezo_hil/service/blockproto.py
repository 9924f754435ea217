"""The plant block protocol over Zenoh: the loop's ``remote`` driver and ``piezo-hil plant``.

Both sides import it from here (:mod:`drivers.remote` re-exports the names), so the
service does not import a driver and the driver depends only on ``piezo_hil``.

Keys (``<p>`` is ``piezo/<rig>/plant``):

``<p>/u``      loop -> plant, one block of actuator voltages (binary, below)
``<p>/y``      plant -> loop, the deflection at the same samples (binary, below)
``<p>/ctl``    queryable on the plant, JSON in / JSON out: ``{"op": "open", "sample_rate_hz": F,
               "block_size": N}`` -> ``{"ok": true, "stream": S, ...}``; ``{"op": "close"}``;
               ``{"op": "health"}``; ``{"op": "stall", "enabled": B}`` (stop answering, for
               fault tests); ``{"op": "inject", "fault": KIND, ...}`` / ``{"op": "clear_faults"}``
               (forwarded to the hosted driver, e.g. the sim driver's faults)
``<p>/alive``  liveliness token of the plant; :meth:`drivers.remote.RemoteDriver.open` waits for it

Block message, both directions: a 24-byte little-endian header, then ``n`` samples::

    offset  type     field
    0       2 bytes  magic b"PB"
    2       uint8    version (1)
    3       uint8    bytes per sample: 8 = float64, 4 = float32
    4       uint32   stream id (from the open reply; a block of another stream is ignored)
    8       int64    first_sample (index of the block's first sample)
    16      uint32   n (samples in the block)
    20      uint32   flags (below)
    24      n * 4 or 8 bytes of samples (y: NaN where the sensor could not measure)

Flags of a ``y`` block: ``GAP_FILLED`` (1) the plant held the last voltage over
samples it never received before this block; ``REPLAYED`` (2) a repeated ``u``
block, answered from the plant's cache without advancing the physics;
``ERROR`` (4) the hosted driver raised, the payload after the header is the
UTF-8 message and ``n`` is 0; ``NOT_OPEN`` (8) the plant holds no such stream
(it restarted, or another loop opened it); the payload is a message.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from piezo_hil.service.zenoh_session import key

__all__ = ["MAGIC", "VERSION", "HEADER", "FLAG_GAP_FILLED", "FLAG_REPLAYED", "FLAG_ERROR", "FLAG_NOT_OPEN",
           "DEFAULT_PLANT_ENDPOINT", "DTYPES", "BlockHeader", "plant_key", "encode_plant_block", "message_block",
           "decode_header"]

MAGIC = b"PB"
VERSION = 1
HEADER = struct.Struct("<2sBBIqII")
FLAG_GAP_FILLED = 1
FLAG_REPLAYED = 2
FLAG_ERROR = 4
FLAG_NOT_OPEN = 8
DEFAULT_PLANT_ENDPOINT = "tcp/127.0.0.1:7448"
DTYPES = {8: np.dtype("<f8"), 4: np.dtype("<f4")}
"""Bytes per sample -> the little-endian numpy dtype of the samples."""


def plant_key(rig: str, leaf: str) -> str:
    """Zenoh key ``piezo/<rig>/plant/<leaf>`` (leaf: u, y, ctl, alive)."""
    return key(rig, f"plant/{leaf}")


class BlockHeader(NamedTuple):
    """Decoded header fields of a block message."""

    itemsize: int
    stream: int
    first_sample: int
    n: int
    flags: int


def encode_plant_block(stream: int, first_sample: int, samples: np.ndarray, flags: int = 0,
                 itemsize: int = 8) -> bytes:
    """One block message: header plus ``samples`` as little-endian float64 (8) or float32 (4).

    Not :func:`piezo_hil.telemetry.encode_block` (a telemetry ``SampleBlock`` in CDR).
    """
    data = np.ascontiguousarray(samples, dtype=DTYPES[itemsize])
    return HEADER.pack(MAGIC, VERSION, itemsize, stream, first_sample, data.shape[0], flags) + data.tobytes()


def decode_header(payload: bytes) -> BlockHeader:
    """Check and decode a block header.

    Raises
    ------
    ValueError
        Too short, wrong magic or version, unknown sample size, or a length that
        does not match ``n`` (unless the ERROR/NOT_OPEN flags say a message follows).
    """
    if len(payload) < HEADER.size:
        raise ValueError(f"block message of {len(payload)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, itemsize, stream, first, n, flags = HEADER.unpack_from(payload)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"block header magic/version {magic!r}/{version}, expected {MAGIC!r}/{VERSION}")
    if itemsize not in DTYPES:
        raise ValueError(f"block header sample size {itemsize}, expected 4 or 8 bytes")
    if not flags & (FLAG_ERROR | FLAG_NOT_OPEN) and len(payload) != HEADER.size + n * itemsize:
        raise ValueError(f"block of n={n} samples of {itemsize} bytes has {len(payload) - HEADER.size} "
                         f"bytes of data, expected {n * itemsize}")
    return BlockHeader(itemsize, stream, first, n, flags)


def message_block(stream: int, first_sample: int, flags: int, text: str) -> bytes:
    """A ``y`` block with no samples and a UTF-8 message after the header (``ERROR`` / ``NOT_OPEN``)."""
    return HEADER.pack(MAGIC, VERSION, 8, stream, first_sample, 0, flags) + text.encode()
