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
model's lag and mode), a program has two outputs: the *target* (what the deflection follows,
in time: the telemetry's ``reference_um``) and the pre-compensated reference ``r_pre`` that
the chain maps onto it (:mod:`piezo_hil.numerics.preview`), which enters the shaper in its
place (so ``shaped_um`` is ``S r_pre``, the compensator's input); without preview both are the
reference:

- sine: ``r_pre = offset + e(j) (amplitude / |G|) sin(2 pi f j / fs - angle G)``, faded in over
  the first ``ramp`` samples (a quintic smoothstep ``e``, a few resonance periods: no kick)
  and, after the sine's ``n`` samples, out to its final value over ``ramp`` more
  (``KIND_PREVIEW_SINE``); in the fades the envelope gets its second-order correction
  (:func:`~piezo_hil.numerics.preview.envelope_coefficients`: the chain's gain and delay vary
  across the fade's band; without it the fades miss the target by up to 10 % of the amplitude
  at 150 Hz, with it by 1 %). The chain delays that envelope by its group delay at ``f``,
  ``d`` samples (``description["preview"]["fade_delay_samples"]``), so the target is the sine
  as asked with that fade: ``offset + e(j - d) amplitude sin(2 pi f j / fs)``, faded out the
  same way ``d`` samples after ``r_pre`` (the program lasts ``n + ramp + ceil(d)`` samples);
  from ``ramp + d`` to ``n + d`` it is the sine as asked;
- trajectory: ``r_pre`` is the path held ``margin`` samples before and after and inverted
  within the preview band; the target is the path as asked, held the same ``margin`` samples
  before and after (``KIND_PREVIEW_TABLE``: one table, the target then ``r_pre``).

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
from piezo_hil.numerics.preview import envelope_coefficients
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
    "KIND_PREVIEW_TABLE",
    "PREVIEW_RAMP_PERIODS",
]

KIND_HOLD, KIND_SINE, KIND_TABLE, KIND_PREVIEW_SINE, KIND_PREVIEW_TABLE = 0, 1, 2, 3, 4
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


def _smooth_d1_py(x):
    """First derivative of :func:`_smooth_py` (0 outside (0, 1))."""
    if x <= 0.0 or x >= 1.0:
        return 0.0
    return 30.0 * x * x * (1.0 - x) * (1.0 - x)


def _smooth_d2_py(x):
    """Second derivative of :func:`_smooth_py` (0 outside (0, 1))."""
    if x <= 0.0 or x >= 1.0:
        return 0.0
    return 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)


_smooth_d1 = njit(cache=True)(_smooth_d1_py)
_smooth_d2 = njit(cache=True)(_smooth_d2_py)


