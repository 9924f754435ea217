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


def _full_model():
    import dataclasses

    from piezo_hil.numerics.creep import CreepModel
    from piezo_hil.numerics.gpi import AsymmetricPIModel
    m = _model()
    return dataclasses.replace(m, amplifier_lag_s=4e-4,
                               asymmetric=AsymmetricPIModel(m.pi, (0.0015, -2e-5), (-16.0, 16.0)),
                               creep=CreepModel(fractions=(0.01, 0.004), time_constants_s=(1.0, 20.0)))


def test_asymmetry_and_creep_round_trip_as_version_2(tmp_path):
    m = _full_model()
    data = model_to_dict(m)
    assert data["version"] == 2
    assert data["asymmetric"] == {"poly": [0.0015, -2e-5], "q_range": [-16.0, 16.0]}
    assert data["creep"] == {"fractions": [0.01, 0.004], "time_constants_s": [1.0, 20.0]}
    back = load_model(save_model(m, tmp_path / "full.json"))
    assert back.asymmetric == m.asymmetric and back.asymmetric.pi == back.pi
    assert back.creep == m.creep
    assert model_to_dict(back) == data


def test_files_without_the_new_sections_load_as_classical_pi_without_creep(tmp_path):
    data = model_to_dict(_model())
    assert data["version"] == 1 and "asymmetric" not in data and "creep" not in data
    old = load_model(save_model(_model(), tmp_path / "old.json"))
    assert old.asymmetric is None and old.creep is None
    # the shipped model as on main before this change (a version-1 file)
    shipped = json.loads(config_path("model_sim.json").read_text())
    shipped.pop("asymmetric", None), shipped.pop("creep", None)
    shipped["version"] = 1
    path = tmp_path / "shipped_v1.json"
    path.write_text(json.dumps(shipped))
    m = load_model(path)
    assert m.asymmetric is None and m.creep is None and m.pi.n_operators == 15


def _write_full(tmp_path, mutate):
    data = model_to_dict(_full_model())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["creep"].update(fractions=[-0.1, 0.0]), r"creep.fractions.0: .*greater than or equal to 0 .*-0.1"),
    (lambda d: d["creep"].update(fractions=[0.6, 0.5]), r"creep: .*fractions sum to 1.1, must be < 1"),
    (lambda d: d["creep"].update(time_constants_s=[1e-4, 20.0]), r"creep.time_constants_s.0: .*greater than or equal to 0.001"),
    (lambda d: d["creep"].update(time_constants_s=[1.0]), r"creep: .*time_constants_s has 1 elements and fractions 2"),
    (lambda d: d["creep"].update(fractions=["0.01", 0.0]), r"creep.fractions.0: .*valid number"),
    (lambda d: d["creep"].update(extra=1), r"creep.extra: Extra inputs are not permitted"),
    (lambda d: d["asymmetric"].update(q_range=[5.0, -5.0]), r"asymmetric.q_range: .*low < high, got \[5.0, -5.0\]"),
    (lambda d: d["asymmetric"].update(poly=[-0.2]), r"AsymmetricPIModel.poly\[0\]: a_2 = -0.2 makes P'.* <= 0"),
    (lambda d: d["asymmetric"].update(poly=[0.0] * 7), r"asymmetric.poly: .*at most 6"),
])
def test_bad_new_sections_name_the_field_value_and_bound(tmp_path, mutate, message):
    with pytest.raises(ConfigError, match=message):
        load_model(_write_full(tmp_path, mutate))


def test_non_finite_new_parameters_are_refused(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(model_to_dict(_full_model())).replace("0.0015", "NaN"))
    with pytest.raises(ConfigError, match=r"asymmetric.poly.0: Input should be a finite number \(got nan\)"):
        load_model(path)


def test_the_asymmetric_operators_must_be_the_models_pi():
    import dataclasses

    from piezo_hil.errors import ModelError
    from piezo_hil.numerics.gpi import AsymmetricPIModel
    m = _model()
    other = PIModel(m.pi.thresholds, m.pi.weights * 1.1)
    with pytest.raises(ModelError, match=r"CompensationModel.asymmetric.pi: must equal CompensationModel.pi"):
        dataclasses.replace(m, asymmetric=AsymmetricPIModel(other, (0.001,), (-15.0, 15.0)))
    with pytest.raises(ModelError, match=r"CompensationModel.creep: expected a CreepModel or None, got dict"):
        dataclasses.replace(m, creep={"fractions": [0.01]})
