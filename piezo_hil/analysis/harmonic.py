"""Frequency response from recorded runs: gain and phase of a sine, a sweep, a chirp.

- :class:`SineFit` / :func:`fit_sine`: least-squares fit of ``c + a cos(phi) + b sin(phi)``
  to one or more signals at a known drive phase ``phi`` (a lock-in that stays exact on
  a non-integer number of cycles). :class:`SineFit` accumulates block by block, so a
  long sine is fitted without keeping its samples.
- :func:`gain_phase`: the ratio of an output's complex amplitude to the reference's.
- :class:`CrossSpectrum` / :func:`transfer_estimate`: Welch H1 estimate
  ``H = S_yr / S_rr`` with coherence, accumulated frame by frame (for a chirp or any
  broadband trajectory).
- :func:`harmonic_response` and :func:`resonance_peak`: the magnitude/phase curve over a
  sweep and its resonance peak (the paper's Fig. 12), refined by a parabola in
  ``(log f, dB)``.

Complex amplitudes follow ``x(phi) = offset + Re(A exp(i phi))``, so a gain ``G = A_y / A_r``
has ``|G|`` the amplitude ratio and ``angle(G)`` the phase of the output relative to the
reference (negative: lagging).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_hil.errors import ModelError

__all__ = [
    "SineFit",
    "fit_sine",
    "GainPhase",
    "gain_phase",
    "CrossSpectrum",
    "transfer_estimate",
    "Peak",
    "HarmonicResponse",
    "harmonic_response",
    "resonance_peak",
]


class SineFit:
    """Streaming least-squares fit of ``offset + Re(A exp(i phi))`` to several signals.

    Parameters
    ----------
    n_signals : int
        Number of signals fitted against the same phase (>= 1).

    Notes
    -----
    Only the 3x3 normal equations are kept (``O(1)`` memory): the regressors
    ``[1, cos phi, sin phi]`` are exactly orthogonal only over whole cycles, and the
    full least-squares solve removes the leakage of a fractional cycle or a slowly
    drifting offset's mean.

    Examples
    --------
    >>> phi = 2 * np.pi * 5.0 * np.arange(2000) / 1000.0
    >>> fit = SineFit(1)
    >>> fit.update(phi[:700], 1.0 + 2.0 * np.sin(phi[:700]))
    >>> fit.update(phi[700:], 1.0 + 2.0 * np.sin(phi[700:]))
    >>> offset, amp = fit.result()
    >>> round(float(offset[0]), 6), np.round(amp[0], 6)
    (1.0, np.complex128(-2j))
    """

    def __init__(self, n_signals: int = 1) -> None:
        if not (isinstance(n_signals, (int, np.integer)) and n_signals >= 1):
            raise ModelError(f"n_signals: must be an integer >= 1, got {n_signals!r}")
        self._gram = np.zeros((3, 3))
        self._cross = np.zeros((3, int(n_signals)))
        self._count = 0

    @property
    def count(self) -> int:
        """Samples accumulated so far."""
        return self._count

    def update(self, phase_rad: np.ndarray, *signals: np.ndarray) -> None:
        """Add samples: the drive phase (rad) and one array per signal, all of equal length."""
        if len(signals) != self._cross.shape[1]:
            raise ModelError(f"signals: expected {self._cross.shape[1]} arrays, got {len(signals)}")
        phi = np.asarray(phase_rad, dtype=np.float64)
        if phi.size == 0:
            return
        x = np.empty((phi.shape[0], 3))
        x[:, 0] = 1.0
        np.cos(phi, out=x[:, 1])
        np.sin(phi, out=x[:, 2])
        ys = np.empty((phi.shape[0], len(signals)))
        for i, s in enumerate(signals):
            ys[:, i] = s
        self._gram += x.T @ x
        self._cross += x.T @ ys
        self._count += phi.shape[0]

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (n_signals,) and complex amplitudes ``A = a - i b`` (n_signals,).

        Raises
        ------
        ModelError
            If fewer than 3 samples were added or the phase does not vary enough to
            separate the cosine from the sine (a singular fit).
        """
        if self._count < 3:
            raise ModelError(f"SineFit: {self._count} samples accumulated, need at least 3")
        cond = np.linalg.cond(self._gram)
        if not cond < 1e10:
            raise ModelError(f"SineFit: the drive phase does not span enough of a cycle (condition number {cond:.3g})")
        coef = np.linalg.solve(self._gram, self._cross)
        return coef[0].copy(), coef[1] - 1j * coef[2]


