"""The loop's clock: when a block is due, how late it was (a histogram), and overruns.

A driver with ``self_clocked = True`` paces the loop (mode ``driver``); otherwise a software
clock releases block ``k`` when its last sample is due, ``t0 + (k + n) / fs`` (mode
``software``), or nothing waits (``pacing.enabled = false``, mode ``none``). A block more
than one block period late is late; beyond ``overrun.buffer_ms`` the samples not covered in
time are lost and the clock is resynchronised (:meth:`Pacing.resync`).
"""

from __future__ import annotations

import math

import numpy as np

from piezo_hil.edges.config import DaemonConfig

__all__ = ["Pacing", "LATENESS_BIN_US"]

LATENESS_BIN_US = 10.0
"""Resolution of the lateness histogram (us); it spans 0 to 100 ms, the rest overflows."""
_N_BINS = 10_000


class Pacing:
    """The block clock and its lateness statistics (loop thread only).

    Parameters
    ----------
    config : DaemonConfig
        ``pacing`` and ``overrun`` are read.
    n : int
        Samples per block.
    fs : float
        Sample rate (Hz).
    """

    def __init__(self, config: DaemonConfig, n: int, fs: float) -> None:
        self._n = n
        self._fs = fs
        self._dt = 1.0 / fs
        self.block_s = n / fs
        self._enabled = config.pacing.enabled
        self.spin_s = config.pacing.spin_us * 1e-6
        self.buffer_s = config.overrun.buffer_ms * 1e-3
        self._buffer_ms = config.overrun.buffer_ms
        self.overrun_faults = config.overrun.action == "fault"
        """Whether an overrun faults an armed (or ramping) loop, else it is only an event."""
        self.mode = "none"
        self.t_anchor = 0.0
        self.k_anchor = 0
        self.hist = np.zeros(_N_BINS + 1, np.int64)
        self.blocks = 0
        self.late_blocks = 0
        self.worst_late_s = 0.0
        self.overruns = 0
        self.work_sum_s = 0.0
        self.work_max_s = 0.0

    def set_mode(self, self_clocked: bool) -> str:
        """``driver``, ``software`` or ``none``, for a driver that has its own clock or not."""
        self.mode = "driver" if self_clocked else ("software" if self._enabled else "none")
        return self.mode

    def anchor(self, now: float, k: int) -> None:
        """Block ``k`` starts at monotonic time ``now``: the clock counts from there."""
        self.t_anchor, self.k_anchor = now, k

    def due(self, k: int) -> float:
        """When block ``k`` is due (its last sample's time, monotonic)."""
        return self.t_anchor + (k - self.k_anchor + self._n) * self._dt

    def record(self, now: float, expected: float) -> float:
        """Record a block released at ``now`` that was due at ``expected``; returns its lateness (s)."""
        lateness = now - expected
        if lateness < 0.0:  # a driver clock ran ahead of the estimate: re-anchor
            self.t_anchor += lateness
            lateness = 0.0
        self.hist[min(int(lateness * 1e5), _N_BINS)] += 1
        if lateness > self.block_s:
            self.late_blocks += 1
            if lateness > self.worst_late_s:
                self.worst_late_s = lateness
        return lateness

    def resync(self, k: int, lateness: float, now: float) -> tuple[int, str]:
        """An overrun at block ``k``: resynchronise the clock; returns the samples lost and the text."""
        lost = int(round(lateness * self._fs))
        self.overruns += 1
        self.t_anchor = now - (k - self.k_anchor + self._n) * self._dt
        text = (f"block at sample {k} started {lateness * 1e3:.1f} ms late, beyond overrun.buffer_ms = "
                f"{self._buffer_ms}; {lost} samples lost, clock resynchronised")
        return lost, text

    def skip_block(self) -> None:
        """The clock moved on one block without samples (a block the driver refused)."""
        self.t_anchor += self.block_s

    def block_done(self, work_s: float) -> None:
        """A block took ``work_s`` seconds of work."""
        self.work_sum_s += work_s
        if work_s > self.work_max_s:
            self.work_max_s = work_s
        self.blocks += 1

    def percentiles_us(self, quantiles=(0.5, 0.99, 0.999)) -> dict[str, float | None]:
        """Block lateness percentiles (us, upper bin edge, resolution :data:`LATENESS_BIN_US`).

        ``max`` is the worst lateness of any block: exact for a late block (more than one
        block period), else the upper edge of the highest occupied bin.
        """
        hist = self.hist
        total = int(hist.sum())
        out: dict[str, float | None] = {}
        cum = np.cumsum(hist)
        for q in quantiles:
            name = "p" + f"{q * 100:g}".replace(".", "")
            if total == 0:
                out[name] = None
                continue
            idx = int(np.searchsorted(cum, math.ceil(q * total)))
            out[name] = (idx + 1) * LATENESS_BIN_US
        if total == 0:
            out["max"] = None
        elif self.worst_late_s > 0.0:
            out["max"] = self.worst_late_s * 1e6
        else:
            out["max"] = (int(np.flatnonzero(hist)[-1]) + 1) * LATENESS_BIN_US
        return out
