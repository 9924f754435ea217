"""Tests of :mod:`piezo_hil.numerics.creep_identify` on truths it was not fitted to.

The reference creep curve is the closed form of the elements' response to a held step,
``f (1 - exp(-t / tau))`` (the discrete law's ``f (1 - (1 - r)^k)`` with ``r = 1 - exp(-dt / tau)``
is exactly that at the samples), written here independently of the module.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep_identify import creep_grid, identify_creep

FS = 2000.0  # the law is slow: 2 kHz keeps the tests fast; the noise per bin scales accordingly


def creep_curve(t, fractions, taus):
    return sum(f * (1.0 - np.exp(-np.asarray(t) / tau)) for f, tau in zip(fractions, taus))


def record(fractions, taus, hold_s=20.0, step_um=15.0, noise_um=0.005, q_um=0.01, start_um=0.0, seed=5, fs=FS):
    """A step hold through the laser sensor: noise, then 10 nm quantisation."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(hold_s * fs)) / fs
    y = start_um + step_um * (1.0 + creep_curve(t, fractions, taus)) + rng.normal(0.0, noise_um, t.size)
    return t, (np.round(y / q_um) * q_um if q_um else y)


def max_curve_error_percent(fit, fractions, taus, step_um=15.0, settle_s=0.1, horizon_s=60.0):
    """Largest error of the predicted creep against the truth over [settle, horizon], % of the step."""
    tt = np.linspace(settle_s, horizon_s, 2000)
    e = fit.step_um * creep_curve(tt, fit.fractions, fit.time_constants_s) - step_um * creep_curve(tt, fractions, taus)
    return 100.0 * float(np.max(np.abs(e - e[0]))) / abs(step_um)


def test_the_grid_does_not_contain_the_simulated_truth():
    grid = creep_grid(0.1, 20.0)
    for tau in (1.0, 20.0):  # drivers/_cantilever_params.py CreepParams, configs/sim_cantilever.toml
        assert np.min(np.abs(np.log(grid / tau))) > math.log(1.08), (tau, grid)  # 0.854 and 21.9 s: 15 % and 9 % off
    assert grid[0] >= 0.05 and grid[-1] <= 2.5 * 20.0
    assert np.allclose(grid[1:] / grid[:-1], 1.5)


@pytest.mark.parametrize("fractions, taus, bound", [
    ((0.001, 0.001), (1.0, 20.0), 0.03),                    # the shipped truth
    ((0.01, 0.01), (1.0, 20.0), 0.1),                       # 10x the creep
    ((0.02, 0.005, 0.01), (0.4, 6.0, 45.0), 0.1),           # other time constants, one beyond the hold
    ((0.04,), (0.2,), 0.1),                                 # one fast element
    ((0.01, 0.01, 0.01, 0.01), (0.3, 2.0, 10.0, 40.0), 0.2),  # four elements (a log-like creep)
])
def test_predicts_the_60_s_creep_of_truths_off_its_grid(fractions, taus, bound):
    t, y = record(fractions, taus)
    fit = identify_creep(t, y, settle_s=0.1, horizon_s=60.0)
    err = max_curve_error_percent(fit, fractions, taus)
    assert err < bound, (err, fit)
    true_drift = 100.0 * float(creep_curve(60.0, fractions, taus) - creep_curve(0.1, fractions, taus))
    assert abs(fit.drift_percent - true_drift) < max(3.0 * fit.drift_std_percent, 0.02), (fit.drift_percent, true_drift)
    assert fit.static_um == pytest.approx(15.0, abs=0.01 + 0.05 * 15.0 * sum(fractions))
    assert 0.004 < fit.noise_um < 0.008  # 5 nm noise and 10 nm quantisation
    assert 1 <= len(fit.fractions) <= 8 and all(f > 0 for f in fit.fractions)
    assert all(g in fit.grid_s for g in fit.time_constants_s) or len(fit.fractions) == 8


def test_the_model_is_a_creep_model_whose_discrete_law_matches_the_fit():
    from piezo_hil.numerics.creep import CreepModel, creep_run

    t, y = record((0.01, 0.01), (1.0, 20.0), hold_s=10.0)
    fit = identify_creep(t, y, settle_s=0.1, horizon_s=30.0)
    model = fit.model
    assert isinstance(model, CreepModel)
    assert model.fractions == fit.fractions and model.time_constants_s == fit.time_constants_s
    s = np.full(2000, fit.step_um)
    p = creep_run(s, 1.0 / FS, model)
    np.testing.assert_allclose(p, fit.step_um * (1.0 + creep_curve(np.arange(2000) / FS, fit.fractions,
                                                                   fit.time_constants_s)), rtol=0, atol=1e-12)


