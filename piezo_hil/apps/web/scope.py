"""What one page's scope receives: binary frames of min/max envelopes, cut from the :class:`SampleRing`.

A page asks for a window (10 ms to 60 s) and its plot width; :class:`ScopeStream` then sends,
at each tick, only the pixel columns that changed since the previous frame (columns are
aligned on absolute sample indices, the newest one partial), so the cost per frame is the
new samples, not the window. Frame layout (little-endian), read by ``console.js``:

- 8 float64: ``kind`` (:data:`KINDS`), ``first_col``, ``spc`` (samples per column), ``ncols``,
  ``end`` (one past the newest sample), ``sample_rate_hz``, ``first_sample``, ``extra``
  (the step's sample of a trigger frame);
- float32 ``lo`` then ``hi`` (``ncols`` each) of every signal of
  :data:`~piezo_hil.edges.telemetry.SIGNALS`, in that order.

An XY frame (``kind`` 5) has ``ncols`` pairs: float32 ``reference_um`` then ``deflection_um``.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from piezo_hil.apps.web.decimate import envelope, samples_per_column, stride_points
from piezo_hil.apps.web.ring import SampleRing
from piezo_hil.edges.telemetry import SIGNALS
from piezo_hil.formatting import json_ready

__all__ = ["ScopeStream", "KINDS", "WINDOW_S", "step_report"]

KINDS = {"reset": 1, "append": 2, "trigger": 3, "zoom": 4, "xy": 5}
"""Frame kinds (the first float64 of a frame)."""

WINDOW_S = (0.01, 60.0)
"""The selectable time window (s)."""

_HEADER = struct.Struct("<8d")
_XY_MAX_S = 2.0
_XY_POINTS = 1500
_PRE = 0.1  # of a trigger frame's window, before the step


def _frame(kind: str, first_col: int, spc: int, end: int, fs: float, first_sample: int,
           signals: dict[str, np.ndarray], extra: float = 0.0) -> bytes:
    parts = []
    ncols = 0
    for name in SIGNALS:
        lo, hi = envelope(signals[name], spc)
        ncols = lo.size
        parts += [lo.astype("<f4", copy=False).tobytes(), hi.astype("<f4", copy=False).tobytes()]
    header = _HEADER.pack(KINDS[kind], first_col, spc, ncols, end, fs, first_sample, extra)
    return header + b"".join(parts)


class ScopeStream:
    """The envelope stream of one page.

    Parameters
    ----------
    ring : SampleRing
        The rig's telemetry.
    """

    def __init__(self, ring: SampleRing) -> None:
        self.ring = ring
        self.window_s = 0.1
        self.width = 800
        self._next: int | None = None  # start of the newest (partial) column already sent
        self.spc = 1

    def set_view(self, window_s: float, width: int) -> None:
        """Show ``window_s`` seconds on ``width`` pixel columns (clipped to :data:`WINDOW_S`, 50..4000 px)."""
        self.window_s = float(min(max(float(window_s), WINDOW_S[0]), WINDOW_S[1]))
        self.width = int(min(max(int(width), 50), 4000))
        self._next = None

    def _fs(self) -> float:
        return self.ring.sample_rate_hz or 20_000.0

    def window_samples(self) -> int:
        """Samples in the current window."""
        return max(1, int(round(self.window_s * self._fs())))

    def frame(self) -> bytes | None:
        """The next live frame (``reset`` after a view change or a jump, else ``append``); None if no new sample."""
        start, end = self.ring.bounds()
        if end <= start:
            return None
        fs = self._fs()
        w = self.window_samples()
        spc = samples_per_column(w, self.width)
        if self._next is None or spc != self.spc or end < self._next or end - self._next > w:
            self.spc = spc
            a = -(-max(start, end - w) // spc) * spc
            kind = "reset"
        else:
            a = self._next
            if end <= a and end % spc == 0:
                return None
            kind = "append"
        if end <= a:
            return None
        data = self.ring.read(a, end)
        a = int(data["first_sample"])
        self._next = (end // spc) * spc
        return _frame(kind, a // spc, spc, end, fs, a, data)

    def snapshot(self, a: int, b: int, kind: str, width: int | None = None, extra: float = 0.0) -> bytes | None:
        """One frame of samples ``[a, b)`` at ``width`` columns (a ``trigger`` or ``zoom`` frame); None if none held."""
        start, end = self.ring.bounds()
        a, b = max(int(a), start), min(int(b), end)
        if b <= a:
            return None
        spc = samples_per_column(b - a, int(width or self.width))
        a = (a // spc) * spc if (a // spc) * spc >= start else -(-a // spc) * spc
        data = self.ring.read(a, b)
        a = int(data["first_sample"])
        return _frame(kind, a // spc, spc, end, self._fs(), a, data, extra)

    def trigger_span(self, sample: int) -> tuple[int, int]:
        """Samples ``[a, b)`` of a trigger frame on a step at ``sample``: 10 % of the window before it."""
        w = self.window_samples()
        pre = int(round(_PRE * w))
        return sample - pre, sample - pre + w

    def xy(self) -> bytes | None:
        """The XY frame: reference against deflection over the last min(window, 2 s)."""
        start, end = self.ring.bounds()
        n = min(self.window_samples(), int(_XY_MAX_S * self._fs()))
        data = self.ring.read(end - n, end, ("reference_um", "deflection_um"))
        x, y = stride_points(data["reference_um"], data["deflection_um"], _XY_POINTS)
        if x.size == 0:
            return None
        header = _HEADER.pack(KINDS["xy"], 0, 1, x.size, end, self._fs(), data["first_sample"], 0.0)
        return header + x.astype("<f4").tobytes() + y.astype("<f4").tobytes()


def step_report(ring: SampleRing, sample: int, end: int, target_um: float) -> dict[str, Any]:
    """Overshoot and settling of the step at ``sample`` from the deflection in ``[sample, end)``.

    Computed by :func:`piezo_hil.analysis.step_metrics` at full resolution, from the value
    just before the step to the mean of the record's tail; ``error`` says why when it cannot be.
    """
    from piezo_hil.analysis import step_metrics
    from piezo_hil.errors import PiezoHilError

    data = ring.read(sample - 1, end)
    y = np.asarray(data["deflection_um"], dtype=np.float64)
    out: dict[str, Any] = {"sample": int(sample), "target_um": float(target_um)}
    if y.size < 3 or int(data["first_sample"]) != sample - 1:
        return {**out, "error": "the samples around the step are no longer held"}
    if not np.all(np.isfinite(y)):
        return {**out, "error": "the deflection is invalid (NaN) during the step"}
    fs = ring.sample_rate_hz or 20_000.0
    t = np.arange(y.size - 1) / fs
    try:
        m = step_metrics(t, y[1:], initial=float(y[0]))
    except (PiezoHilError, ValueError) as exc:
        return {**out, "error": f"no step to measure: {exc}"}
    # JSON has no inf or NaN: None (a settling time past the record, a rise never reaching 90 %)
    return json_ready({**out, "overshoot_percent": m.overshoot_percent, "settling_time_s": m.settling_time_s,
                       "rise_time_s": m.rise_time_s, "initial_um": m.initial, "final_um": m.final,
                       "record_s": float(t[-1])})