def _reference_kernel_py(kind, j0, params, table, lo, hi, base_flags, limited_flag, out, pre, flags):
    """Evaluate a reference program over one block: the target and the shaper's input.

    Parameters
    ----------
    kind : int
        ``KIND_HOLD``, ``KIND_SINE``, ``KIND_TABLE``, ``KIND_PREVIEW_SINE`` or ``KIND_PREVIEW_TABLE``.
    j0 : int
        Program-relative index of the block's first sample (``sample - start_sample``, >= 0).
    params : ndarray, float64, shape (4,) or (16,)
        hold: ``[value, -, -, -]``; sine: ``[offset, amplitude, omega per sample (rad), n]``;
        trajectory: unused; previewed sine: ``[offset, r_pre's amplitude, omega, m (r_pre's end),
        phase (rad), ramp (samples), final, amplitude, d (the target's delay, samples), n (the
        sine's end), q1 (real, imag), q2 (real, imag), the offset's q1 (imag), q2 (real)]``
        (:func:`~piezo_hil.numerics.preview.envelope_coefficients`); previewed trajectory: ``[L, -, -, -]``.
    table : ndarray, float64, shape (m,)
        Trajectory samples at the loop rate (``KIND_TABLE``); the target then ``r_pre``, ``L``
        each (``KIND_PREVIEW_TABLE``).
    lo, hi : float
        Output range (um); values outside are clipped.
    base_flags : int
        Written to every ``flags[i]``.
    limited_flag : int
        OR-ed into ``flags[i]`` where the target or the shaper's input was clipped.
    out : ndarray, float64, shape (N,)
        Receives the target reference (um): what the deflection should follow.
    pre : ndarray, float64, shape (N,)
        Receives the shaper's input (um): ``r_pre`` with preview, else equal to ``out``.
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
            u = v
        elif kind == 2:
            last = table.shape[0] - 1
            v = table[j] if j < last else table[last]
            u = v
        elif kind == 3:
            m = params[3]
            final = params[6]
            ramp = params[5]
            th = params[2] * j + params[4]
            if ramp <= j < params[9]:  # between the fades: the sine advanced and scaled
                u = params[0] + params[1] * math.sin(th)
            elif j < m:  # a fade, corrected to second order (numerics.preview.envelope_coefficients)
                if j < ramp:
                    x = j / ramp
                    env, d1, d2 = _smooth(x), _smooth_d1(x) / ramp, _smooth_d2(x) / (ramp * ramp)
                    dc = params[0]
                else:
                    x = (m - j) / ramp
                    env, d1, d2 = _smooth(x), -_smooth_d1(x) / ramp, _smooth_d2(x) / (ramp * ramp)
                    dc = final + (env + params[14] * d1 - params[15] * d2) * (params[0] - final)
                ar = env + params[11] * d1 - params[12] * d2
                ai = -params[10] * d1 - params[13] * d2
                u = dc + params[1] * (ar * math.sin(th) + ai * math.cos(th))
            else:
                u = final
            d = params[8]
            if j < m + d:
                s = params[0] + _smooth((j - d) / ramp) * params[7] * math.sin(params[2] * j)
                v = final + _smooth((m + d - j) / ramp) * (s - final)
            else:
                v = final
        elif kind == 4:
            size = int(params[0])
            k = j if j < size - 1 else size - 1
            v = table[k]
            u = table[size + k]
        else:
            v = params[0]
            u = v
        f = base_flags
        if v < lo:
            v = lo
            f |= limited_flag
        elif v > hi:
            v = hi
            f |= limited_flag
        if u < lo:
            u = lo
            f |= limited_flag
        elif u > hi:
            u = hi
            f |= limited_flag
        out[i] = v
        pre[i] = u
        flags[i] = f


reference_kernel = njit(cache=True)(_reference_kernel_py)


@dataclass(frozen=True, eq=False)
class ReferenceProgram:
    """An immutable reference program (build with the ``*_program`` functions).

    Attributes
    ----------
    kind : int
        ``KIND_HOLD``, ``KIND_SINE``, ``KIND_TABLE``, ``KIND_PREVIEW_SINE`` or ``KIND_PREVIEW_TABLE``.
    params : ndarray, shape (4,) or (16,)
        Kernel parameters (see :func:`reference_kernel`).
    table : ndarray
        Resampled trajectory (``KIND_TABLE``; ``KIND_PREVIEW_TABLE``: the target then ``r_pre``),
        else one unused zero.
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
        """Unclipped target at program-relative sample ``j`` (for tests and tools)."""
        return self._at(j)[0]

    def shaper_input_at(self, j: int) -> float:
        """Unclipped shaper input at program-relative sample ``j``: ``r_pre`` with preview, else the target."""
        return self._at(j)[1]

    def _at(self, j: int) -> tuple[float, float]:
        out, pre = np.empty(1), np.empty(1)
        flags = np.empty(1, np.uint8)
        _reference_kernel_py(self.kind, int(j), self.params, self.table, -math.inf, math.inf, 0, 0, out, pre, flags)
        return float(out[0]), float(pre[0])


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
        The chain's linear path: feed the shaper the pre-compensated sine it maps onto this one
        in time, the target being the sine with its fade (module docstring), within
        :func:`~piezo_hil.numerics.preview.preview_band`.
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
    d = _group_delay_samples(preview, f)
    total = m + int(math.ceil(d))  # the target's fade-out ends d samples after r_pre's
    q1, q2 = envelope_coefficients(preview, f, d)  # the fades' envelopes, passed in time to second order
    p1, p2 = envelope_coefficients(preview, 0.0, d)  # and the fade-out's change of offset
    params = np.array([o, a_pre, w, float(m), phase, float(ramp), final, a, d, float(n), q1.real, q1.imag,
                       q2.real, q2.imag, p1.imag, p2.real])
    for j0 in (0, n):  # the fades' corrections may swing a little beyond the sine's amplitude
        pre = np.empty(ramp)
        reference_kernel(KIND_PREVIEW_SINE, j0, params, _EMPTY, -math.inf, math.inf, 0, 0, np.empty(ramp), pre,
                         np.empty(ramp, np.uint8))
        out = np.flatnonzero((pre < lo) | (pre > hi))
        if out.size:
            i = int(out[0])
            raise CommandError(
                f"amplitude_um = {a} um at {f} Hz: with preview the pre-compensated sine's fade reaches "
                f"{pre[i]:.6g} um at sample {j0 + i}, beyond the model's identified output range [{lo}, {hi}] um "
                "(lower the amplitude, or send preview = false)")
    info = {"enabled": True, "advance_ms": 1e3 * phase / (2.0 * math.pi * f), "gain": gain,
            "phase_deg": math.degrees(phase), "amplitude_um": a_pre, "ramp_samples": ramp, "fade_delay_samples": d}
    return ReferenceProgram(KIND_PREVIEW_SINE, params, _EMPTY, total, final,
                            {**desc, "samples": total, "preview": info})


