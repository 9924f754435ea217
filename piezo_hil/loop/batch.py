"""Consecutive loop blocks gathered in preallocated arrays and handed to the sink as one.

Each sink call (telemetry encode and publish, the recording copy, the hand-off to the
recorder thread) costs several microseconds whatever its length, against about 12 us of
computing for a 20-sample block. A paced loop hands every block on at once (telemetry
latency stays one block); an unpaced loop (``pacing.enabled = false``), which has no
deadline, gathers up to :data:`BATCH_SAMPLES` samples and hands them on in one call, and
earlier whenever anything else reaches the sink (a command, event, fault, status, a run
opening or closing), so the sink sees samples and records in sample order, and a run cut
falls on the exact sample.

The stages write straight into the rows of a :class:`BlockBatch` (no copy): row ``i``
holds block ``i`` of the batch, the filled rows are one contiguous range of each array.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BATCH_SAMPLES", "BlockBatch", "batch_blocks"]

BATCH_SAMPLES = 1000
"""Largest batch of an unpaced loop (samples): 50 ms at 20 kHz, under 1 ms of wall time
at 1 M samples/s; also the recording's default ``/samples`` message length."""


def batch_blocks(block_size: int, paced: bool, batch_samples: int = BATCH_SAMPLES) -> int:
    """Blocks per batch: 1 when paced, else as many whole blocks as fit ``batch_samples`` (>= 1).

    Examples
    --------
    >>> batch_blocks(20, paced=False), batch_blocks(20, paced=True), batch_blocks(4096, paced=False)
    (50, 1, 1)
    """
    if paced:
        return 1
    return max(1, int(batch_samples) // int(block_size))


class BlockBatch:
    """Preallocated signals of up to ``max_blocks`` consecutive blocks of ``block_size`` samples.

    Parameters
    ----------
    block_size : int
        Samples per block (>= 1).
    max_blocks : int
        Capacity in blocks (>= 1); :attr:`limit` (blocks per batch) starts there.

    Attributes
    ----------
    rows : list of tuple of ndarray
        Per block slot ``i``: views ``(reference_um, shaped_um, voltage_v, deflection_um,
        flags)`` of samples ``i * block_size`` to ``(i + 1) * block_size`` (float64, flags
        uint8), for the stages to write into.
    blocks : int
        Filled slots (the next block goes into ``rows[blocks]``).
    first_sample : int
        Loop index of the first sample of slot 0 (valid while ``blocks > 0``).
    limit : int
        Blocks per batch, ``1 <= limit <= max_blocks``: the loop hands the batch on when
        ``blocks`` reaches it.

    Examples
    --------
    >>> b = BlockBatch(2, 3)
    >>> ref, shaped, volt, defl, flags = b.rows[b.blocks]
    >>> ref[:] = 1.0; b.first_sample = 10; b.blocks += 1
    >>> b.rows[b.blocks][0][:] = 2.0; b.blocks += 1
    >>> first, signals = b.take()
    >>> first, signals[0].tolist(), b.blocks
    (10, [1.0, 1.0, 2.0, 2.0], 0)
    """

    __slots__ = ("block_size", "max_blocks", "reference_um", "shaped_um", "voltage_v", "deflection_um", "flags",
                 "rows", "blocks", "first_sample", "limit")

    def __init__(self, block_size: int, max_blocks: int) -> None:
        n, m = int(block_size), int(max_blocks)
        if n < 1 or m < 1:
            raise ValueError(f"BlockBatch: block_size={block_size!r} and max_blocks={max_blocks!r} must be >= 1")
        self.block_size, self.max_blocks = n, m
        self.reference_um = np.zeros(n * m)
        self.shaped_um = np.zeros(n * m)
        self.voltage_v = np.zeros(n * m)
        self.deflection_um = np.zeros(n * m)
        self.flags = np.zeros(n * m, np.uint8)
        arrays = (self.reference_um, self.shaped_um, self.voltage_v, self.deflection_um, self.flags)
        self.rows = [tuple(a[i * n:(i + 1) * n] for a in arrays) for i in range(m)]
        self.blocks = 0
        self.first_sample = 0
        self.limit = m

    def set_limit(self, blocks: int) -> None:
        """Blocks per batch from now on (clipped to ``[1, max_blocks]``)."""
        self.limit = min(max(1, int(blocks)), self.max_blocks)

    @property
    def samples(self) -> int:
        """Samples in the filled slots."""
        return self.blocks * self.block_size

    def take(self) -> tuple[int, tuple[np.ndarray, ...]]:
        """Empty the batch: ``(first_sample, (reference_um, shaped_um, voltage_v, deflection_um, flags))``.

        The arrays are views of the filled samples, valid until the slots are written again.
        """
        s = self.blocks * self.block_size
        self.blocks = 0
        return self.first_sample, (self.reference_um[:s], self.shaped_um[:s], self.voltage_v[:s],
                                   self.deflection_um[:s], self.flags[:s])
