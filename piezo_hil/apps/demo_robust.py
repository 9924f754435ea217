"""The demo's robustness experiments: 15 um steps on simulated cantilevers whose truth differs from the model.

The model is identified once (by :mod:`piezo_hil.apps.demo`) and kept; the simulator's truth is
changed (``omega_n``, ``zeta``, the amplifier's lag), as a rig drifts from its calibration. Each
step runs shaper -> the daemon's compensator (``full``: lag model, PI inverse, lag inverse; or
``paper``) -> its limiter (+-45 V, 20 V per sample) -> the sim driver, and is measured with :func:`piezo_hil.analysis.step_metrics` against its final value
(the mean of the last 20 ms).

:func:`robust_steps` is the demo's ``robust_steps`` (omega_n errors -10, -5, 0, +5, +10 %);
:func:`robustness_table` the whole box of the issue's target (omega_n, zeta and lag together).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

import numpy as np

from piezo_hil.analysis import step_metrics
from piezo_hil.apps.simrun import sim_response
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.formatting import text_table
from piezo_hil.numerics.shaping import SHAPERS, Shaper, shaper
from piezo_hil.loop.models import build_chains
from piezo_hil.stages import LimiterStage, ShaperStage

__all__ = ["ROBUST_SHAPERS", "OMEGA_ERRORS_PERCENT", "TRUTH", "design", "truth_step", "robust_steps",
           "robustness_table", "format_robust"]

ROBUST_SHAPERS = ("zvd", "robust")
"""The shapers of ``robust_steps``: the paper's best and the robust design."""

OMEGA_ERRORS_PERCENT = (-10.0, -5.0, 0.0, 5.0, 10.0)

TRUTH = {"omega_n_rad_s": 3092.0, "zeta": 0.029, "time_constant_s": 3.954801e-4}
"""The shipped simulator truth (configs/sim_cantilever.toml) the variations scale."""

_LIMITS = (-45.0, 45.0, 20.0)  # the daemon's limiter: V, V, V per sample
_PRE_S, _HOLD_S, _TAIL_S = 0.005, 0.12, 0.02


def design(name: str, model: CompensationModel, **options) -> Shaper:
    """The registry shaper ``name`` for ``model``, as the loop designs it (``robust``: with the
    model's identified lag); ``options`` are the shaper command's (``vibration_percent``, ...)."""
    if "lag_s" in SHAPERS[name].options:
        options = {"lag_s": float(model.amplifier_lag_s or 0.0), **options}
    return shaper(name, float(model.dynamics.omega_n), float(model.dynamics.zeta), **options)


def _truth_options(omega_factor: float, zeta_factor: float, lag_factor: float, seed: int) -> dict:
    return {"seed": seed,
            "dynamics": {"omega_n_rad_s": TRUTH["omega_n_rad_s"] * omega_factor,
                         "zeta": TRUTH["zeta"] * zeta_factor},
            "amplifier": {"time_constant_s": TRUTH["time_constant_s"] * lag_factor}}


def truth_step(model: CompensationModel, sh: Shaper, fs: float, *, omega_factor: float = 1.0,
               zeta_factor: float = 1.0, lag_factor: float = 1.0, seed: int = 1, target_um: float = 15.0,
               chain: str = "full") -> dict:
    """One step on a simulated cantilever with the truth scaled by the factors.

    ``chain`` is the daemon's ``compensation.chain``: ``"full"`` (lag model -> PI inverse -> lag
    inverse, the linear part ``robust`` is designed for) or ``"paper"`` (PI inverse only).

    Returns
    -------
    dict
        ``overshoot_percent``, ``settling_time_ms`` (2 %), ``peak_voltage_v`` (largest ``|V|``
        after the limiter), ``limited_samples`` (samples the limiter changed).
    """
    from piezo_hil.edges.driver import load_driver  # the sim driver through the seam

    k0, n = int(round(_PRE_S * fs)), int(round((_PRE_S + _HOLD_S) * fs))
    ref = np.zeros(n)
    ref[k0:] = target_um
    lo, hi = model.output_range_um
    shaped = np.empty(n)
    ShaperStage(sh, fs).process(np.clip(ref, lo, hi), shaped)
    vcmd = np.empty(n)
    build_chains(model, fs).compensators[(chain, True)].process(shaped, vcmd)
    volt, flags = np.empty(n), np.zeros(n, np.uint8)
    LimiterStage(_LIMITS[0], _LIMITS[1], _LIMITS[2] * fs, fs).process(vcmd, volt, flags)
    y = sim_response(volt, fs, _truth_options(omega_factor, zeta_factor, lag_factor, seed))
    t = (np.arange(n - k0)) / fs
    m = step_metrics(t, y[k0:], final=float(np.nanmean(y[-int(_TAIL_S * fs):])))
    return {"overshoot_percent": float(m.overshoot_percent), "settling_time_ms": float(m.settling_time_s * 1e3),
            "peak_voltage_v": float(np.max(np.abs(volt))), "limited_samples": int(np.count_nonzero(volt != vcmd))}