def _group_delay_samples(chain: LinearChain, f: float) -> float:
    """The chain's group delay at ``f`` (samples, >= 0): how late it passes a slow envelope of a sine at ``f``."""
    df = 1e-3 * f
    ph = np.unwrap(np.angle(chain.response([f - df, f + df])))
    return max(0.0, float(-(ph[1] - ph[0]) / (2.0 * math.pi * 2.0 * df)) * chain.sample_rate_hz)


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

    With ``preview`` (module docstring) the shaper receives the path inverted within the
    preview band, with ``margin`` samples of lead-in and of settling, and the target is the
    path held over the same: it is followed from program sample ``margin``
    (``description["preview"]["lead_samples"]``) on.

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
    size = r_pre.shape[0]
    target = np.concatenate([np.full(margin, table[0]), table, np.full(size - margin - table.shape[0], table[-1])])
    info = {"enabled": True, "advance_ms": 1e3 * preview.delay_s(), "lead_samples": margin,
            "band_hz": [band[0], band[1]]}
    return ReferenceProgram(KIND_PREVIEW_TABLE, np.array([float(size), 0.0, 0.0, 0.0]),
                            np.ascontiguousarray(np.concatenate([target, r_pre])), size, float(r_pre[-1]),
                            {**desc, "samples": size, "preview": info})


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
                 "kernel_args", "_pre")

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
        self._pre = np.empty(0)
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

    @property
    def shaper_input(self) -> np.ndarray:
        """The shaper's input of the last :meth:`generate` without ``shaper_input`` (um)."""
        return self._pre

    def finished(self, sample: int) -> bool:
        """True once the active program holds its final value at ``sample``."""
        return sample - self._start >= self._program.n_samples

    def generate(self, first_sample: int, out: np.ndarray, flags: np.ndarray, base_flags: int = 0,
                 shaper_input: np.ndarray | None = None) -> None:
        """Fill one block: ``out`` (the target, um), ``flags`` (``base_flags``, plus the clip bit)
        and ``shaper_input`` (um; ``r_pre`` with preview, else ``out``'s values; default: an
        internal buffer, :attr:`shaper_input`).

        ``first_sample`` must be at or after the program's start.
        """
        pre = shaper_input
        if pre is None:
            if self._pre.shape[0] != out.shape[0]:  # allocates only when the block size changes
                self._pre = np.empty(out.shape[0])
            pre = self._pre
        reference_kernel(self._kind, first_sample - self._start, self._params, self._table,
                         self._lo, self._hi, base_flags, self._flag, out, pre, flags)
        self.last_um = out[-1]
