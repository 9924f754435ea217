"""Issue 11's accuracy targets on the simulated cantilever, as the demo measures them.

The shipped truth (asymmetry 0.0015 / um, creep 0.1 % at 1 s and 20 s) is outside both model
classes; the models are identified from the simulated sensor only.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.apps import demo
from piezo_hil.apps import demo_accuracy as da


@pytest.fixture(scope="module")
def measured():
    fs = 20_000.0
    rig = demo._SimCantilevers(fs, 7)
    classical, ident = demo._identify(rig, fs)
    full = da.identify_full(rig, fs, ident["u_sine"], ident["y_sine"])
    return classical, full, da.run_accuracy(rig, classical, full, fs)


#: issue 11's rehearsal truth: 7x the asymmetry, 10x the creep, other dynamics and amplifier lag
UNSEEN = {"hysteresis": {"quadratic_per_um": 0.0105},
          "creep": {"fractions": [0.01, 0.01], "time_constants_s": [1.0, 20.0]},
          "dynamics": {"omega_n_rad_s": 8000.0, "zeta": 0.05}, "amplifier": {"time_constant_s": 2.0e-4}}


@pytest.fixture(scope="module")
def unseen():
    fs = 20_000.0
    rig = demo._SimCantilevers(fs, 11, truth=UNSEEN)
    classical, ident = demo._identify(rig, fs)
    full = da.identify_full(rig, fs, ident["u_sine"], ident["y_sine"])
    return classical, full, da.run_accuracy(rig, classical, full, fs)


def test_on_a_truth_it_has_never_seen(unseen):
    """< 0.5 % static error, < 0.2 % creep drift over 60 s, < 0.3 % max sine error (issue 11)."""
    _, full, res = unseen
    assert full.dynamics.omega_n == pytest.approx(8000.0, rel=0.01) and full.dynamics.zeta == pytest.approx(0.05, rel=0.05)
    paper = [r for r in res["accuracy"] if r["model"] == "paper"]
    best = [r for r in res["accuracy"] if r["model"] == "full"]
    for r in best:
        assert abs(r["error_um"]) < max(0.005 * abs(r["target_um"]), 0.01), r
    assert max(abs(r["error_percent"]) for r in paper) > 10.0, paper  # the classical PI cannot fit 7x asymmetry
    c = res["creep"]
    assert c["drift_percent_uncompensated"] > 1.5 and abs(c["drift_percent_compensated"]) < 0.2, c
    assert res["sine_accuracy"][1]["tracking_peak_percent"] < 0.3, res["sine_accuracy"]


def test_staircase_targets_follow_the_identified_range():
    assert da.staircase_targets((-14.0, 15.0)) == pytest.approx([0.33 * 15, 0.66 * 15, 0.97 * 15, 0.33 * 15, -0.95 * 14])


def test_the_full_chain_meets_the_static_error_target_where_the_paper_chain_does_not(measured):
    _, full, res = measured
    rows = res["accuracy"]
    assert [set(r) for r in rows] == [{"target_um", "error_um", "error_percent", "model"}] * 10
    paper = [r for r in rows if r["model"] == "paper"]
    best = [r for r in rows if r["model"] == "full"]
    assert [r["target_um"] for r in best] == pytest.approx(da.staircase_targets(full.output_range_um))
    for r in best:  # < 0.2 % of the target, or the sensor's 10 nm where that is larger
        assert abs(r["error_um"]) < max(0.002 * abs(r["target_um"]), 0.01), r
        assert r["error_percent"] == pytest.approx(100 * r["error_um"] / abs(r["target_um"]), rel=1e-12)
    assert max(abs(r["error_percent"]) for r in paper) > 1.5, paper  # the classical PI: ~2 % at the top


def test_creep_drift_over_60_s_is_compensated(measured):
    _, full, res = measured
    c = res["creep"]
    assert c["hold_s"] == 60.0
    assert 0.12 < c["drift_percent_uncompensated"] < 0.3, c  # the truth: 0.2 % in all, 0.19 % after 0.1 s
    assert abs(c["drift_percent_compensated"]) < 0.05, c
    assert full.creep is not None and all(tau not in (1.0, 20.0) for tau in full.creep.time_constants_s)


def test_quasi_static_sine_tracking(measured):
    _, _, res = measured
    paper, best = res["sine_accuracy"]
    assert best["model"] == "full" and best["frequency_hz"] == 1.0 and 14.0 < best["amplitude_um"] <= 15.0
    assert best["tracking_peak_percent"] < 0.3, best
    assert paper["tracking_peak_percent"] > 2 * best["tracking_peak_percent"], (paper, best)


def test_hold_drift_is_the_largest_excursion():
    fs = 1000.0
    y = np.r_[np.zeros(5), np.full(1000, 10.0)]
    y[5 + 500:5 + 600] += 0.05  # a bump in the middle, back at the end
    assert da.hold_drift_percent(y, 5, fs, 10.0) == pytest.approx(0.5)


def test_the_table_shows_both_chains(measured):
    _, _, res = measured
    text = da.format_accuracy(res)
    assert "classical PI (paper chain)" in text and "asymmetric PI + creep (full chain)" in text
    assert "creep drift over a 60 s hold" in text and "staircase hold 5" in text
