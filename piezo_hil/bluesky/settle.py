"""When a step has settled, judged from the rig's telemetry with :func:`piezo_hil.analysis.step_metrics`.

A step to ``target_um`` has settled once, for the whole settling window (``window_s``, the
newest continuously measured samples):

- every sample lies inside the band of the target: the last time one was outside (the
  step's settling time, interpolated by ``step_metrics``) lies at least ``window_s`` before
  the newest sample. The band's half-width is the static band plus ``noise_um``, how far
  the sensor's noise scatters single samples;
- and the window's mean lies inside the static band: ``accuracy`` times the target's
  distance from 0 um plus ``min_band_um``, the model's static accuracy (open loop, the rig
  rests only that close to a target: the full chain within about 0.1 % of it, and about
  0.01 um near a reversal of the hysteresis, whatever the target).

So a move completes once the rig rests at the target to the model's accuracy and what is
left of the ringing is within the sensor's noise, not merely inside a 2 % settling band.

Samples without a valid deflection (sensor invalid, NaN) and telemetry blocks lost on the
way restart the judgement after them: a window counts only continuously measured samples.
A sample no longer armed (a disarm, a fault) ends the move at once:
:attr:`SettleWatcher.failure` says why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezo_hil.analysis import StepMetrics, step_metrics
from piezo_hil.errors import ConfigError
from piezo_hil.flags import FLAG_ARMED

__all__ = ["SettleCriterion", "SettleWatcher"]

_FRACTION = 0.02
"""``step_metrics``' band fraction; the watcher's ``initial`` scales it to ``band_um``."""


@dataclass(frozen=True)
class SettleCriterion:
    """What "settled" means for one move.

    Attributes
    ----------
    accuracy : float
        The model's static accuracy as a fraction of ``|target|``, in [0, 1); default 0.1 %,
        what the full chain reaches on the shipped simulated rig.
    min_band_um : float
        The model's static accuracy at 0 um, um, > 0, added to ``accuracy`` times the target
        (0.015 um: the hysteresis model's error near a reversal; a 2 um step after a disarm
        from 10 um rests 0.012 um off on the shipped simulated rig).
    noise_um : float
        How far the sensor's noise scatters single samples around the rest, um, > 0 (30 nm:
        the simulated sensor's 5 nm rms noise, 5 sigma, and half its 10 nm resolution).
    window_s : float
        How long the deflection must stay inside the band, s, > 0.
    timeout_s : float
        How long a move may take to settle before it fails, s, > ``window_s``.
    """

    accuracy: float = 0.001
    min_band_um: float = 0.015
    noise_um: float = 0.03
    window_s: float = 0.01
    timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.accuracy < 1.0:
            raise ConfigError(f"settle accuracy = {self.accuracy!r} is outside [0, 1) (a fraction of the target)")
        for name in ("min_band_um", "noise_um", "window_s", "timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"settle {name} = {value!r} must be finite and > 0")
        if not self.timeout_s > self.window_s:
            raise ConfigError(f"settle timeout_s = {self.timeout_s!r} s must exceed window_s = {self.window_s!r} s")

    def static_um(self, target_um: float) -> float:
        """Half-width (um) of the band the window's mean must lie in: the model's accuracy at ``target_um``."""
        return self.accuracy * abs(target_um) + self.min_band_um

    def band_um(self, target_um: float) -> float:
        """Half-width (um) of the band every sample must lie in: the static band plus the sensor's noise."""
        return self.static_um(target_um) + self.noise_um


