"""The reference generator: hold/step, sine and sampled trajectories, one kernel call per block.

A reference *program* (:class:`ReferenceProgram`) is built once, off the loop thread, when
a command arrives (the trajectory is resampled to the loop rate then); the loop thread
only swaps it in at a block boundary and evaluates it by sample index, so a block costs
one numba call whatever the program. The output is clipped to the model's identified
range, with a flag bit on every clipped sample.

Programs, as a function of ``j = sample - start_sample``:

- hold (a step): ``value``;
- sine: ``offset + amplitude sin(2 pi f j / fs)`` for ``j < n``, then its value at ``j = n``
  (``n = round(cycles fs / f)``: the offset for whole cycles);
- trajectory: the path resampled at the loop rate, ``table[j]``, then its last point.

With preview (a :class:`~piezo_hil.numerics.preview.LinearChain`: the active shaper, the
model's lag and mode), the program emits instead the reference the chain maps onto the one
asked for, in time (:mod:`piezo_hil.numerics.preview`; the telemetry's ``reference_um`` is
that pre-compensated reference, the reply's ``reference.preview`` says so):

- sine: ``offset + e(j) (amplitude / |G|) sin(2 pi f j / fs - angle G)``, faded in over the
  first ``ramp`` samples (a quintic smoothstep ``e``, a few resonance periods: no kick; the
  start transient) and, after the sine's ``n`` samples, out to its final value over ``ramp``
  more (``KIND_PREVIEW_SINE``, ``n + ramp`` samples): followed in time from ``ramp`` to ``n``;
- trajectory: the path held ``margin`` samples before and after and inverted within the
  preview band (a table); the path is followed from program sample ``margin`` on.

Steps are never previewed: they keep the shaper's minimum-time shaping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from piezo_hil.errors import CommandError, ConfigError
from piezo_hil.flags import FLAG_REFERENCE_LIMITED
from piezo_hil.numerics.preview import BAND_FRACTION_OF_MODE
from piezo_hil.numerics.preview import LinearChain
from piezo_hil.numerics.preview import invert_path
from piezo_hil.numerics.preview import path_margin_samples
from piezo_hil.numerics.preview import preview_band

__all__ = [
    "ReferenceProgram",
    "ReferenceGenerator",
    "hold_program",
    "sine_program",
    "trajectory_program",
    "resample_path",
    "reference_kernel",
    "KIND_HOLD",
    "KIND_SINE",
    "KIND_TABLE",
    "KIND_PREVIEW_SINE",
    "PREVIEW_RAMP_PERIODS",
]

KIND_HOLD, KIND_SINE, KIND_TABLE, KIND_PREVIEW_SINE = 0, 1, 2, 3
_EMPTY = np.zeros(1)

PREVIEW_RAMP_PERIODS = 4.0
"""A previewed sine fades in (and out) over this many periods of the model's mode (8 ms for the
shipped one), at most half the sine: a C2 ramp over N periods leaves about ``1/N^3`` of its
amplitude as vibration, with no shaper."""


def _smooth_py(x):
    """Quintic smoothstep of ``x`` clipped to [0, 1] (:func:`piezo_hil.numerics.preview.smoothstep`)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


_smooth = njit(cache=True)(_smooth_py)  # callable from the Python kernel too


def _reference_kernel_py(kind, j0, params, table, lo, hi, base_flags, limited_flag, out, flags):
    """Evaluate a reference program over one block.

    Parameters
    ----------
    kind : int
        ``KIND_HOLD``, ``KIND_SINE`` or ``KIND_TABLE``.
    j0 : int
        Program-relative index of the block's first sample (``sample - start_sample``, >= 0).
    params : ndarray, float64, shape (4,) or (8,)
        hold: ``[value, -, -, -]``; sine: ``[offset, amplitude, omega per sample (rad), n]``;
        previewed sine: ``[offset, amplitude, omega, n, phase (rad), ramp (samples), final, -]``.
    table : ndarray, float64, shape (m,)
        Trajectory samples at the loop rate (``KIND_TABLE``).
    lo, hi : float
        Output range (um); values outside are clipped.
    base_flags : int
        Written to every ``flags[i]``.
    limited_flag : int
        OR-ed into ``flags[i]`` where the value was clipped.
    out : ndarray, float64, shape (N,)
        Receives the reference (um).
    flags : ndarray, uint8, shape (N,)
        Receives the flags.
    """
    n = out.shape[0]
    for i in range(n):
        j = j0 + i
        if kind == 1:
            m = params[3]
            if j < m:
                v = params[0] + params[1] * math.sin(params[2] * j)
            else:
                v = params[0] + params[1] * math.sin(params[2] * m)
        elif kind == 2:
            last = table.shape[0] - 1
            v = table[j] if j < last else table[last]
        elif kind == 3:
            m = params[3]
            final = params[6]
            if j < m:
                ramp = params[5]
                s = params[0] + _smooth(j / ramp) * params[1] * math.sin(params[2] * j + params[4])
                v = final + _smooth((m - j) / ramp) * (s - final)
            else:
                v = final
        else:
            v = params[0]
        f = base_flags
        if v < lo:
            v = lo
            f |= limited_flag
        elif v > hi:
            v = hi
            f |= limited_flag
        out[i] = v
        flags[i] = f


