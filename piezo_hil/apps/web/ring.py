"""The console's memory of the telemetry: the last seconds of every signal, by absolute sample index.

Raw payloads arrive on a Zenoh thread (:meth:`SampleRing.push`, a list append) and are
decoded in batches, contiguous blocks in one numpy pass, when pages read on the web server's
thread (:meth:`SampleRing.read`); a lock guards both. A block that does not continue the
previous one is a gap (telemetry is published with congestion control *drop*): the missing
samples read as NaN and the gap is counted, for the page's banner.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from piezo_hil.edges.telemetry import CDR_LE_HEADER, SIGNALS, block_size_bytes, decode_block

__all__ = ["SampleRing"]

_MAX_PENDING = 1000  # queued payloads (1 s at 20 kHz in 20-sample blocks) decoded on the Zenoh thread


class SampleRing:
    """A ring buffer of ``capacity`` samples of :data:`~piezo_hil.edges.telemetry.SIGNALS` (float32).

    Attributes
    ----------
    start, end : int
        Absolute index of the oldest sample held and one past the newest (``end == start``: empty).
    gaps : int
        Telemetry gaps seen (a block that did not start where the previous one ended).
    last_gap : tuple of int or None
        ``(first_missing, first_after)`` of the latest gap.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity} must be >= 1")
        self.capacity = int(capacity)
        self._data = {name: np.full(self.capacity, np.nan, dtype=np.float32) for name in SIGNALS}
        self.lock = threading.Lock()
        self.start = self.end = 0
        self.sample_rate_hz = 0.0
        self.gaps = 0
        self.lost_samples = 0
        self.last_gap: tuple[int, int] | None = None
        self.restarts = 0
        self.bad_payloads = 0
        self._pending: list[bytes] = []

    def push(self, payload: bytes) -> None:
        """Queue one raw telemetry payload (cheap: called on Zenoh's thread for every block).

        Queued payloads are decoded together, vectorised, by the next :meth:`read` or
        :meth:`bounds` (:meth:`flush`).
        """
        self._pending.append(payload)
        if len(self._pending) >= _MAX_PENDING:  # nobody reads: decode here rather than pile up
            self.flush()

    def flush(self) -> None:
        """Decode and store the queued payloads: runs of contiguous equal-size blocks in one numpy pass."""
        with self.lock:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        i = 0
        while i < len(pending):
            size = len(pending[i])
            j = i
            while j < len(pending) and len(pending[j]) == size:
                j += 1
            self._add_run(pending[i:j], size)
            i = j

    def _add_run(self, payloads: list[bytes], size: int) -> None:
        n = (size - block_size_bytes(0)) // 17
        if n < 1 or block_size_bytes(n) != size or len(payloads) == 1:
            for p in payloads:
                self._add_one(p)
            return
        rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), size)
        lens = [20 + j * (4 + 4 * n) for j in range(5)]  # the five uint32 sequence lengths
        ok = np.all(rows[:, :4] == np.frombuffer(CDR_LE_HEADER, np.uint8), axis=1)
        for off in lens:
            ok &= rows[:, off:off + 4].copy().view("<u4")[:, 0] == n
        first = rows[:, 4:12].copy().view("<u8")[:, 0].astype(np.int64)
        if not ok.all() or np.any(np.diff(first) != n):  # damaged, or not one contiguous run: one by one
            for p in payloads:
                self._add_one(p)
            return
        fs = float(rows[0, 12:20].copy().view("<f8")[0])
        block = {"first_sample": int(first[0]), "sample_rate_hz": fs,
                 "flags": np.empty(n * len(payloads), np.uint8)}
        for name, off in zip(SIGNALS, lens):
            block[name] = rows[:, off + 4:off + 4 + 4 * n].copy().view("<f4").reshape(-1)
        self._add(block)

    def _add_one(self, payload: bytes) -> None:
        try:
            block = decode_block(payload)
        except Exception:  # a damaged payload: counted, never fatal
            self.bad_payloads += 1
            return
        self._add(block)

    def add(self, block: dict[str, Any]) -> None:
        """Store one decoded telemetry block (:func:`~piezo_hil.edges.telemetry.decode_block`)."""
        with self.lock:
            self._flush()
            self._add(block)

    def _add(self, block: dict[str, Any]) -> None:
        k = int(block["first_sample"])
        n = len(block["flags"])
        self.sample_rate_hz = float(block["sample_rate_hz"])
        if self.end == self.start or k < self.start:  # first block, or the daemon restarted
            if self.end != self.start:
                self.restarts += 1
            self.start = self.end = k
        elif k < self.end:  # a repeat or an overlap: keep what is held
            if k + n <= self.end:
                return
            skip = self.end - k
            block = {name: block[name][skip:] for name in SIGNALS}
            k, n = self.end, n - skip
        elif k > self.end:
            self.gaps += 1
            self.lost_samples += k - self.end
            self.last_gap = (self.end, k)
            self._fill_nan(self.end, k)
        self._write(k, block, n)
        self.end = k + n
        self.start = max(self.start, self.end - self.capacity)

    def _fill_nan(self, a: int, b: int) -> None:
        a = max(a, b - self.capacity)
        for arr in self._data.values():
            for i0, i1, _ in self._spans(a, b):
                arr[i0:i1] = np.nan

    def _spans(self, a: int, b: int):
        """(ring start, ring stop, offset in [a, b)) of the at most two contiguous pieces of [a, b)."""
        i = a % self.capacity
        first = min(b - a, self.capacity - i)
        yield i, i + first, 0
        if first < b - a:
            yield 0, b - a - first, first

    def _write(self, k: int, block: dict[str, Any], n: int) -> None:
        if n > self.capacity:
            k, skip = k + n - self.capacity, n - self.capacity
            n = self.capacity
        else:
            skip = 0
        for name, arr in self._data.items():
            src = np.asarray(block[name], dtype=np.float32)[skip:skip + n]
            for i0, i1, off in self._spans(k, k + n):
                arr[i0:i1] = src[off:off + (i1 - i0)]

    def read(self, a: int, b: int, names: tuple[str, ...] = SIGNALS) -> dict[str, np.ndarray]:
        """Copies of samples ``[a, b)`` of the signals ``names``, clipped to what is held (``a``, ``b`` absolute).

        Returns a dict with ``first_sample`` (int) and one float32 array per signal.
        """
        with self.lock:
            self._flush()
            a, b = max(a, self.start), min(b, self.end)
            b = max(a, b)
            out: dict[str, Any] = {"first_sample": a}
            for name in names:
                arr = self._data[name]
                dst = np.empty(b - a, dtype=np.float32)
                for i0, i1, off in self._spans(a, b) if b > a else ():
                    dst[off:off + (i1 - i0)] = arr[i0:i1]
                out[name] = dst
            return out

    def bounds(self) -> tuple[int, int]:
        """``(start, end)`` under the lock (after :meth:`flush`)."""
        with self.lock:
            self._flush()
            return self.start, self.end
