"""Identify a :class:`~piezo_hil.numerics.creep.CreepModel` from a step hold (numpy/scipy only).

After a step of the static output from rest (``s = 0``, creep settled) to ``s``, held, the
creeping deflection is, once the dynamics have settled,

    y(t) = y_0 + sum_j f_j (y_s - y_0) (1 - exp(-t / tau_j)),

with ``t`` the time since the step, ``y_0`` the deflection at rest before it and ``y_s`` the
static deflection (``y`` at ``t = 0+`` without dynamics). The law is linear in ``y_s`` and in
the products ``b_j = f_j (y_s - y_0)``, so on a *fixed* grid of time constants the fit is a
non-negative least-squares problem (creep moves in the direction of the step):

- the grid is ``tau_k = 0.05 s * 1.5^k`` (a 1.5 ratio: 2.3 steps per octave of time), kept
  between half the settling time (faster elements have finished before the record starts) and
  ``tau_max_factor`` times the hold (slower ones are indistinguishable from a ramp). A truth
  is generally not on the grid (the simulated one's 1 s and 20 s are not): the fit represents
  it by neighbouring elements, which a dense grid does well over the hold and a little beyond;
- the record is averaged into log-spaced bins (dense where the fast elements act) and weighted
  by the bin counts over the sensor noise, which is estimated from the record itself (the
  spread of successive differences);
- the uncertainty of the predicted drift from the settling time to ``horizon_s`` combines the
  noise (a parametric bootstrap: the fit repeated on the fitted curve plus fresh noise of the
  estimated level, a fixed seed) and the grid (the spread of the same prediction from grids
  shifted by a third and two thirds of a step: the extrapolation beyond the hold is what a
  grid choice changes).

The record is refused (:class:`~piezo_hil.errors.ModelError`, saying why and what to change)
when it cannot support a model: too short for the horizon, too few finite samples, no step,
creep against the step (negative creep), a residual far above the noise (not a creep curve:
the dynamics not settled, a disturbance), or a predicted drift whose uncertainty exceeds
``max_drift_std_percent`` of the step (too noisy or too short).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from piezo_hil.errors import ModelError

__all__ = ["CreepFit", "identify_creep", "creep_grid", "creep_step_response", "TAU_GRID_BASE_S", "TAU_GRID_RATIO"]

TAU_GRID_BASE_S = 0.05
"""Anchor of the time-constant grid (s): ``tau_k = TAU_GRID_BASE_S * TAU_GRID_RATIO ** k``."""
TAU_GRID_RATIO = 1.5
"""Ratio between neighbouring grid time constants."""
_MAX_ELEMENTS = 8  # CreepModel's bound (piezo_hil.numerics.creep.MAX_ELEMENTS)
_TAU_MIN_S = 1e-3
_BOOTSTRAP = 12


@dataclass(frozen=True)
class CreepFit:
    """A creep model identified from a step hold, with what supports it.

    Attributes
    ----------
    fractions, time_constants_s : tuple of float
        The elements (``f_j >= 0``, ``tau_j`` in s); empty when the record shows no creep.
    static_um : float
        ``y_s``: the static deflection the step would have without creep (um).
    step_um : float
        ``y_s - y_0``: the static step (um), signed.
    drift_um, drift_std_um : float
        Predicted creep between ``settle_s`` and ``horizon_s`` after the step (um, signed like the
        step), and its standard uncertainty (noise and grid).
    drift_percent, drift_std_percent : float
        The same, in % of ``|step_um|``.
    residual_rms_um : float
        Rms residual of the binned record against the fit (um).
    noise_um : float
        Sensor noise estimated from the record (um per sample).
    settle_s, hold_s, horizon_s : float
        Where the fit starts, where the record ends, the prediction's end (s after the step).
    grid_s : tuple of float
        The grid of time constants fitted over (s).
    """

    fractions: tuple
    time_constants_s: tuple
    static_um: float
    step_um: float
    drift_um: float
    drift_std_um: float
    drift_percent: float
    drift_std_percent: float
    residual_rms_um: float
    noise_um: float
    settle_s: float
    hold_s: float
    horizon_s: float
    grid_s: tuple

    @property
    def model(self):
        """The :class:`~piezo_hil.numerics.creep.CreepModel`, or None when no creep was found."""
        if not self.fractions:
            return None
        from piezo_hil.numerics.creep import CreepModel

        return CreepModel(fractions=self.fractions, time_constants_s=self.time_constants_s)

    def record(self) -> dict:
        """JSON-ready summary (for a model file's provenance or a report)."""
        return {"fractions": list(self.fractions), "time_constants_s": list(self.time_constants_s),
                "static_um": self.static_um, "step_um": self.step_um, "drift_um": self.drift_um,
                "drift_std_um": self.drift_std_um, "drift_percent": self.drift_percent,
                "drift_std_percent": self.drift_std_percent, "residual_rms_um": self.residual_rms_um,
                "noise_um": self.noise_um, "settle_s": self.settle_s, "hold_s": self.hold_s,
                "horizon_s": self.horizon_s, "grid_s": list(self.grid_s)}


def creep_grid(settle_s: float, hold_s: float, tau_max_factor: float = 2.5, offset: float = 0.0) -> np.ndarray:
    """The grid ``TAU_GRID_BASE_S * TAU_GRID_RATIO ** (k + offset)`` within ``[settle_s / 2, tau_max_factor hold_s]``."""
    lo, hi = max(settle_s / 2.0, _TAU_MIN_S), tau_max_factor * hold_s
    k_lo = math.ceil(math.log(lo / TAU_GRID_BASE_S, TAU_GRID_RATIO) - offset - 1e-9)
    k_hi = math.floor(math.log(hi / TAU_GRID_BASE_S, TAU_GRID_RATIO) - offset + 1e-9)
    return TAU_GRID_BASE_S * TAU_GRID_RATIO ** (np.arange(k_lo, k_hi + 1) + offset)


def creep_step_response(t, fractions, time_constants_s) -> np.ndarray:
    """``sum_j f_j (1 - exp(-t / tau_j))``: the creep after a unit static step, continuous time."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros_like(t)
    for f, tau in zip(fractions, time_constants_s):
        out += f * -np.expm1(-t / tau)
    return out


def _noise(y: np.ndarray) -> float:
    """Per-sample white-noise sigma from successive differences (the creep's own slope is negligible)."""
    d = np.diff(y)
    if d.size < 10:
        return 0.0
    return float(np.std(d) / math.sqrt(2.0))


def _bins(t: np.ndarray, y: np.ndarray, t0: float, t1: float, n_bins: int):
    """Means of ``t`` and ``y`` over log-spaced bins between ``t0`` and ``t1``, with their counts."""
    edges = np.geomspace(t0, t1 * (1 + 1e-12), n_bins + 1)
    idx = np.searchsorted(edges, t, side="right") - 1
    ok = (idx >= 0) & (idx < n_bins)
    cnt = np.bincount(idx[ok], minlength=n_bins).astype(float)
    ts = np.bincount(idx[ok], t[ok], minlength=n_bins)
    ys = np.bincount(idx[ok], y[ok], minlength=n_bins)
    keep = cnt > 0
    return ts[keep] / cnt[keep], ys[keep] / cnt[keep], cnt[keep]


def _fit(tb, yb, w, grid):
    """Weighted NNLS of ``y = a + sum_k b_k (1 - exp(-t / tau_k))``, ``b >= 0``: (a, b, design)."""
    x = np.column_stack([np.ones_like(tb)] + [-np.expm1(-tb / g) for g in grid])
    lb = np.r_[-np.inf, np.zeros(len(grid))]
    sol = lsq_linear(x * w[:, None], yb * w, bounds=(lb, np.inf), method="bvls", lsmr_tol="auto")
    return float(sol.x[0]), np.maximum(sol.x[1:], 0.0), x


def _drift(b, grid, t0: float, t1: float) -> float:
    """Creep between ``t0`` and ``t1`` of the elements ``b`` (same unit as ``b``)."""
    b = np.asarray(b)
    g = np.asarray(grid)
    return float(np.sum(b * (np.exp(-t0 / g) - np.exp(-t1 / g))))


def _net_change(z: np.ndarray, cnt: np.ndarray, sigma: float) -> tuple[float, float]:
    """Mean of the last tenth of the bins minus the first tenth's, and its noise std."""
    k = max(1, len(z) // 10)
    first, last = slice(None, k), slice(-k, None)
    diff = float(np.average(z[last], weights=cnt[last]) - np.average(z[first], weights=cnt[first]))
    return diff, sigma * math.sqrt(1.0 / np.sum(cnt[last]) + 1.0 / np.sum(cnt[first]))


def _merge(b: np.ndarray, grid: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``limit`` elements: merge the adjacent pair of smallest total weight (log-mean tau)."""
    nz = b > 0
    b, g = list(b[nz]), list(grid[nz])
    while len(b) > limit:
        i = min(range(len(b) - 1), key=lambda k: b[k] + b[k + 1])
        w = b[i] + b[i + 1]
        g[i] = math.exp((b[i] * math.log(g[i]) + b[i + 1] * math.log(g[i + 1])) / w)
        b[i] = w
        del b[i + 1], g[i + 1]
    return np.array(b), np.array(g)


def identify_creep(t, y, *, settle_s: float, start_um: float = 0.0, horizon_s: float = 60.0,
                   tau_max_factor: float = 2.5, n_bins: int = 300, max_drift_std_percent: float = 0.1,
                   max_residual_ratio: float = 6.0, max_extrapolation: float = 6.0) -> CreepFit:
    """Identify creep elements from the deflection held after a step.

    Parameters
    ----------
    t : array_like, shape (N,)
        Time since the step (s), increasing.
    y : array_like, shape (N,)
        Deflection (um); non-finite samples (sensor dropouts) are ignored, up to 10 %.
    settle_s : float
        Where the fit starts (s after the step): once the dynamics' oscillation has decayed
        below the sensor noise (e.g. ``8 / (zeta omega_n)``).
    start_um : float
        Deflection at rest before the step (um), with its creep settled (after a
        demagnetisation: about 0).
    horizon_s : float
        The hold the model must predict (s); at most ``max_extrapolation`` times the record.
    tau_max_factor : float
        Slowest grid element, in units of the record's length.
    n_bins : int
        Log-spaced bins the record is averaged into (>= 20).
    max_drift_std_percent : float
        Refuse when the predicted drift to ``horizon_s`` is uncertain by more than this (% of
        the step).
    max_residual_ratio : float
        Refuse when the binned residual's rms exceeds this many times what the noise explains.
    max_extrapolation : float
        Refuse when ``horizon_s`` is more than this many times the record's length.

    Returns
    -------
    CreepFit
        ``fractions`` relative to the static step; ``model`` builds the CreepModel.

    Raises
    ------
    ModelError
        The record cannot support a model (see the module notes); the message says why.

    Examples
    --------
    >>> t = np.arange(0, 20.0, 1e-3)
    >>> y = 10.0 * (1 + 0.02 * -np.expm1(-t / 3.0))
    >>> fit = identify_creep(t, y + np.random.default_rng(0).normal(0, 1e-3, t.size), settle_s=0.1)
    >>> round(sum(fit.fractions), 3), round(fit.static_um, 2)
    (0.02, 10.0)
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if t.ndim != 1 or y.shape != t.shape:
        raise ModelError(f"identify_creep: t and y must be 1-D of equal length, got shapes {t.shape} and {y.shape}")
    for name, v in (("settle_s", settle_s), ("horizon_s", horizon_s), ("tau_max_factor", tau_max_factor),
                    ("max_drift_std_percent", max_drift_std_percent), ("max_residual_ratio", max_residual_ratio),
                    ("max_extrapolation", max_extrapolation)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
            raise ModelError(f"identify_creep: {name} = {v!r} must be finite and > 0")
    if not (isinstance(n_bins, (int, np.integer)) and n_bins >= 20):
        raise ModelError(f"identify_creep: n_bins = {n_bins!r} must be an integer >= 20")
    if not math.isfinite(start_um):
        raise ModelError(f"identify_creep: start_um = {start_um!r} must be finite")
    if t.size < 2 or not np.all(np.diff(t) > 0):
        raise ModelError("identify_creep: t must be strictly increasing, with at least 2 samples")
    hold = float(t[-1])
    if not hold > 2.0 * settle_s or hold - settle_s < 1.0:
        raise ModelError(f"identify_creep: the record ends {hold:.3g} s after the step; it must extend at least "
                         f"1 s and twice settle_s = {settle_s:g} s beyond the step (hold the step longer)")
    if horizon_s > max_extrapolation * hold:
        raise ModelError(f"identify_creep: a {hold:.3g} s hold cannot predict creep over horizon_s = {horizon_s:g} s "
                         f"(bound: {max_extrapolation:g} x the hold); hold the step at least "
                         f"{horizon_s / max_extrapolation:.3g} s")
    sel = t >= settle_s
    ts, ys = t[sel], y[sel]
    ok = np.isfinite(ys)
    if ok.sum() < 0.9 * ys.size or ok.sum() < 100:
        raise ModelError(f"identify_creep: {np.count_nonzero(~ok)} of {ys.size} samples after settle_s are not "
                         "finite (bound: 10 %, and at least 100 finite samples)")
    ts, ys = ts[ok], ys[ok]
    tb, yb, cnt = _bins(ts, ys, settle_s, hold, int(n_bins))
    sigma = _noise(ys)
    # sign: creep moves in the direction of the step; fit the step as positive
    sign = 1.0 if float(np.mean(yb[: max(1, len(yb) // 10)])) >= start_um else -1.0
    z = sign * (yb - start_um)
    scale = max(float(np.max(np.abs(z))), 1e-12)
    sigma_eff = max(sigma, 1e-7 * scale)
    w = np.sqrt(cnt) / sigma_eff
    grid = creep_grid(settle_s, hold, tau_max_factor)
    if grid.size == 0:
        raise ModelError(f"identify_creep: no grid time constant between {settle_s / 2:g} s and "
                         f"{tau_max_factor * hold:g} s; lower settle_s or hold longer")
    a, b, x = _fit(tb, z, w, grid)
    if not a > 0:
        raise ModelError(f"identify_creep: no step: the static deflection {start_um + sign * a:.4g} um is not away "
                         f"from the rest value start_um = {start_um:.4g} um")
    resid = z - x @ np.r_[a, b]
    ratio = math.sqrt(float(np.mean((resid * w) ** 2)))
    net, net_std = _net_change(z, cnt, sigma_eff)
    if net < -4.0 * net_std - 1e-5 * a and ratio > 2.0:
        raise ModelError(f"identify_creep: the deflection moves against the step over the hold ({sign * net:+.4g} um, "
                         f"{100 * net / a:+.3g} % of the {sign * a:.4g} um step): negative creep, which non-negative "
                         "creep elements cannot represent (a thermal drift or a sensor offset?)")
    if ratio > max_residual_ratio:
        raise ModelError(f"identify_creep: the record is not a creep curve: its binned residual is {ratio:.3g} times "
                         f"what the sensor noise ({sigma:.3g} um per sample) explains (bound {max_residual_ratio:g}); "
                         "the dynamics may not have settled by settle_s, or the hold was disturbed")
    drift = _drift(b, grid, settle_s, horizon_s)
    # noise: the same fit on the fitted curve plus fresh noise of the estimated level (parametric
    # bootstrap, a fixed seed: deterministic); the non-negativity keeps it far below the
    # linearised covariance of the nearly collinear active elements
    fitted = x @ np.r_[a, b]
    rng = np.random.default_rng(0)
    level = sigma_eff * max(1.0, ratio)
    boot = [_drift(_fit(tb, fitted + rng.normal(0.0, level, cnt.size) / np.sqrt(cnt), w, grid)[1], grid,
                   settle_s, horizon_s) for _ in range(_BOOTSTRAP)]
    std_noise = float(np.std(boot))
    # grid: the same prediction from shifted grids
    spread = 0.0
    for off in (1.0 / 3.0, 2.0 / 3.0):
        gs = creep_grid(settle_s, hold, tau_max_factor, off)
        if gs.size:
            _, bs, _ = _fit(tb, z, w, gs)
            spread = max(spread, abs(_drift(bs, gs, settle_s, horizon_s) - drift))
    drift_std = math.sqrt(std_noise ** 2 + spread ** 2)
    if not 100.0 * drift_std / a <= max_drift_std_percent:
        raise ModelError(f"identify_creep: the creep predicted over {horizon_s:g} s, {100 * drift / a:.3g} % of the "
                         f"step, is uncertain by {100 * drift_std / a:.3g} % (noise {100 * std_noise / a:.3g} %, grid "
                         f"{100 * spread / a:.3g} %; bound max_drift_std_percent = {max_drift_std_percent:g} %): "
                         "the record is too noisy or too short; hold the step longer or make it larger")
    b = np.where(b > 1e-9 * a, b, 0.0)  # the solver's round-off zeros
    bm, gm = _merge(b, grid, _MAX_ELEMENTS)
    fractions = bm / a
    if fractions.sum() >= 1.0:
        raise ModelError(f"identify_creep: the creep elements add up to {fractions.sum():.3g} of the static step "
                         "(bound: < 1); this is not creep")
    return CreepFit(
        fractions=tuple(float(v) for v in fractions),
        time_constants_s=tuple(float(v) for v in gm),
        static_um=float(start_um + sign * a),
        step_um=float(sign * a),
        drift_um=float(sign * drift),
        drift_std_um=float(drift_std),
        drift_percent=float(100.0 * drift / a),
        drift_std_percent=float(100.0 * drift_std / a),
        residual_rms_um=float(math.sqrt(np.mean(resid ** 2))),
        noise_um=float(sigma),
        settle_s=float(settle_s),
        hold_s=hold,
        horizon_s=float(horizon_s),
        grid_s=tuple(float(v) for v in grid),
    )
