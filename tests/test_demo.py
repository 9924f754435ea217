"""The demo reproduces the paper's trends on the simulated cantilever (issue 2, "Done when")."""

import json

import numpy as np
import pytest

from piezo_hil.cli import main
from piezo_hil.apps.demo import format_table
from piezo_hil.apps.demo import run_experiments


@pytest.fixture(scope="module")
def result():
    return run_experiments(20_000.0, seed=3, harmonic_points=8)


def _step(result, name):
    return next(s for s in result["steps"] if s["shaper"] == name)


def test_identification_matches_the_paper(result):
    ident = result["identification"]
    assert abs(ident["omega_n_rad_s"] - 3092) / 3092 < 0.005
    assert abs(ident["zeta"] - 0.029) / 0.029 < 0.05
    assert abs(ident["amplitude_um_at_40v"] - 15.0) < 0.5


def test_hysteresis_before_and_after(result):
    h = result["hysteresis"]
    assert abs(h["before_percent"] - 18.6) < 1.0, h
    assert 0 < h["after_percent"] < 2.0, h
    for row in result["tracking"]:
        if row["frequency_hz"] == 1.0:
            assert row["compensated"]["hysteresis_percent"] < 2.0, row
            assert row["compensated"]["tracking_rms_um"] < row["uncompensated"]["tracking_rms_um"] / 3, row


def test_step_table_trends(result):
    none = _step(result, "none")
    assert 45 < none["overshoot_percent"] < 56, none
    assert none["settling_time_ms"] > 28.5, none
    for name, impulses in (("zvd", 3), ("zvdd", 4)):
        s = _step(result, name)
        assert s["impulses"] == impulses
        assert s["overshoot_percent"] < 1.0, s
        assert s["settling_time_ms"] < 5.0, s
    assert _step(result, "zv")["impulses"] == 2
    assert {s["shaper"] for s in result["steps"]} >= {"none", "zv", "zvd", "zvdd", "ei", "mzv"}


def test_steps_report_their_final_error_against_the_target(result):
    for s in result["steps"]:
        assert s["target_um"] == 15.0
        assert s["final_error_um"] == pytest.approx(s["final_um"] - 15.0, abs=1e-12)
        assert s["final_error_percent"] == pytest.approx(100 * s["final_error_um"] / 15.0, rel=1e-12)
    # the classical PI on the shipped (asymmetric) truth: the compensated step ends about 2 % high
    assert 0.5 < _step(result, "zvd")["final_error_percent"] < 3.0, _step(result, "zvd")
    text = format_table(result)
    assert "zvd (3 imp): final error vs target (%)" in text and "max / rms err (% of range)" in text


def test_sines_report_max_and_rms_error_against_the_reference(result):
    for row in result["tracking"]:
        for label in ("uncompensated", "compensated"):
            c = row[label]
            rng = 2 * row["amplitude_um"]
            assert c["tracking_peak_percent"] == pytest.approx(100 * c["tracking_peak_um"] / rng, rel=1e-3)
            assert c["tracking_rms_percent"] <= c["tracking_peak_percent"]


def test_harmonic_response_peak_is_removed_by_shaping(result):
    h = result["harmonic"]
    none = np.asarray(h["none"]["magnitude_db"])
    peak = int(np.argmax(none))
    assert 300 < h["frequency_hz"][peak] < 800, h["frequency_hz"][peak]  # the 492 Hz mode
    assert none[peak] > none[0] + 6  # lightly damped resonance above the static gain
    assert abs(none[0]) < 1.0  # hysteresis compensated: unit gain at low frequency
    for name in ("zvd", "zvdd"):
        assert h[name]["magnitude_db"][peak] < none[peak] - 15, name


def test_table_names_every_step(result):
    text = format_table(result)
    for s in result["steps"]:
        assert f"{s['shaper']} ({s['impulses']} imp)" in text
    assert "50.8" in text and "18.6" in text


def test_cli_json_and_plots(tmp_path, capsys, monkeypatch):
    import piezo_hil.apps.demo as demo

    monkeypatch.setattr(demo, "run_experiments",
                        lambda fs, seed, out: run_experiments(fs, seed, out, harmonic_points=4))
    assert main(["demo", "--json", "--out", str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) >= {"steps", "hysteresis", "identification", "tracking", "harmonic", "accuracy", "creep"}
    assert {r["model"] for r in data["accuracy"]} == {"paper", "full"}
    assert set(data["creep"]) == {"hold_s", "drift_percent_uncompensated", "drift_percent_compensated"}
    assert set(data["hysteresis"]) >= {"before_percent", "after_percent"}
    for s in data["steps"]:
        assert set(s) >= {"shaper", "impulses", "overshoot_percent", "settling_time_ms", "final_um",
                          "target_um", "final_error_um", "final_error_percent"}
    for row in data["tracking"]:
        for label in ("uncompensated", "compensated"):
            assert set(row[label]) >= {"hysteresis_percent", "tracking_rms_um", "tracking_peak_um",
                                       "tracking_rms_percent", "tracking_peak_percent"}
    for name in ("fig09_hysteresis.png", "fig11_steps.png", "fig12_harmonic.png", "model.json", "model_full.json"):
        assert (tmp_path / name).stat().st_size > 1000


def test_cli_rejects_bad_sample_rate(capsys):
    assert main(["demo", "--sample-rate", "500", "--no-plots"]) == 2
    assert "500" in capsys.readouterr().err


def test_robust_steps_cover_both_shapers_and_every_omega_error(result):
    rows = result["robust_steps"]
    assert [(r["shaper"], r["omega_error_percent"]) for r in rows] == [
        (s, e) for s in ("zvd", "robust") for e in (-10.0, -5.0, 0.0, 5.0, 10.0)]
    for r in rows:
        assert set(r) == {"shaper", "omega_error_percent", "overshoot_percent", "settling_time_ms", "peak_voltage_v"}
        assert r["peak_voltage_v"] <= 45.0
    robust = [r for r in rows if r["shaper"] == "robust"]
    # the full chain, omega_n +-10 %, the demo's own model (0.70 % / 2.98 ms at worst; over the whole box on
    # the shipped model, tools/robust_table.py: 0.90 % / 3.12 ms)
    assert max(r["overshoot_percent"] for r in robust) < 1.0 and max(r["settling_time_ms"] for r in robust) < 3.3, robust
    assert "robust (" in format_table(result) and "omega -10 %" in format_table(result)


def test_preview_tracking_rows_beside_the_papers(result):
    rows = result["tracking_preview"]
    assert [r["frequency_hz"] for r in rows] == [1.0, 10.0, 50.0, 100.0, 150.0]
    for r in rows:
        assert r["rms_error_percent"] < r["rms_error_percent_without_preview"] + 0.01, r
    fifty = rows[2]
    assert fifty["rms_error_percent"] < fifty["rms_error_percent_without_preview"] / 8, fifty
    assert "rms err in time (% of range)" in format_table(result)
