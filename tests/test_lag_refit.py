"""numerics/lag_refit.py: the mode and the lag fitted through the identified hysteresis, on truths
the model was not fitted to (the sim driver's amplifier lag and dynamics changed)."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.apps.identify import identify_model, sine_drive, step_drive
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import lagged_step
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.numerics.lag_refit import refit_through_hysteresis, step_through_hysteresis

FS = 20_000.0
PRE_S = 0.005


def measure(u: np.ndarray, options: dict, seed: int) -> np.ndarray:
    drv = load_driver("sim", {"seed": seed, **options})
    drv.open(FS, 2000)
    y = np.empty_like(u)
    try:
        for k in range(0, len(u), 2000):
            drv.write_block(k, np.ascontiguousarray(u[k:k + 2000]))
            drv.read_block(k, y[k:k + 2000])
    finally:
        drv.close()
    return y


def identify_on(options: dict, seed: int):
    """The classical identification on the sim with ``options`` (sine, then a 40 V step from rest)."""
    u_sine = sine_drive(40.0, 1.0, 2.0, FS)
    u_step = step_drive(40.0, PRE_S + 0.115, FS, pre_s=PRE_S)
    k0 = int(round(PRE_S * FS))
    y_sine, y_step = measure(u_sine, options, seed), measure(u_step, options, seed + 1)
    model = identify_model(u_sine, y_sine, np.arange(u_step.size - k0) / FS, y_step[k0:], u_step=u_step[k0:])
    return model, u_step[k0:], y_step[k0:]


def test_with_a_linear_hysteresis_the_model_is_the_lagged_step():
    pi = PIModel(np.array([0.0]), np.array([0.4]))  # y = 0.4 v
    u = step_drive(10.0, 0.02, FS, pre_s=0.001)
    y = step_through_hysteresis(pi, u, FS, 3092.0, 0.029, 4e-4)
    k0 = int(round(0.001 * FS))
    t = (np.arange(u.size) - k0) / FS
    expect = 4.0 * lagged_step(t, 3092.0, 0.029, 4e-4)
    assert np.max(np.abs(y - expect)) < 2e-3 * 4.0 * 1.6  # the hold: first order against the exact exponential


#: (lag s, omega_n rad/s, zeta): none of them the shipped truth (0.3955 ms, 3092 rad/s, 0.029)
TRUTHS = [(2.0e-4, 5000.0, 0.06), (4.0e-4, 2000.0, 0.1), (6.0e-4, 8000.0, 0.02)]


@pytest.mark.parametrize("tau_s, omega_n, zeta", TRUTHS)
def test_the_identified_lag_is_the_truths_where_the_linear_fit_overestimates_it(tau_s, omega_n, zeta):
    options = {"amplifier": {"time_constant_s": tau_s}, "dynamics": {"omega_n_rad_s": omega_n, "zeta": zeta}}
    model, _, _ = identify_on(options, 3)
    linear = model.provenance["step"]
    assert linear["amplifier_lag_s"] > 1.15 * tau_s  # the convex virgin curve taken for lag
    assert model.amplifier_lag_s == pytest.approx(tau_s, rel=0.05), model.provenance["lag_refit"]
    assert model.dynamics.omega_n == pytest.approx(omega_n, rel=0.01)
    assert model.dynamics.zeta == pytest.approx(zeta, rel=0.05)
    refit = model.provenance["lag_refit"]
    assert refit["amplifier_lag_s"] == model.amplifier_lag_s and refit["std"]["amplifier_lag_s"] < 0.01 * tau_s
    assert refit["residual_rms_um"] < 0.5 * linear["residual_rms_um"]  # the physics' order fits the step better


def test_a_rig_without_a_lag_is_identified_with_none():
    truth = PIModel(np.arange(15) * 40.0 / 15, np.r_[0.2, np.full(14, 0.02)])
    u = np.full(2400, 40.0)
    y = 0.01 + step_through_hysteresis(truth, u, FS, 3092.0, 0.029, 0.0)
    fit = refit_through_hysteresis(truth, u, y, FS, 3000.0, 0.03, 5e-5)
    # below a tenth of a sample a sampled lag is no lag: exp(-1 / (fs tau)) < 5e-5
    assert fit.lag_s < 0.1 / FS and fit.omega_n_rad_s == pytest.approx(3092.0, rel=1e-6)
    assert fit.gain == pytest.approx(1.0, rel=1e-6) and fit.residual_rms_um < 1e-5  # of a 13 um step


def test_a_hysteresis_model_that_does_not_describe_the_step_is_refused():
    model, u_step, y_step = identify_on({}, 7)
    linear = model.provenance["step"]
    wrong = PIModel(np.array([0.0, 30.0]), np.array([0.01, 2.0]))  # flat, then a knee at 30 V: not this rig
    with pytest.raises(ModelError, match="the hysteresis model does not describe the step"):
        refit_through_hysteresis(wrong, u_step, y_step, FS, linear["omega_n_rad_s"], linear["zeta"],
                                 linear["amplifier_lag_s"], linear_rms_um=linear["residual_rms_um"])


def test_a_step_too_small_for_the_noise_leaves_the_lag_uncertain_and_is_refused():
    pi = PIModel(np.array([0.0]), np.array([0.4]))
    u = np.full(2400, 0.05)  # 20 nm of step in 5 nm of noise
    y = step_through_hysteresis(pi, u, FS, 3092.0, 0.029, 4e-4) + np.random.default_rng(1).normal(0.0, 0.005, u.size)
    with pytest.raises(ModelError, match=r"leaves the amplifier lag uncertain: .* ms \+- .* ms \(bound: .*, 5 %\)"):
        refit_through_hysteresis(pi, u, y, FS, 3092.0, 0.029, 4e-4)


@pytest.mark.parametrize("u, y, match", [
    (np.full(300, 40.0), np.zeros(200), "need equal 1-D records"),
    (np.full(300, 40.0), np.r_[np.zeros(100), np.full(200, np.nan)], "y_step: 200 of 300 samples are not finite"),
    (np.zeros(300), np.zeros(300), "u_step: the voltage must be finite and leave the rest"),
])
def test_unusable_records_are_refused(u, y, match):
    pi = PIModel(np.array([0.0]), np.array([0.4]))
    with pytest.raises(ModelError, match=match):
        refit_through_hysteresis(pi, u, y, FS, 3092.0, 0.029, 4e-4)
