"""Tests of command parsing: every type, bounds from the rig, and errors naming field, value, bound."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.commands import (
    COMMAND_TYPES,
    Arm,
    CommandLimits,
    HysteresisCompensation,
    ReloadModel,
    RunStart,
    ShaperCommand,
    Sine,
    Step,
    Trajectory,
    error_reply,
    parse_command,
)
from piezo_hil.errors import CommandError

LIMITS = CommandLimits(output_range_um=(-15.0, 15.0), sample_rate_hz=20_000.0,
                       max_trajectory_samples=100_000, max_payload_bytes=4096,
                       shaper_names=("none", "zv", "zvd"))


def parse(obj, limits=LIMITS):
    return parse_command(json.dumps(obj).encode(), limits)


@pytest.mark.parametrize(
    "obj, cls",
    [
        ({"type": "arm"}, Arm),
        ({"type": "arm", "label": "step test 1"}, Arm),
        ({"type": "step", "target_um": 15}, Step),
        ({"type": "sine", "amplitude_um": 5, "frequency_hz": 10, "offset_um": 1, "cycles": 3}, Sine),
        ({"type": "trajectory", "points_um": [0, 1, 2], "dt_s": 0.001}, Trajectory),
        ({"type": "trajectory", "points_um": [0, 1], "sample_rate_hz": 1000}, Trajectory),
        ({"type": "shaper", "name": "zvd"}, ShaperCommand),
        ({"type": "shaper", "name": "zv", "omega_n_rad_s": 3000, "zeta": 0.03}, ShaperCommand),
        ({"type": "hysteresis_compensation", "enabled": False}, HysteresisCompensation),
        ({"type": "run_start", "label": "zvd_15um"}, RunStart),
        ({"type": "reload_model", "path": "configs/model_sim.json"}, ReloadModel),
    ],
)
def test_valid_commands(obj, cls):
    cmd = parse(obj)
    assert isinstance(cmd, cls)
    assert cmd.type == obj["type"]
    back = cmd.to_dict()
    assert back["type"] == obj["type"]


def test_types_without_fields():
    for t in ("disarm", "run_stop", "status"):
        assert parse({"type": t}).type == t
    assert set(COMMAND_TYPES) >= {"arm", "disarm", "step", "sine", "trajectory", "shaper",
                                  "hysteresis_compensation", "run_start", "run_stop", "status"}


def test_shaper_accepts_omega_n_alias():
    assert parse({"type": "shaper", "name": "zv", "omega_n": 3100.0}).omega_n_rad_s == 3100.0


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"not json", r"payload: not valid JSON"),
        (b"\xff\xfe", r"payload: not UTF-8"),
        (b"[1, 2]", r"a command must be a JSON object, got list"),
        (b'{"type": "launch"}', r"type: unknown command 'launch'; known types are \['arm'"),
        (b'{"target_um": 1}', r"type: missing"),
        (b'{"type": "step"}', r"step: target_um: required field missing"),
        (b'{"type": "step", "target_um": 1, "speed": 2}', r"step: speed: unknown field \(got 2\)"),
        (b'{"type": "step", "target_um": NaN}', r"NaN is not a finite number"),
        (b'{"type": "step", "target_um": Infinity}', r"Infinity is not a finite number"),
        (b'{"type": "step", "target_um": 1e999}', r"target_um: Input should be a finite number \(got inf\)"),
        (b'{"type": "step", "target_um": "3"}', r"target_um: Input should be a valid number \(got '3'\)"),
        (b'{"type": "step", "target_um": 15.5}', r"target_um = 15.5 um is outside the model's identified output range \[-15.0, 15.0\] um"),
        (b'{"type": "sine", "amplitude_um": 10, "frequency_hz": 5, "offset_um": 8, "cycles": 1}',
         r"offset_um \+- amplitude_um = \[-2.0, 18.0\] um leaves the model's identified output range"),
        (b'{"type": "sine", "amplitude_um": 1, "frequency_hz": 10000, "offset_um": 0, "cycles": 1}',
         r"frequency_hz = 10000.0 Hz must be below the Nyquist frequency 10000.0 Hz"),
        (b'{"type": "sine", "amplitude_um": -1, "frequency_hz": 10, "offset_um": 0, "cycles": 1}',
         r"amplitude_um: Input should be greater than or equal to 0 \(got -1\)"),
        (b'{"type": "sine", "amplitude_um": 1, "frequency_hz": 1, "offset_um": 0, "cycles": 1000}',
         r"lasts 20000000 samples, more than commands.max_trajectory_samples = 100000"),
        (b'{"type": "trajectory", "points_um": [0, 16], "dt_s": 0.1}', r"points_um\[1\] = 16.0 um is outside"),
        (b'{"type": "trajectory", "points_um": [0, 1], "dt_s": 0.1, "sample_rate_hz": 10}', r"give exactly one of sample_rate_hz or dt_s"),
        (b'{"type": "trajectory", "points_um": [0], "dt_s": 0.1}', r"points_um: List should have at least 2 items"),
        (b'{"type": "trajectory", "points_um": [0, 1], "dt_s": 10}', r"lasts 200001 samples.*max_trajectory_samples = 100000"),
        (b'{"type": "shaper", "name": "magic"}', r"name = 'magic' is not a shaper; known shapers are \['none', 'zv', 'zvd'\]"),
        (b'{"type": "shaper", "name": "zv", "zeta": 1.5}', r"zeta: Input should be less than 1"),
        (b'{"type": "hysteresis_compensation", "enabled": "yes"}', r"enabled: Input should be a valid boolean"),
        (b'{"type": "run_start", "label": "../../etc"}', r"run_start: label: String should match pattern"),
        (b'{"type": "run_start"}', r"run_start: label: required field missing"),
        (b'{"type": "reload_model", "path": "/etc/shadow"}', r"path = '/etc/shadow' must name a .json model file"),
        (b'{"type": "arm"}' + b" " * 5000, r"payload: 5015 bytes exceeds commands.max_payload_bytes = 4096"),
        (b"[" * 3000 + b"]" * 3000, r"payload: .*(nested too deeply|exceeds)"),
    ],
)
def test_invalid_commands_name_field_value_and_bound(payload, match):
    with pytest.raises(CommandError, match=match):
        parse_command(payload, LIMITS)


def test_without_limits_only_rig_independent_checks_run():
    assert parse({"type": "step", "target_um": 1e6}, limits=None).target_um == 1e6
    with pytest.raises(CommandError, match="target_um: required field missing"):
        parse({"type": "step"}, limits=None)


def test_error_reply_shape():
    assert error_reply("x: bad", sample=3) == {"ok": False, "error": "x: bad", "sample": 3}


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_command_error(payload):
    try:
        parse_command(payload, LIMITS)
    except CommandError:
        pass


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(COMMAND_TYPES), st.dictionaries(
    st.sampled_from(["target_um", "amplitude_um", "frequency_hz", "offset_um", "cycles", "points_um",
                     "dt_s", "sample_rate_hz", "name", "enabled", "label", "path", "x"]),
    json_values, max_size=5))
def test_random_fields_parse_or_raise_command_error(kind, fields):
    try:
        cmd = parse_command(json.dumps({"type": kind, **fields}).encode(), LIMITS)
    except CommandError:
        return
    assert cmd.type == kind