reference_kernel = njit(cache=True)(_reference_kernel_py)


@dataclass(frozen=True, eq=False)
class ReferenceProgram:
    """An immutable reference program (build with the ``*_program`` functions).

    Attributes
    ----------
    kind : int
        ``KIND_HOLD``, ``KIND_SINE`` or ``KIND_TABLE``.
    params : ndarray, shape (4,)
        Kernel parameters (see :func:`reference_kernel`).
    table : ndarray
        Resampled trajectory (``KIND_TABLE``), else one unused zero.
    n_samples : int
        Samples until the program holds its final value (0 for a hold).
    final_um : float
        The value held after the program ends (um).
    description : dict
        JSON-ready summary for status and replies.
    """

    kind: int
    params: np.ndarray
    table: np.ndarray
    n_samples: int
    final_um: float
    description: dict[str, Any] = field(default_factory=dict)

    def value_at(self, j: int) -> float:
        """Unclipped value at program-relative sample ``j`` (for tests and tools)."""
        out = np.empty(1)
        flags = np.empty(1, np.uint8)
        _reference_kernel_py(self.kind, int(j), self.params, self.table, -math.inf, math.inf, 0, 0, out, flags)
        return float(out[0])


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise CommandError(f"{name}: must be a finite number, got {value!r}")
    return v


def hold_program(value_um: float) -> ReferenceProgram:
    """Hold ``value_um`` (a step to it, when it differs from the current reference)."""
    v = _finite("target_um", value_um)
    return ReferenceProgram(KIND_HOLD, np.array([v, 0.0, 0.0, 0.0]), _EMPTY, 0, v,
                            {"kind": "hold", "value_um": v})