def fit_sine(phase_rad, *signals) -> tuple[np.ndarray, np.ndarray]:
    """One-shot :class:`SineFit`: offsets and complex amplitudes of ``signals`` at ``phase_rad``.

    Parameters
    ----------
    phase_rad : array_like, shape (N,)
        Drive phase of each sample (rad), e.g. ``2 pi f j / fs``.
    *signals : array_like, shape (N,)
        Signals to fit.

    Returns
    -------
    offsets, amplitudes : ndarray
        One real offset and one complex amplitude per signal.
    """
    fit = SineFit(len(signals))
    fit.update(np.asarray(phase_rad, dtype=np.float64), *(np.asarray(s, dtype=np.float64) for s in signals))
    return fit.result()


@dataclass(frozen=True)
class GainPhase:
    """Output/reference ratio at one frequency.

    Attributes
    ----------
    frequency_hz : float
        Drive frequency (Hz).
    gain : float
        Amplitude ratio ``|A_out / A_ref|`` (dimensionless for um/um).
    gain_db : float
        ``20 log10(gain)`` (dB).
    phase_deg : float
        Phase of the output relative to the reference, in (-180, 180] degrees.
    """

    frequency_hz: float
    gain: float
    gain_db: float
    phase_deg: float

    @classmethod
    def from_complex(cls, frequency_hz: float, g: complex) -> GainPhase:
        """Build from a complex ratio ``g``."""
        mag = float(abs(g))
        return cls(float(frequency_hz), mag, 20.0 * math.log10(mag) if mag > 0 else -math.inf,
                   float(np.degrees(np.angle(g))))


def gain_phase(reference, output, frequency_hz: float, sample_rate_hz: float, start_index: int = 0) -> GainPhase:
    """Gain and phase of ``output`` relative to ``reference`` at the drive frequency.

    Parameters
    ----------
    reference, output : array_like, shape (N,)
        Samples of the reference (um) and the response (um, or V).
    frequency_hz : float
        Drive frequency (Hz), ``0 < f < fs / 2``.
    sample_rate_hz : float
        Sample rate (Hz).
    start_index : int
        Index of the first sample relative to the sine's phase origin (the phase of
        sample ``k`` is ``2 pi f (start_index + k) / fs``; it cancels in the ratio).

    Returns
    -------
    GainPhase

    Raises
    ------
    ModelError
        For mismatched lengths, a frequency outside ``(0, fs/2)``, or a reference without
        a component at the drive frequency.
    """
    r = np.asarray(reference, dtype=np.float64)
    y = np.asarray(output, dtype=np.float64)
    if r.shape != y.shape or r.ndim != 1:
        raise ModelError(f"output: shape {y.shape} must equal the reference's shape {r.shape} (1-D)")
    if not 0 < frequency_hz < sample_rate_hz / 2:
        raise ModelError(f"frequency_hz = {frequency_hz} Hz must be in (0, {sample_rate_hz / 2}) Hz")
    phi = 2.0 * math.pi * frequency_hz * (start_index + np.arange(r.shape[0])) / sample_rate_hz
    _, amp = fit_sine(phi, r, y)
    if not abs(amp[0]) > 0:
        raise ModelError(f"reference: no component at {frequency_hz} Hz")
    return GainPhase.from_complex(frequency_hz, amp[1] / amp[0])