def robust_steps(model: CompensationModel, fs: float, seed: int = 1,
                 shapers: Sequence[str] = ROBUST_SHAPERS, chain: str = "full") -> list[dict]:
    """The demo's ``robust_steps``: each shaper over omega_n errors of the truth -10..+10 %, on the
    daemon's default chain.

    Returns
    -------
    list of dict
        ``{"shaper", "omega_error_percent", "overshoot_percent", "settling_time_ms", "peak_voltage_v"}``.
    """
    rows = []
    for name in shapers:
        sh = design(name, model)
        for err in OMEGA_ERRORS_PERCENT:
            got = truth_step(model, sh, fs, omega_factor=1.0 + err / 100.0, seed=seed, chain=chain)
            rows.append({"shaper": name, "omega_error_percent": err, "overshoot_percent": got["overshoot_percent"],
                         "settling_time_ms": got["settling_time_ms"], "peak_voltage_v": got["peak_voltage_v"]})
    return rows


def robustness_table(model: CompensationModel, fs: float, shapers: Iterable[str | Shaper], seed: int = 1,
                     omega_factors=(0.9, 1.0, 1.1), zeta_factors=(0.5, 1.0, 2.0),
                     lag_factors=(0.9, 1.0, 1.1), chain: str = "full") -> list[dict]:
    """Every shaper (a name, designed by :func:`design`, or a design) on every combination of the
    truth's factors (the issue's target box); ``chain`` as in :func:`truth_step`.

    Returns
    -------
    list of dict
        One per (shaper, omega, zeta, lag factor): the factors and :func:`truth_step`'s figures.
    """
    rows = []
    for item in shapers:
        sh = item if isinstance(item, Shaper) else design(item, model)
        for wf, zf, lf in itertools.product(omega_factors, zeta_factors, lag_factors):
            got = truth_step(model, sh, fs, omega_factor=wf, zeta_factor=zf, lag_factor=lf, seed=seed,
                             chain=chain)
            rows.append({"shaper": sh.name, "omega_factor": wf, "zeta_factor": zf, "lag_factor": lf,
                         "duration_ms": sh.duration * 1e3, **got})
    return rows


def format_robust(rows: list[dict]) -> str:
    """``robust_steps`` as a table: shapers down, omega_n errors across (overshoot % / settling ms)."""
    names = list(dict.fromkeys(r["shaper"] for r in rows))
    errors = list(dict.fromkeys(r["omega_error_percent"] for r in rows))
    cell = {(r["shaper"], r["omega_error_percent"]): r for r in rows}
    head = ("shaper (overshoot % / 2 % settling ms)", *[f"omega {e:+g} %" for e in errors], "peak V")
    body = []
    for name in names:
        got = [cell[(name, e)] for e in errors]
        body.append((name, *[f"{g['overshoot_percent']:.2f} / {g['settling_time_ms']:.2f}" for g in got],
                     f"{max(g['peak_voltage_v'] for g in got):.1f}"))
    return text_table(head, body, right_align=False)