def sine_program(amplitude_um: float, frequency_hz: float, offset_um: float, cycles: float,
                 sample_rate_hz: float, *, preview: LinearChain | None = None,
                 range_um: tuple[float, float] = (-math.inf, math.inf)) -> ReferenceProgram:
    """``offset + amplitude sin(2 pi f t)`` for ``cycles`` periods from phase 0, then hold.

    Parameters
    ----------
    amplitude_um, offset_um : float
        um.
    frequency_hz : float
        Hz, ``0 < f < sample_rate_hz / 2``.
    cycles : float
        Periods, > 0 (lasting ``round(cycles fs / f)`` samples).
    sample_rate_hz : float
        Loop rate.
    preview : LinearChain, optional
        The chain's linear path: emit the pre-compensated sine it maps onto this one in time
        (module docstring), within :func:`~piezo_hil.numerics.preview.preview_band`.
    range_um : (float, float)
        With preview: the pre-compensated sine and the shaper's output of it must stay inside.

    Raises
    ------
    CommandError
        For a non-finite value, a frequency outside ``(0, fs/2)`` or non-positive cycles; with
        preview, an amplitude preview would take out of ``range_um`` (naming the field, the value
        and the bound). A sine above the preview band runs unpreviewed, and its description's
        ``preview`` says why.
    """
    a = _finite("amplitude_um", amplitude_um)
    f = _finite("frequency_hz", frequency_hz)
    o = _finite("offset_um", offset_um)
    c = _finite("cycles", cycles)
    fs = float(sample_rate_hz)
    if not 0.0 < f < fs / 2.0:
        raise CommandError(f"frequency_hz = {f} Hz must be in (0, {fs / 2.0}) Hz (below Nyquist)")
    if not c > 0.0:
        raise CommandError(f"cycles = {c} must be > 0")
    n = int(round(c * fs / f))
    w = 2.0 * math.pi * f / fs
    final = o + a * math.sin(w * n)
    desc = {"kind": "sine", "amplitude_um": a, "frequency_hz": f, "offset_um": o, "cycles": c, "samples": n}
    if preview is None:
        return ReferenceProgram(KIND_SINE, np.array([o, a, w, float(n)]), _EMPTY, n, final,
                                {**desc, "preview": {"enabled": False}})
    _same_rate(preview, fs)
    _, stop = preview_band(preview)
    if f > stop:  # beyond the band preview would amplify the model's error: the sine runs as asked
        why = (f"frequency_hz = {f} Hz is above the preview band's edge {stop:.4g} Hz (at most "
               f"{BAND_FRACTION_OF_MODE:g} of the model's mode, {preview.mode_hz:.4g} Hz, and where the shaper, "
               "lag and mode pass at least half the amplitude)")
        return ReferenceProgram(KIND_SINE, np.array([o, a, w, float(n)]), _EMPTY, n, final,
                                {**desc, "preview": {"enabled": False, "reason": why}})
    g = complex(preview.response(f)[0])
    gain, phase = 1.0 / abs(g), -math.atan2(g.imag, g.real)
    a_pre = a * gain
    a_shaped = a / abs(complex(preview.plant_response(f)[0]))  # the compensator's input: S r_pre
    lo, hi = float(range_um[0]), float(range_um[1])
    for what, amp in (("the pre-compensated sine", a_pre), ("its shaped reference (the compensator's input)", a_shaped)):
        if not (lo <= o - amp and o + amp <= hi):
            room = min(o - lo, hi - o)
            raise CommandError(
                f"amplitude_um = {a} um at {f} Hz: with preview {what} swings {amp:.4g} um around "
                f"offset_um = {o}, beyond the model's identified output range [{lo}, {hi}] um; at most "
                f"{max(room, 0.0) * a / amp:.4g} um with preview at this frequency (or send preview = false)")
    ramp = int(max(1, min(round(PREVIEW_RAMP_PERIODS * fs / preview.mode_hz), n)))
    m = n + ramp  # the fade-out follows the sine's end: the whole sine is followed in time
    params = np.array([o, a_pre, w, float(m), phase, float(ramp), final, 0.0])
    info = {"enabled": True, "advance_ms": 1e3 * phase / (2.0 * math.pi * f), "gain": gain,
            "phase_deg": math.degrees(phase), "amplitude_um": a_pre, "ramp_samples": ramp}
    return ReferenceProgram(KIND_PREVIEW_SINE, params, _EMPTY, m, final, {**desc, "samples": m, "preview": info})


def _same_rate(chain: LinearChain, fs: float) -> None:
    if abs(chain.sample_rate_hz - fs) > 1e-9 * fs:
        raise CommandError(f"preview: the chain is sampled at {chain.sample_rate_hz} Hz, the loop at {fs} Hz")