class CrossSpectrum:
    """Streaming Welch estimate of the transfer function from ``r`` to ``y``.

    Hann-windowed frames of ``nfft`` samples with 50 % overlap; only one frame of
    history and the accumulated spectra are kept.

    Parameters
    ----------
    nfft : int
        Frame length (samples, >= 16).
    sample_rate_hz : float
        Sample rate (Hz).
    """

    def __init__(self, nfft: int, sample_rate_hz: float) -> None:
        if not (isinstance(nfft, (int, np.integer)) and nfft >= 16):
            raise ModelError(f"nfft: must be an integer >= 16, got {nfft!r}")
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise ModelError(f"sample_rate_hz = {sample_rate_hz} must be finite and > 0")
        self.nfft = int(nfft)
        self.sample_rate_hz = float(sample_rate_hz)
        self._hop = self.nfft // 2
        self._window = np.hanning(self.nfft + 2)[1:-1]
        self._buf = np.zeros((2, self.nfft))
        self._fill = 0
        self._srr = np.zeros(self.nfft // 2 + 1)
        self._syy = np.zeros_like(self._srr)
        self._syr = np.zeros(self.nfft // 2 + 1, dtype=np.complex128)
        self.frames = 0

    def update(self, r, y) -> None:
        """Add samples of the reference ``r`` and the response ``y`` (equal lengths)."""
        r = np.asarray(r, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        i, n = 0, r.shape[0]
        while i < n:
            take = min(n - i, self.nfft - self._fill)
            self._buf[0, self._fill : self._fill + take] = r[i : i + take]
            self._buf[1, self._fill : self._fill + take] = y[i : i + take]
            self._fill += take
            i += take
            if self._fill == self.nfft:
                self._frame(self._buf)
                self._buf[:, : self.nfft - self._hop] = self._buf[:, self._hop :]
                self._fill = self.nfft - self._hop

    def _frame(self, frame: np.ndarray) -> None:
        x = frame - frame.mean(axis=1, keepdims=True)
        spec = np.fft.rfft(x * self._window, axis=1)
        self._srr += np.abs(spec[0]) ** 2
        self._syy += np.abs(spec[1]) ** 2
        self._syr += spec[1] * np.conj(spec[0])
        self.frames += 1

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Frequencies (Hz), ``H`` (complex), coherence (0..1) and the reference's power per bin.

        A record shorter than one frame is analysed as one zero-padded frame.

        Raises
        ------
        ModelError
            If no sample was added.
        """
        srr, syy, syr = self._srr, self._syy, self._syr
        if self.frames == 0:
            if self._fill < 16:
                raise ModelError(f"CrossSpectrum: {self._fill} samples accumulated, need at least 16")
            part = self._buf[:, : self._fill]
            part = part - part.mean(axis=1, keepdims=True)
            win = np.hanning(self._fill + 2)[1:-1]
            spec = np.fft.rfft(part * win, n=self.nfft, axis=1)
            srr, syy, syr = np.abs(spec[0]) ** 2, np.abs(spec[1]) ** 2, spec[1] * np.conj(spec[0])
        freq = np.fft.rfftfreq(self.nfft, 1.0 / self.sample_rate_hz)
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where(srr > 0, syr / srr, np.nan)
            coh = np.where((srr > 0) & (syy > 0), np.abs(syr) ** 2 / (srr * syy), 0.0)
        return freq, h, coh, srr


def transfer_estimate(r, y, sample_rate_hz: float, nfft: int = 4096):
    """One-shot :class:`CrossSpectrum`: ``(frequency_hz, H, coherence, reference_power)``."""
    cs = CrossSpectrum(nfft, sample_rate_hz)
    cs.update(r, y)
    return cs.result()


@dataclass(frozen=True)
class Peak:
    """An extremum of a magnitude curve.

    Attributes
    ----------
    frequency_hz : float
        Location (Hz), refined between samples by a parabola in ``(log f, dB)``.
    magnitude_db : float
        Value at the refined location (dB).
    at_edge : bool
        True if the extremum is the first or last point of the sweep (not refined: the
        true extremum may lie outside the measured range).
    """

    frequency_hz: float
    magnitude_db: float
    at_edge: bool


@dataclass(frozen=True)
class HarmonicResponse:
    """Magnitude and phase over a sweep (sorted by frequency).

    Attributes
    ----------
    frequency_hz, magnitude_db, phase_deg : ndarray
        The curve (Hz, dB, degrees; the phase is unwrapped along the sweep).
    peak : Peak
        The resonance peak (largest magnitude).
    dip : Peak or None
        The deepest point above the peak's frequency (the antiresonance a shaper
        creates, Fig. 12), None if the peak is the last point.
    source : str
        Where the points came from (``"sines"`` or ``"trajectory"``).
    """

    frequency_hz: np.ndarray
    magnitude_db: np.ndarray
    phase_deg: np.ndarray
    peak: Peak
    dip: Peak | None
    source: str

    def to_dict(self) -> dict:
        """JSON-ready dict (lists and nested dicts)."""
        return {
            "source": self.source,
            "frequency_hz": self.frequency_hz.tolist(),
            "magnitude_db": self.magnitude_db.tolist(),
            "phase_deg": self.phase_deg.tolist(),
            "peak": vars(self.peak).copy(),
            "dip": None if self.dip is None else vars(self.dip).copy(),
        }


def resonance_peak(frequency_hz, magnitude_db, *, minimum: bool = False) -> Peak:
    """The largest (or smallest) point of a magnitude curve, refined by a parabola.

    Parameters
    ----------
    frequency_hz : array_like, shape (N,)
        Strictly increasing, > 0 (Hz).
    magnitude_db : array_like, shape (N,)
        Magnitude (dB).
    minimum : bool
        Find the minimum instead.

    Returns
    -------
    Peak
        For an interior extremum the vertex of the parabola through it and its two
        neighbours in ``(log f, dB)``; at an edge the edge point itself.

    Raises
    ------
    ModelError
        For fewer than one point, mismatched lengths, non-finite values, or frequencies
        that are not strictly increasing and positive.
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    m = np.asarray(magnitude_db, dtype=np.float64)
    if f.ndim != 1 or f.shape != m.shape or f.shape[0] < 1:
        raise ModelError(f"magnitude_db: shape {m.shape} must equal frequency_hz's shape {f.shape} (1-D, >= 1 point)")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(m))):
        raise ModelError("frequency_hz, magnitude_db: must be finite")
    if not (f[0] > 0 and np.all(np.diff(f) > 0)):
        raise ModelError(f"frequency_hz: must be > 0 and strictly increasing, got {f[:5].tolist()}...")
    sign = -1.0 if minimum else 1.0
    return _refine(f, m, int(np.argmax(sign * m)), sign)