def test_a_negative_step_from_an_offset_gives_the_same_fractions():
    up = identify_creep(*record((0.01, 0.01), (1.0, 20.0), seed=3), settle_s=0.1)
    t, y = record((0.01, 0.01), (1.0, 20.0), step_um=-15.0, start_um=2.0, seed=3)
    down = identify_creep(t, y, settle_s=0.1, start_um=2.0)
    assert down.step_um == pytest.approx(-15.0 * (1 + 0.0), abs=0.05)
    assert down.drift_um < 0 < up.drift_um
    assert down.drift_percent == pytest.approx(up.drift_percent, abs=0.05)


def test_no_creep_gives_no_model_or_a_negligible_one():
    t, y = record((), ())
    fit = identify_creep(t, y, settle_s=0.1)
    assert abs(fit.drift_percent) < 0.01 and sum(fit.fractions) < 2e-4
    assert (fit.model is None) == (fit.fractions == ())


def test_refuses_a_hold_too_short_for_the_horizon():
    t, y = record((0.01, 0.01), (1.0, 20.0), hold_s=5.0)
    with pytest.raises(ModelError, match=r"cannot predict creep over horizon_s = 60 s.*at least 10 s"):
        identify_creep(t, y, settle_s=0.1, horizon_s=60.0)
    t, y = record((0.01,), (1.0,), hold_s=0.5)
    with pytest.raises(ModelError, match="must extend at least 1 s"):
        identify_creep(t, y, settle_s=0.1, horizon_s=1.0)


def test_refuses_negative_creep():
    t, y = record((0.01, 0.01), (1.0, 20.0))
    y = y - 15.0 * 0.02 * (1.0 - np.exp(-t / 5.0)) * 2.0  # the deflection sinks during the hold
    with pytest.raises(ModelError, match="negative creep"):
        identify_creep(t, y, settle_s=0.1)


def test_refuses_a_noisy_record():
    t, y = record((0.001, 0.001), (1.0, 20.0), noise_um=0.5, hold_s=12.0)
    with pytest.raises(ModelError, match=r"uncertain by .*too noisy or too short"):
        identify_creep(t, y, settle_s=0.1, horizon_s=60.0)


def test_refuses_a_record_whose_dynamics_have_not_settled():
    t, y = record((0.01, 0.01), (1.0, 20.0))
    y = y + 0.5 * np.exp(-t / 0.3) * np.cos(2 * np.pi * 49.0 * t)  # a slow ringing left in the record
    with pytest.raises(ModelError, match="not a creep curve"):
        identify_creep(t, y, settle_s=0.1)


def test_refuses_bad_records():
    t, y = record((0.01,), (1.0,))
    y[::5] = np.nan
    with pytest.raises(ModelError, match="not finite"):
        identify_creep(t, y, settle_s=0.1)
    with pytest.raises(ModelError, match="no step"):
        identify_creep(t, np.random.default_rng(0).normal(0, 0.005, t.size), settle_s=0.1)
    with pytest.raises(ModelError, match="strictly increasing"):
        identify_creep(t[::-1], y, settle_s=0.1)
    with pytest.raises(ModelError, match="settle_s = -1"):
        identify_creep(t, y, settle_s=-1)


def test_on_the_simulator_with_creep_it_has_not_seen():
    """A fresh simulated cantilever (sensor and dynamics included), 40 V step held 20 s."""
    fs = 20_000.0
    truth = {"fractions": [0.02, 0.005, 0.01], "time_constants_s": [0.4, 6.0, 45.0]}
    drv = load_driver("sim", {"seed": 3, "creep": truth, "dynamics": {"omega_n_rad_s": 8000.0, "zeta": 0.05}})
    n = int(21 * fs)
    u = np.full(n, 40.0)
    u[: int(fs)] = 0.0
    y = np.empty(n)
    drv.open(fs, 20_000)
    try:
        for k in range(0, n, 20_000):
            drv.write_block(k, u[k:k + 20_000])
            drv.read_block(k, y[k:k + 20_000])
    finally:
        drv.close()
    k0 = int(fs)
    t = np.arange(n - k0) / fs
    fit = identify_creep(t, y[k0:], settle_s=0.05, horizon_s=60.0)
    err = max_curve_error_percent(fit, truth["fractions"], truth["time_constants_s"], step_um=fit.step_um,
                                  settle_s=0.05)
    assert err < 0.1, (err, fit)
