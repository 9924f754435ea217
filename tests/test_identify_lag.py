"""apps/identify_lag.py: the mode and the lag refitted through the identified hysteresis."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.apps.identify import identify_model, sine_drive, step_drive
from piezo_hil.apps.identify_lag import refit_through_hysteresis, step_through_hysteresis
from piezo_hil.edges.driver import load_driver
from piezo_hil.numerics.dynamics import lagged_step
from piezo_hil.numerics.hysteresis import PIModel

FS = 20_000.0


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


def test_with_a_linear_hysteresis_the_model_is_the_lagged_step():
    pi = PIModel(np.array([0.0]), np.array([0.4]))  # y = 0.4 v
    u = step_drive(10.0, 0.02, FS, pre_s=0.001)
    y = step_through_hysteresis(pi, u, FS, 3092.0, 0.029, 4e-4)
    k0 = int(round(0.001 * FS))
    t = (np.arange(u.size) - k0) / FS
    expect = 4.0 * lagged_step(t, 3092.0, 0.029, 4e-4)
    assert np.max(np.abs(y - expect)) < 2e-3 * 4.0 * 1.6  # the hold: first order against the exact exponential


@pytest.mark.parametrize("tau_s", [2.0e-4, 6.0e-4])  # neither is the shipped truth's 0.395 ms
def test_the_refit_finds_the_truths_lag_where_the_linear_fit_overestimates_it(tau_s):
    options = {"amplifier": {"time_constant_s": tau_s}}
    u_sine = sine_drive(40.0, 1.0, 2.0, FS)
    u_step = step_drive(40.0, 0.12, FS, pre_s=0.005)
    k0 = int(round(0.005 * FS))
    y_sine, y_step = measure(u_sine, options, 3), measure(u_step, options, 4)
    model = identify_model(u_sine, y_sine, np.arange(u_step.size - k0) / FS, y_step[k0:])
    assert model.amplifier_lag_s > 1.15 * tau_s  # the convex virgin curve taken for lag
    fit = refit_through_hysteresis(model.pi, u_step, y_step, FS, model.dynamics.omega_n, model.dynamics.zeta,
                                   model.amplifier_lag_s)
    assert fit.lag_s == pytest.approx(tau_s, rel=0.03), fit
    assert fit.omega_n_rad_s == pytest.approx(3092.0, rel=0.005) and fit.zeta == pytest.approx(0.029, rel=0.03)
    assert fit.residual_rms_um < 0.02


def test_the_model_with_the_refitted_lag_keeps_the_linear_fit_in_its_provenance():
    from piezo_hil.apps.identify_lag import with_refitted_lag

    u_sine, u_step = sine_drive(40.0, 1.0, 2.0, FS), step_drive(40.0, 0.12, FS, pre_s=0.005)
    y_sine, y_step = measure(u_sine, {}, 5), measure(u_step, {}, 6)
    k0 = int(round(0.005 * FS))
    model = identify_model(u_sine, y_sine, np.arange(u_step.size - k0) / FS, y_step[k0:])
    refit = with_refitted_lag(model, u_step, y_step, FS)
    assert refit.amplifier_lag_s == pytest.approx(3.954801e-4, rel=0.03)  # the shipped truth's lag
    assert refit.provenance["step"]["amplifier_lag_s"] == model.amplifier_lag_s
    assert refit.provenance["lag_refit"]["amplifier_lag_s"] == refit.amplifier_lag_s
    assert refit.pi is model.pi and refit.dynamics.omega_n == refit.provenance["lag_refit"]["omega_n_rad_s"]
