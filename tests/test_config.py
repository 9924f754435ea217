"""Tests of the daemon config: the shipped file, defaults, overrides, and every error naming field, value, bound."""

from pathlib import Path

import pytest

from piezo_hil.config import DEFAULT_CONFIG, DaemonConfig, config_from_dict, load_config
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