class SettleWatcher:
    """Collects the telemetry of one step and says when it has settled.

    Parameters
    ----------
    step_sample : int
        The loop sample at which the step took effect (the daemon's reply ``sample``).
    target_um, initial_um : float
        The step's target and where it started (the reference before it).
    sample_rate_hz : float
        The loop's sample rate.
    criterion : SettleCriterion

    Attributes
    ----------
    band_um : float
        The band's half-width for this step, um (every sample of the window).
    static_um : float
        The static band's half-width, um (the window's mean).
    metrics : StepMetrics or None
        Once settled: ``step_metrics`` of the judged record (its ``settling_time_s`` from the
        first judged sample; the band refers to ``band_um``).
    settled_sample : int or None
        Once settled: the newest sample of the judged record (the move completed there).
    failure : str or None
        Why the move cannot settle (the rig left the armed state).
    """

    def __init__(self, step_sample: int, target_um: float, initial_um: float, sample_rate_hz: float,
                 criterion: SettleCriterion) -> None:
        self.step_sample = int(step_sample)
        self.target_um = float(target_um)
        self.criterion = criterion
        self.band_um = criterion.band_um(self.target_um)
        self.static_um = criterion.static_um(self.target_um)
        # step_metrics' band is a fraction of |final - initial|: an initial that far from the
        # target makes its band exactly band_um, whatever the step's size (also a 0 um step)
        step = self.target_um - float(initial_um)
        self._initial = self.target_um - math.copysign(self.band_um / _FRACTION, step if step else -1.0)
        self._fs = float(sample_rate_hz)
        self._t: list[np.ndarray] = []
        self._y: list[np.ndarray] = []
        self._next = self.step_sample  # first sample not yet taken
        self._unjudged = 0
        self.samples = 0
        self.failure: str | None = None
        self.metrics: StepMetrics | None = None
        self.settled_sample: int | None = None
        self.last_error_um = math.nan
        self.mean_error_um = math.nan

    def add(self, block: dict[str, Any]) -> None:
        """Take the samples of one telemetry block (:func:`~piezo_hil.telemetry.decode_block`) from the step on."""
        first = int(block["first_sample"])
        y = np.asarray(block["deflection_um"], dtype=np.float64)
        flags = np.asarray(block["flags"])
        k = np.arange(first, first + y.size)
        keep = k >= self._next
        if not keep.any():
            return
        k, y, flags = k[keep], y[keep], flags[keep]
        if k[0] > self._next:  # blocks lost on the way (telemetry drops, never delays): a new window
            self._t.clear()
            self._y.clear()
        self._next = int(k[-1]) + 1
        off = np.flatnonzero((flags & FLAG_ARMED) == 0)
        if off.size and self.failure is None:
            self.failure = f"the rig left the armed state at sample {int(k[off[0]])} during the move"
        bad = np.flatnonzero(~np.isfinite(y))
        if bad.size:  # a window counts continuously measured samples only
            self._t.clear()
            self._y.clear()
            k, y = k[bad[-1] + 1:], y[bad[-1] + 1:]
        if y.size:
            self._t.append((k - self.step_sample) / self._fs)
            self._y.append(y)
            self.last_error_um = float(y[-1] - self.target_um)
        self.samples += int(keep.sum())
        self._unjudged += int(keep.sum())

    @property
    def elapsed_s(self) -> float:
        """Time from the step to the newest sample taken, s."""
        return (self._next - self.step_sample) / self._fs

    def settled(self) -> bool:
        """Whether the deflection has stayed in the band for the window (judged at most every window / 4)."""
        if self.metrics is not None:
            return True
        if self._unjudged < max(1, int(self.criterion.window_s * self._fs / 4)) or not self._y:
            return False
        self._unjudged = 0
        t, y = np.concatenate(self._t), np.concatenate(self._y)
        if t.size < 2 or t[-1] - t[0] < self.criterion.window_s:
            return False
        self.mean_error_um = float(np.mean(y[t > t[-1] - self.criterion.window_s]) - self.target_um)
        m = step_metrics(t, y, final=self.target_um, band=_FRACTION, initial=self._initial)
        if not t[-1] - (t[0] + m.settling_time_s) >= self.criterion.window_s:  # inf - never settled: False
            return False
        if abs(self.mean_error_um) > self.static_um:  # in band, but resting off the target
            return False
        self.metrics, self.settled_sample = m, self._next - 1
        return True

    def describe(self) -> str:
        """Where the move stands, for a timeout's message."""
        mean = "" if math.isnan(self.mean_error_um) else f", its window's mean {self.mean_error_um:+.2g} um"
        return (f"{self.elapsed_s * 1e3:.1f} ms after the step to {self.target_um:g} um, the deflection is "
                f"{self.last_error_um:+.4g} um from it{mean} (band +-{self.band_um:.4g} um, the mean's "
                f"+-{self.static_um:.4g} um, window {self.criterion.window_s * 1e3:g} ms)")