def resample_path(points_um, dt_s: float, sample_rate_hz: float) -> np.ndarray:
    """Resample a path given every ``dt_s`` to the loop rate, linearly.

    Returns
    -------
    ndarray
        ``floor((len - 1) dt fs) + 1`` samples, ``table[j]`` at ``t = j / fs``; the first
        sample equals ``points_um[0]``.
    """
    p = np.asarray(points_um, dtype=np.float64)
    if p.ndim != 1 or p.shape[0] < 2:
        raise CommandError(f"points_um: need a list of at least 2 numbers, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        i = int(np.flatnonzero(~np.isfinite(p))[0])
        raise CommandError(f"points_um[{i}]: must be finite, got {p[i]}")
    dt = _finite("dt_s", dt_s)
    if not dt > 0:
        raise CommandError(f"dt_s = {dt} s must be > 0")
    fs = float(sample_rate_hz)
    duration = (p.shape[0] - 1) * dt
    m = int(math.floor(duration * fs + 1e-9)) + 1
    t = np.arange(m) / fs
    return np.interp(t, np.arange(p.shape[0]) * dt, p)


def trajectory_program(points_um, dt_s: float, sample_rate_hz: float, *, preview: LinearChain | None = None,
                       range_um: tuple[float, float] = (-math.inf, math.inf)) -> ReferenceProgram:
    """A sampled path resampled to the loop rate (:func:`resample_path`), then hold its last point.

    With ``preview`` (module docstring) the program is the path inverted within the preview
    band, with ``margin`` samples of lead-in and of settling: the path is followed from
    program sample ``margin`` (``description["preview"]["lead_samples"]``) on.

    Raises
    ------
    CommandError
        For a bad path (:func:`resample_path`); with preview, a path whose pre-compensated
        reference or its shaped reference leaves ``range_um`` (naming where and the bound).
    """
    # kept writable: a read-only array is another numba type (a second compilation)
    table = np.ascontiguousarray(resample_path(points_um, dt_s, sample_rate_hz))
    final = float(np.asarray(points_um, dtype=np.float64)[-1])
    desc = {"kind": "trajectory", "points": int(len(points_um)), "dt_s": float(dt_s), "samples": int(table.shape[0])}
    if preview is None:
        return ReferenceProgram(KIND_TABLE, np.zeros(4), table, int(table.shape[0]), final,
                                {**desc, "preview": {"enabled": False}})
    fs = float(sample_rate_hz)
    _same_rate(preview, fs)
    band = preview_band(preview)
    margin = path_margin_samples(preview, band)
    r_pre, shaped = invert_path(table, preview, band, margin)
    lo, hi = float(range_um[0]), float(range_um[1])
    for what, x in (("the pre-compensated reference", r_pre), ("its shaped reference (the compensator's input)", shaped)):
        out = np.flatnonzero((x < lo) | (x > hi))
        if out.size:
            i = int(out[0])
            raise CommandError(
                f"points_um: with preview {what} reaches {x[i]:.4g} um at {(i - margin) / fs:.6g} s into the path, "
                f"outside the model's identified output range [{lo}, {hi}] um (the path is too fast or too "
                "close to the range's edge there); send preview = false to run it without")
    table = np.ascontiguousarray(r_pre)
    info = {"enabled": True, "advance_ms": 1e3 * preview.delay_s(), "lead_samples": margin,
            "band_hz": [band[0], band[1]]}
    return ReferenceProgram(KIND_TABLE, np.zeros(4), table, int(table.shape[0]), float(table[-1]),
                            {**desc, "samples": int(table.shape[0]), "preview": info})


class ReferenceGenerator:
    """Evaluates the active program per block, clipped to the reference range.

    Parameters
    ----------
    sample_rate_hz : float
        Loop rate (Hz).
    range_um : (float, float)
        Reference range (the model's identified output range); outputs are clipped to it.
    limited_flag : int
        Flag bit set on clipped samples (default :data:`piezo_hil.flags.FLAG_REFERENCE_LIMITED`).

    Examples
    --------
    >>> gen = ReferenceGenerator(20000.0, (0.0, 15.0))
    >>> gen.start(hold_program(5.0), start_sample=100)
    >>> out, flags = np.empty(4), np.empty(4, np.uint8)
    >>> gen.generate(100, out, flags)
    >>> out.tolist()
    [5.0, 5.0, 5.0, 5.0]
    """

    __slots__ = ("_fs", "_lo", "_hi", "_flag", "_program", "_kind", "_params", "_table", "_start", "last_um",
                 "kernel_args")

    def __init__(self, sample_rate_hz: float, range_um: tuple[float, float], limited_flag: int = FLAG_REFERENCE_LIMITED) -> None:
        lo, hi = float(range_um[0]), float(range_um[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError(f"reference range_um: must be finite (low, high) with low < high, got {list(range_um)}")
        if not float(sample_rate_hz) > 0:
            raise ConfigError(f"sample_rate_hz: must be > 0, got {sample_rate_hz}")
        self._fs = float(sample_rate_hz)
        self._lo, self._hi = lo, hi
        self._flag = int(limited_flag)
        self.last_um = min(max(0.0, lo), hi)
        self.start(hold_program(self.last_um), 0)

    @property
    def range_um(self) -> tuple[float, float]:
        """The clipping range (um)."""
        return (self._lo, self._hi)

    @property
    def program(self) -> ReferenceProgram:
        """The active program."""
        return self._program

    @property
    def start_sample(self) -> int:
        """Loop sample at which the active program started."""
        return self._start

    def start(self, program: ReferenceProgram, start_sample: int) -> None:
        """Run ``program`` from loop sample ``start_sample`` (call at a block boundary)."""
        self._program = program
        self._kind = int(program.kind)
        self._params = program.params
        self._table = program.table
        self._start = int(start_sample)
        # for a caller fusing kernels (piezo_hil.chain): reference_kernel's arguments but j0 and base_flags
        self.kernel_args = (self._kind, self._params, self._table, self._lo, self._hi, self._flag)

    def finished(self, sample: int) -> bool:
        """True once the active program holds its final value at ``sample``."""
        return sample - self._start >= self._program.n_samples

    def generate(self, first_sample: int, out: np.ndarray, flags: np.ndarray, base_flags: int = 0) -> None:
        """Fill one block: ``out`` (um) and ``flags`` (``base_flags``, plus the clip bit).

        ``first_sample`` must be at or after the program's start.
        """
        reference_kernel(self._kind, first_sample - self._start, self._params, self._table,
                         self._lo, self._hi, base_flags, self._flag, out, flags)
        self.last_um = out[-1]
