"""Tests of the daemon config: the shipped file, defaults, overrides, and every error naming field, value, bound."""

from pathlib import Path

import pytest

from piezo_hil.edges.config import DEFAULT_CONFIG
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.edges.config import config_from_dict
from piezo_hil.edges.config import load_config
from piezo_hil.errors import ConfigError


def test_shipped_config_loads_and_resolves_the_model_next_to_it():
    cfg = load_config()
    assert cfg.rig == "sim" and cfg.driver.name == "sim"
    assert cfg.model == (DEFAULT_CONFIG.parent / "model_sim.json").resolve()
    assert cfg.sample_rate_hz == 20_000.0 and cfg.block_size == 20
    assert cfg.block_period_s == pytest.approx(1e-3)
    assert cfg.ramp_samples == 400  # 20 ms at 20 kHz
    assert cfg.to_dict()["limits"]["v_max"] == 45.0


def test_overrides_apply_before_validation(tmp_path):
    cfg = load_config(overrides={
        "rig": "bench-2", "runs_dir": str(tmp_path), "pacing.enabled": False,
        "zenoh.listen": ["tcp/127.0.0.1:17447"], "zenoh.connect": None,
    })
    assert cfg.rig == "bench-2" and cfg.runs_dir == tmp_path and not cfg.pacing.enabled
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:17447"]
    with pytest.raises(ConfigError, match=r"rig: String should match pattern .* \(got 'a/b'\)"):
        load_config(overrides={"rig": "a/b"})


def test_defaults_are_a_valid_config():
    cfg = DaemonConfig()
    assert cfg.overrun.action == "fault" and cfg.overrun.buffer_ms == 20.0
    assert cfg.model is None


@pytest.mark.parametrize(
    "data, match",
    [
        ({"sample_rate_hz": 500.0}, r"sample_rate_hz: Input should be greater than or equal to 1000 \(got 500.0\)"),
        ({"sample_rate_hz": 200_000.0}, r"sample_rate_hz: Input should be less than or equal to 100000"),
        ({"block_size": 0}, r"block_size: Input should be greater than or equal to 1"),
        ({"bogus": 1}, r"bogus: Extra inputs are not permitted"),
        ({"limits": {"v_max": 10.0, "volts": 3}}, r"limits.volts: Extra inputs are not permitted"),
        ({"limits": {"v_min": 5.0, "v_max": 10.0}}, r"limits: the range \[5.0, 10.0\] V must contain 0 V"),
        ({"limits": {"v_min": 5.0, "v_max": -10.0}}, r"v_min = 5.0 V must be below v_max = -10.0 V"),
        ({"limits": {"slew_v_per_s": float("nan")}}, r"limits.slew_v_per_s: Input should be a finite number"),
        ({"limits": {"slew_v_per_s": 1000.0}}, r"safety.ramp_ms: 20.0 ms at limits.slew_v_per_s 1000.0 V/s moves only 20 V.* ramp_ms must be >= 40 ms"),
        ({"overrun": {"buffer_ms": 0.5}}, r"overrun.buffer_ms: 0.5 ms is shorter than one block \(1 ms"),
        ({"overrun": {"action": "explode"}}, r"overrun.action: Input should be 'fault' or 'resync'"),
        ({"sensor": {"range_um": [5.0, -5.0]}}, r"sensor.range_um: must be \(low, high\) with low < high"),
        ({"block_size": 5000}, r"block_size: 5000 samples at 20000.0 Hz is 250 ms; a block must be at most 100 ms"),
        ({"zenoh": {"mode": "router"}}, r"zenoh.mode: Input should be 'peer' or 'client'"),
    ],
)
def test_invalid_values_name_field_value_and_bound(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("rig = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    typo = tmp_path / "typo.toml"
    typo.write_text("[limits]\nv_maxx = 3.0\n")
    with pytest.raises(ConfigError, match=rf"config file {typo}: limits.v_maxx: Extra inputs are not permitted"):
        load_config(typo)


def test_relative_model_path_is_resolved_against_the_config_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    f = tmp_path / "sub" / "rig.toml"
    f.write_text('model = "models/m.json"\n')
    assert load_config(f).model == (tmp_path / "sub" / "models" / "m.json").resolve()
    absolute = config_from_dict({"model": "/abs/m.json"}, base_dir=tmp_path)
    assert absolute.model == Path("/abs/m.json")


# ----------------------------------------------------------------------------- strict types (issue 9, finding 11)


@pytest.mark.parametrize(
    "toml, match",
    [
        ('[pacing]\nenabled = "no"\n', r"pacing.enabled: Input should be a valid boolean \(got 'no'\)"),
        ('[limits]\nv_max = "45"\n', r"limits.v_max: Input should be a valid number \(got '45'\)"),
        ('[security]\nenabled = "true"\n', r"security.enabled: Input should be a valid boolean \(got 'true'\)"),
        ("[pacing]\nenabled = 1\n", r"pacing.enabled: Input should be a valid boolean \(got 1\)"),
        ("block_size = 20.0\n", r"block_size: Input should be a valid integer \(got 20.0\)"),
        ('sample_rate_hz = "20000"\n', r"sample_rate_hz: Input should be a valid number \(got '20000'\)"),
        ('[commands]\nqueue_size = "64"\n', r"commands.queue_size: Input should be a valid integer \(got '64'\)"),
        ('[compensation]\nhysteresis_compensation = "off"\n',
         r"compensation.hysteresis_compensation: Input should be a valid boolean \(got 'off'\)"),
        ("rig = 7\n", r"rig: Input should be a valid string \(got 7\)"),
        ('[sensor]\nrange_um = ["-100", 100.0]\n', r"sensor.range_um.0: Input should be a valid number \(got '-100'\)"),
    ],
    ids=["pacing-enabled-no", "v_max-string", "security-enabled-true", "bool-int", "block_size-float",
         "sample_rate-string", "queue_size-string", "hysteresis-off", "rig-int", "range-string"],
)
def test_config_types_are_strict(tmp_path, toml, match):
    path = tmp_path / "typed.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=rf"config file {path}: {match}"):
        load_config(path)


def test_integers_are_floats_and_every_shipped_config_loads(tmp_path):
    cfg = config_from_dict({"sample_rate_hz": 20000, "limits": {"v_min": -45, "v_max": 45, "slew_v_per_s": 400000},
                            "sensor": {"range_um": [-100, 100]}, "runs_dir": str(tmp_path)})
    assert cfg.limits.v_max == 45.0 and isinstance(cfg.limits.v_max, float) and cfg.sensor.range_um == (-100.0, 100.0)
    assert cfg.runs_dir == tmp_path
    shipped = sorted(p for p in DEFAULT_CONFIG.parent.glob("daemon_*.toml"))
    assert len(shipped) >= 3
    for path in shipped:
        assert load_config(path).sample_rate_hz == 20_000.0, path


def test_the_daemons_login_is_its_rig():
    """Behind the lab router user D serves piezo/D/... only: a rig logged in under another name is refused."""
    lab = {"rig": "rig1", "security": {"user": "rig1", "password_file": "/x/rig1.password"}}
    assert config_from_dict(lab).security.user == "rig1"
    for data, overrides in (({**lab, "rig": "lab1"}, None), (lab, {"rig": "lab1"})):  # the file, or --rig
        with pytest.raises(ConfigError, match=r"security.user: 'rig1' is not the rig 'lab1'; the lab router lets "
                                              r"a daemon user serve the rig of its own name only .*piezo/rig1/"):
            config_from_dict(data, overrides=overrides)
