"""Model files: round trip, validation at the edge, and the shipped default model."""

import json

import numpy as np
import pytest

from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.errors import ConfigError
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.edges.modelfile import load_model
from piezo_hil.edges.modelfile import model_to_dict
from piezo_hil.edges.modelfile import save_model
from piezo_hil.paths import config_path


def _model(weights=(0.3, 0.05, -0.01, 0.02)):
    r = np.arange(len(weights)) * 10.0
    return CompensationModel(
        pi=PIModel(r, np.asarray(weights, float)),
        dynamics=SecondOrder(3092.0, 0.029),
        input_range_v=(-40.0, 40.0),
        output_range_um=(-14.0, 14.0),
        gain_um_per_v=0.35,
        provenance={"tool": "test"},
    )


def test_round_trip_is_exact(tmp_path):
    m = _model()
    path = save_model(m, tmp_path / "m.json")
    back = load_model(path)
    assert back.pi == m.pi
    assert (back.dynamics.omega_n, back.dynamics.zeta, back.dynamics.gain) == (3092.0, 0.029, 1.0)
    assert back.input_range_v == m.input_range_v and back.output_range_um == m.output_range_um
    assert back.provenance == {"tool": "test"}
    assert not (tmp_path / "m.json.tmp").exists()


def _write(tmp_path, mutate):
    data = model_to_dict(_model())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="other"), "format: .*must be 'piezo-hil/compensation-model'"),
    (lambda d: d.update(version=7), "version: .*unsupported version 7"),
    (lambda d: d.update(colour="red"), "colour: Extra inputs are not permitted"),
    (lambda d: d["dynamics"].update(zeta=1.5), "dynamics.zeta: .*less than 1 .*1.5"),
    (lambda d: d["dynamics"].update(omega_n_rad_s=-1), "dynamics.omega_n_rad_s: .*greater than 0"),
    (lambda d: d.update(input_range_v=[40, -40]), r"input_range_v: .*low < high, got \[40.0, -40.0\]"),
    (lambda d: d.update(gain_um_per_v=0), "gain_um_per_v: .*greater than 0"),
    (lambda d: d["pi"].update(weights=[-0.1, 0.2, 0.1, 0.1]), r"weights\[0\]: h_0 = -0.1 must be > 0"),
    (lambda d: d["pi"].update(weights=[0.1, -0.2, 0.1, 0.1]), "partial sum S_1 .* must be > 0"),
    (lambda d: d["pi"].update(thresholds=[1.0, 2.0, 3.0, 4.0]), "thresholds"),
])
def test_invalid_files_name_the_field_value_and_bound(tmp_path, mutate, message):
    with pytest.raises(ConfigError, match=message):
        load_model(_write(tmp_path, mutate))


def test_unreadable_and_non_json_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_model(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{nope")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_model(tmp_path / "x.json")


def test_the_shipped_model_is_valid_and_has_provenance():
    m = load_model(config_path("model_sim.json"))
    assert m.pi.n_operators == 15
    assert m.provenance["tool"] == "piezo_hil.identify.identify_model"
    assert m.provenance["created_by"] == "tools/make_sim_model.py"
    m.pi.inverse()


def test_duplicate_keys_are_refused_naming_the_key(tmp_path):
    """Issue 9, finding 12: the last of two keys silently won."""
    text = json.dumps(model_to_dict(_model()))
    path = tmp_path / "dup.json"
    path.write_text(text[:-1] + ', "gain_um_per_v": 9.0}')
    with pytest.raises(ConfigError, match=r"dup.json: duplicate key 'gain_um_per_v' in a JSON object"):
        load_model(path)
    # quoting a key that is not part of the format would show the file's content
    path.write_text('{"db_password": 1, "db_password": 2}')
    with pytest.raises(ConfigError, match=r"a key appears twice in one JSON object") as err:
        load_model(path, quiet=True)
    assert "db_password" not in str(err.value)


def test_the_amplifier_lag_round_trips_and_older_files_without_it_load(tmp_path):
    import dataclasses
    m = dataclasses.replace(_model(), amplifier_lag_s=4.1e-4)
    data = model_to_dict(m)
    assert data["dynamics"]["amplifier_lag_s"] == 4.1e-4
    assert load_model(save_model(m, tmp_path / "lag.json")).amplifier_lag_s == 4.1e-4
    old = model_to_dict(_model())
    assert "amplifier_lag_s" not in old["dynamics"]  # a model without it is written as before
    assert load_model(save_model(_model(), tmp_path / "old.json")).amplifier_lag_s is None
    with pytest.raises(ConfigError, match=r"dynamics.amplifier_lag_s: .*greater than or equal to 0"):
        load_model(_write(tmp_path, lambda d: d["dynamics"].update(amplifier_lag_s=-1e-4)))
