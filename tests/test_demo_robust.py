"""The robust shaper on simulated cantilevers whose truth differs from the model (issue 12 target, cheap part).

The model is the shipped one (configs/model_sim.json, identified from the simulator by the
project's own code); the truth's omega_n, zeta and amplifier lag are changed, the model kept.
"""

import pytest

from piezo_hil.apps import demo_robust as D
from piezo_hil.edges.modelfile import load_model
from piezo_hil.paths import config_path

FS = 20_000.0


@pytest.fixture(scope="module")
def model():
    return load_model(config_path("model_sim.json"))


# the corners where the paper's zvd does worst (omega -10 %, zeta x0.5) and the opposite ones
CORNERS = [(0.9, 0.5, 0.9), (0.9, 0.5, 1.1), (1.1, 2.0, 1.1), (1.1, 0.5, 1.1)]


@pytest.mark.parametrize("omega, zeta, lag", CORNERS)
def test_robust_on_the_full_chain_stays_within_its_measured_bounds(model, omega, zeta, lag):
    """Measured over the whole box (tools/robust_table.py): worst 0.90 % / 3.12 ms, 39.5 V, no sample limited."""
    robust = D.truth_step(model, D.design("robust", model), FS, omega_factor=omega, zeta_factor=zeta,
                          lag_factor=lag)
    zvd = D.truth_step(model, D.design("zvd", model), FS, omega_factor=omega, zeta_factor=zeta, lag_factor=lag)
    assert robust["overshoot_percent"] < 1.0, robust  # 0.37 to 0.76 % at these corners
    assert robust["settling_time_ms"] < 3.2, robust
    assert robust["peak_voltage_v"] <= 45.0 and robust["limited_samples"] == 0, robust
    if omega == 0.9:  # where zvd overshoots beyond 1 %
        assert zvd["overshoot_percent"] > 1.0 > robust["overshoot_percent"], (robust, zvd)


def test_robust_on_the_paper_chain_settles_where_zvd_rings(model):
    got = {name: D.truth_step(model, D.design(name, model), FS, omega_factor=0.9, zeta_factor=0.5, lag_factor=0.9,
                              chain="paper") for name in ("zvd", "robust")}
    assert got["robust"]["settling_time_ms"] < 3.6 < 2 * 3.6 < got["zvd"]["settling_time_ms"], got
    # designed for the full chain's linear part (the lag before D(s)), not this one: 1.59 % against 2.37 %
    assert got["robust"]["overshoot_percent"] < got["zvd"]["overshoot_percent"], got


def test_robust_steps_rows_and_table(model):
    rows = D.robust_steps(model, FS, shapers=("robust",))
    assert [r["omega_error_percent"] for r in rows] == [-10.0, -5.0, 0.0, 5.0, 10.0]
    for r in rows:
        assert set(r) == {"shaper", "omega_error_percent", "overshoot_percent", "settling_time_ms", "peak_voltage_v"}
        assert r["shaper"] == "robust" and r["overshoot_percent"] < 1.5 and r["settling_time_ms"] < 3.4
    text = D.format_robust(rows)
    assert "omega -10 %" in text and text.splitlines()[2].startswith("robust")


def test_design_uses_the_model_lag(model):
    s = D.design("robust", model)
    assert s.lag_s == pytest.approx(model.amplifier_lag_s)
    assert D.design("zvd", model).name == "zvd"