def _refine(f: np.ndarray, m: np.ndarray, i: int, sign: float) -> Peak:
    """Parabolic vertex in ``(log f, dB)`` through point ``i`` and its neighbours."""
    if i == 0 or i == f.shape[0] - 1:
        return Peak(float(f[i]), float(m[i]), True)
    x = np.log(f[i - 1 : i + 2])
    a, b, c = np.polyfit(x - x[1], m[i - 1 : i + 2], 2)
    if a * sign >= 0:  # degenerate (flat) parabola: keep the sample
        return Peak(float(f[i]), float(m[i]), False)
    dx = float(np.clip(-b / (2 * a), x[0] - x[1], x[2] - x[1]))
    return Peak(float(math.exp(x[1] + dx)), float(a * dx * dx + b * dx + c), False)


def harmonic_response(frequency_hz, gain, source: str = "sines") -> HarmonicResponse:
    """Magnitude/phase curve of complex gains over a sweep, with its resonance peak.

    Parameters
    ----------
    frequency_hz : array_like, shape (N,)
        Frequencies (Hz, > 0, any order; repeated frequencies are averaged).
    gain : array_like of complex, shape (N,)
        Output/reference ratio at each frequency.
    source : str
        Recorded in the result.

    Returns
    -------
    HarmonicResponse

    Raises
    ------
    ModelError
        For mismatched lengths, no points, or a zero/non-finite gain.
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    g = np.asarray(gain, dtype=np.complex128)
    if f.ndim != 1 or f.shape != g.shape or f.shape[0] < 1:
        raise ModelError(f"gain: shape {g.shape} must equal frequency_hz's shape {f.shape} (1-D, >= 1 point)")
    if not (np.all(np.isfinite(g)) and np.all(np.abs(g) > 0)):
        raise ModelError("gain: must be finite and non-zero at every frequency")
    if not np.all(f > 0):
        raise ModelError(f"frequency_hz: must be > 0, got {f.min()}")
    uf, inverse = np.unique(f, return_inverse=True)
    gm = np.zeros(uf.shape[0], dtype=np.complex128)
    np.add.at(gm, inverse, g)
    gm /= np.bincount(inverse)
    mag = 20.0 * np.log10(np.abs(gm))
    phase = np.degrees(np.unwrap(np.angle(gm)))
    peak = resonance_peak(uf, mag)
    above = np.flatnonzero(uf > peak.frequency_hz)
    dip = None
    if above.shape[0] >= 1:
        dip = _refine(uf, mag, int(above[np.argmin(mag[above])]), -1.0)
    return HarmonicResponse(uf, mag, phase, peak, dip, str(source))
