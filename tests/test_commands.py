"""Tests of command parsing: every type, bounds from the rig, and errors naming field, value, bound."""

import json
import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.edges.commands import (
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


@pytest.mark.parametrize("payload, key", [
    (b'{"type": "status", "type": "arm"}', "type"),  # issue 9, finding 12: this armed the daemon
    (b'{"type": "step", "target_um": 1.0, "target_um": 14.0}', "target_um"),
    (b'{"type": "trajectory", "points_um": [0, 1], "dt_s": 0.1, "dt_s": 1e-3}', "dt_s"),
])
def test_duplicate_keys_are_refused_naming_the_key(payload, key):
    with pytest.raises(CommandError, match=rf"payload: duplicate key '{key}' in a JSON object; each key may appear once"):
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


# ----------------------------------------------------------------------------- physical bounds (issue 9, findings 1-2)

RIG = CommandLimits.for_model((-15.0, 15.0), 3092.0, 0.029, 20_000.0, max_trajectory_samples=1_200_000,
                              shaper_names=("none", "zv", "zvd", "zvdd", "ei", "3hump_ei"))


def test_rig_limits_are_derived_from_the_model_and_the_sample_rate():
    assert RIG.shaper_omega_n_rad_s == (773.0, 12368.0)  # a quarter to 4 times the model's
    fast = CommandLimits.for_model((-15.0, 15.0), 3092.0, 0.029, 5_000.0)
    assert fast.shaper_omega_n_rad_s[1] == pytest.approx(2 * math.pi * 5_000.0 / 8)  # 8 samples per period
    assert RIG.shaper_max_zeta == 0.5
    assert RIG.max_shaper_delay_s == pytest.approx(8 * 2 * math.pi / 3092.0)  # 8 resonance periods
    assert CommandLimits.for_model((-1, 1), 3092.0, 0.029, 20_000.0, max_shaper_delay_s=0.05).max_shaper_delay_s == 0.05


@pytest.mark.parametrize("omega", [1e-300, 1e-15, 0.001, 772.9, 12368.1, 1e300, 5e-324])
def test_absurd_shaper_omega_n_is_refused_naming_field_value_and_bound(omega):
    with pytest.raises(CommandError, match=rf"shaper: omega_n_rad_s = {re.escape(repr(omega))} rad/s is outside "
                                           r"\[773, 12368\] rad/s \(0.25 to 4 times the model's identified omega_n"):
        parse({"type": "shaper", "name": "zvd", "omega_n_rad_s": omega}, RIG)


@pytest.mark.parametrize("zeta", [0.5000001, 0.99, 0.9999999999999999])
def test_shaper_zeta_beyond_lightly_damped_is_refused(zeta):
    with pytest.raises(CommandError, match=rf"zeta = {re.escape(repr(zeta))} is outside \[0, 0.5\]"):
        parse({"type": "shaper", "name": "zv", "zeta": zeta}, RIG)


@pytest.mark.parametrize("fields", [{"omega_n_rad_s": 773.0}, {"omega_n_rad_s": 12368.0}, {"zeta": 0.5},
                                    {"zeta": 0.0}, {"zeta": 1e-300}, {}])
def test_shaper_at_the_edges_of_its_bounds_is_accepted(fields):
    assert isinstance(parse({"type": "shaper", "name": "zvd", **fields}, RIG), ShaperCommand)


@pytest.mark.parametrize(
    "obj, match",
    [
        ({"type": "sine", "amplitude_um": 1, "frequency_hz": 1e-300, "cycles": 1e-300},
         r"frequency_hz = 1e-300 Hz is below 0.0166667 Hz: one period would last more than "
         r"commands.max_trajectory_samples = 1200000"),
        ({"type": "sine", "amplitude_um": 1, "frequency_hz": 10, "cycles": 1e-300},
         r"cycles = 1e-300 at 10.0 Hz lasts 2e-297 samples, less than one sample"),
        ({"type": "sine", "amplitude_um": 1, "frequency_hz": 1e300, "cycles": 1}, r"below the Nyquist frequency"),
        ({"type": "sine", "amplitude_um": 1e300, "frequency_hz": 10, "cycles": 1}, r"leaves the model's identified"),
        ({"type": "sine", "amplitude_um": 5, "frequency_hz": 492, "cycles": 10},
         r"amplitude_um = 5.0 um at 492.0 Hz: the model's mode \(omega_n = 3092 rad/s, zeta = 0.029\) amplifies it "
         r"17.2 times to 86.\d+ um around offset_um = 0.0, beyond the identified output range \[-15.0, 15.0\] um "
         r"widened by a full-range step's overshoot \(27.39 um\); at most 2.458 um at this frequency"),
        ({"type": "trajectory", "points_um": [0, 1], "dt_s": 1e-300},
         r"dt_s = 1e-300 s: points closer than the loop's sample period 5e-05 s"),
        ({"type": "trajectory", "points_um": [0, 1], "sample_rate_hz": 1e300},
         r"sample_rate_hz = 1e\+300 Hz: points closer than the loop's sample period"),
        ({"type": "trajectory", "points_um": [0, 1], "dt_s": 1e300}, r"commands.max_trajectory_samples"),
        ({"type": "trajectory", "points_um": [0, 1], "sample_rate_hz": 1e-300}, r"commands.max_trajectory_samples"),
        ({"type": "step", "target_um": 1e-300 + 15.1}, r"outside the model's identified output range"),
    ],
)
def test_absurd_references_are_refused_naming_field_value_and_bound(obj, match):
    with pytest.raises(CommandError, match=match):
        parse(obj, RIG)


@pytest.mark.parametrize(
    "obj",
    [
        {"type": "sine", "amplitude_um": 2.45, "frequency_hz": 492.0, "cycles": 10},  # at resonance: small
        {"type": "sine", "amplitude_um": 7.5, "frequency_hz": 10.0, "offset_um": 7.5, "cycles": 1},  # edge, slow
        {"type": "sine", "amplitude_um": 1e-300, "frequency_hz": 9999.0, "cycles": 1},
        {"type": "sine", "amplitude_um": 1.0, "frequency_hz": 20_000.0 / 1_200_000, "cycles": 1},
        {"type": "trajectory", "points_um": [0, 15, -15], "dt_s": 5e-5},  # one point per loop sample
        {"type": "trajectory", "points_um": [0, 15], "sample_rate_hz": 20_000.0},
        {"type": "step", "target_um": 1e-300},
    ],
)
def test_references_at_the_edges_of_their_bounds_are_accepted(obj):
    assert parse(obj, RIG).type == obj["type"]


# ----------------------------------------------------------------------------- robust and si design options (issue 12)

BAND_RIG = CommandLimits.for_model((-15.0, 15.0), 3092.0, 0.029, 20_000.0,
                                   shaper_names=("zvd", "si", "robust"))


def test_robust_options_within_their_bounds_are_accepted_and_passed_on():
    cmd = parse({"type": "shaper", "name": "robust", "omega_band_percent": 50, "zeta_band": [0.1, 10],
                 "vibration_percent": 0.1}, BAND_RIG)
    assert cmd.options == {"omega_band_percent": 50.0, "zeta_band": (0.1, 10.0), "vibration_percent": 0.1}
    assert parse({"type": "shaper", "name": "robust"}, BAND_RIG).options == {}
    assert parse({"type": "shaper", "name": "si", "omega_band_percent": 0, "vibration_percent": 20},
                 BAND_RIG).options == {"omega_band_percent": 0.0, "vibration_percent": 20.0}


@pytest.mark.parametrize("fields, match", [
    ({"omega_band_percent": 50.5}, r"omega_band_percent = 50.5 % is outside \[0, 50\] %"),
    ({"omega_band_percent": -1}, r"omega_band_percent = -1.0 % is outside \[0, 50\] %"),
    ({"vibration_percent": 0.09}, r"vibration_percent = 0.09 % is outside \[0.1, 20\] %"),
    ({"vibration_percent": 25}, r"vibration_percent = 25.0 % is outside \[0.1, 20\] %"),
    ({"zeta_band": [0, 2]}, r"zeta_band = \[0.0, 2.0\] must be \[low, high\] factors of zeta with 0 < low <= high <= 10"),
    ({"zeta_band": [2, 1]}, r"zeta_band = \[2.0, 1.0\] must be"),
    ({"zeta_band": [1, 11]}, r"zeta_band = \[1.0, 11.0\] must be"),
    ({"zeta_band": [1]}, r"zeta_band = \[1.0\] must be"),
    ({"zeta": 0.2, "zeta_band": [0.5, 5]}, r"zeta_band = \[0.5, 5.0\]: its top 5 times zeta = 0.2 is 1, above 0.95"),
    ({"zeta_band": "wide"}, r"zeta_band"),
])
def test_absurd_robust_options_are_refused_naming_field_value_and_bound(fields, match):
    with pytest.raises(CommandError, match=r"shaper: " + match):
        parse({"type": "shaper", "name": "robust", **fields}, BAND_RIG)


def test_the_damping_band_is_bounded_by_the_models_zeta_when_the_command_gives_none():
    # the model's zeta is 0.1: the band's top factor 10 reaches 1.0
    with pytest.raises(CommandError, match=r"above 0.95"):
        parse({"type": "shaper", "name": "robust", "zeta_band": [1, 10]},
              CommandLimits.for_model((-15.0, 15.0), 3092.0, 0.1, 20_000.0, shaper_names=("robust",)))


@pytest.mark.parametrize("name, field", [("zvd", "vibration_percent"), ("si", "zeta_band"), ("zvd", "omega_band_percent")])
def test_options_a_shaper_does_not_take_are_refused(name, field):
    value = [0.5, 2.0] if field == "zeta_band" else 5.0
    with pytest.raises(CommandError, match=rf"shaper: {field}: shaper '{name}' takes no {field}"):
        parse({"type": "shaper", "name": name, field: value}, BAND_RIG)
