"""apps/demo_tracking.py: preview tracking on the simulated cantilever, on truths the model was not fitted to."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.apps.demo_tracking import track_sine, tracking_rows
from piezo_hil.edges.modelfile import load_model
from tests.conftest import ROOT

MODEL = load_model(ROOT / "configs" / "model_sim.json")  # identified on the sim: its lag 0.395 ms, the truth's 0.3955
TRUTH_LAG_S = 3.954801e-4
# truths the model was not fitted to: the mode 3 % stiffer, 10 % more damped, the lag 5 % slower; and the opposite
CHANGED = {"dynamics": {"omega_n_rad_s": 3092.0 * 1.03, "zeta": 0.029 * 1.1},
           "amplifier": {"time_constant_s": TRUTH_LAG_S * 1.05}}
CHANGED_DOWN = {"dynamics": {"omega_n_rad_s": 3092.0 * 0.97, "zeta": 0.029 * 0.9},
                "amplifier": {"time_constant_s": TRUTH_LAG_S * 0.95}}


@pytest.mark.parametrize("truth", [CHANGED, CHANGED_DOWN], ids=["stiffer", "softer"])
@pytest.mark.parametrize("f_hz, target", [(50.0, 0.5), (150.0, 1.5)])  # issue 12's targets, % of range
def test_preview_on_the_full_chain_meets_the_targets_on_a_changed_truth(truth, f_hz, target):
    on = track_sine(MODEL, f_hz, sim_options=truth)  # the shipped model, the truth changed
    off = track_sine(MODEL, f_hz, preview=False, chain_name="paper", sim_options=truth)
    assert on["rms_error_percent"] < target < 15.0 < off["rms_error_percent"], (on["rms_error_percent"],
                                                                                  off["rms_error_percent"])
    assert on["preview"]["enabled"] and on["peak_voltage_v"] < 45.0
    t, reference, _ = on["trace"]  # measured against the reference, and that is the sine as asked
    np.testing.assert_allclose(reference, 7.5 * np.sin(2 * np.pi * f_hz * t), rtol=0, atol=1e-9)
    if f_hz == 50.0:
        assert on["preview"]["advance_ms"] == pytest.approx(1.41, abs=0.05)


@pytest.mark.parametrize("f_hz, factor", [(1.0, 1.0), (150.0, 10.0)])
def test_preview_with_the_shipped_model_no_loss_at_1_hz_and_far_less_error_at_150(f_hz, factor):
    on = track_sine(MODEL, f_hz)
    off = track_sine(MODEL, f_hz, preview=False)
    assert on["rms_error_percent"] * factor < off["rms_error_percent"], (on["rms_error_percent"],
                                                                         off["rms_error_percent"])


def test_table_rows_name_both_chains():
    rows = tracking_rows([{"frequency_hz": 50.0, "rms_error_percent": 0.4, "rms_error_percent_without_preview": 15.0,
                           "rms_error_percent_paper_chain": 0.9, "advance_ms": 1.4, "peak_voltage_v": 23.0}])
    assert rows[0][2] == "15.00 -> 0.90 -> 0.40" and "advanced 1.40 ms" in rows[0][3]
