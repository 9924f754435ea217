"""Tests of the output limiter: range and slew sample by sample, flags, state, numba = Python."""

import numpy as np
import pytest

from piezo_hil.edges import telemetry
from piezo_hil.errors import ConfigError, ModelError
from piezo_hil.stages import LimiterStage
from piezo_hil.stages.limiter import CLAMPED_FLAG, SLEW_FLAG, _limiter_kernel_py, limiter_kernel

FS = 20_000.0


def _reference(x, v_min, v_max, step, last):
    """Independent per-sample formula: clamp, then clip the change to +-step."""
    out = np.empty_like(x)
    clamped = np.zeros(x.shape, bool)
    slewed = np.zeros(x.shape, bool)
    for i, v in enumerate(x):
        if not np.isfinite(v):  # nan and +-inf hold the last output
            c, clamped[i] = last, True
        else:
            c = float(np.clip(v, v_min, v_max))
            clamped[i] = c != v
        slewed[i] = abs(c - last) > step
        s = last + float(np.clip(c - last, -step, step)) if slewed[i] else c
        out[i] = last = s
    return out, clamped, slewed


def test_flag_bits_are_the_telemetry_bits():
    assert CLAMPED_FLAG == telemetry.FLAG_VOLTAGE_CLAMPED
    assert SLEW_FLAG == telemetry.FLAG_SLEW_LIMITED


@pytest.mark.parametrize("kernel", [limiter_kernel, _limiter_kernel_py], ids=["numba", "python"])
def test_random_input_matches_reference_and_respects_limits(kernel):
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 60.0, 5000)
    x[rng.integers(0, x.size, 50)] = np.nan
    x[rng.integers(0, x.size, 20)] = np.inf  # issue 9: +inf drove the output to v_max
    x[rng.integers(0, x.size, 20)] = -np.inf
    step = 5e5 / FS
    state = np.array([0.0])
    out = np.empty_like(x)
    flags = np.zeros(x.shape, np.uint8)
    kernel(x, -40.0, 40.0, step, state, CLAMPED_FLAG, SLEW_FLAG, out, flags)
    ref, clamped, slewed = _reference(x, -40.0, 40.0, step, 0.0)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
    assert np.all(out >= -40.0) and np.all(out <= 40.0)
    dv = np.abs(np.diff(np.concatenate(([0.0], out))))
    assert dv.max() <= step * (1 + 1e-12), f"slew {dv.max()} V/sample > {step}"
    np.testing.assert_array_equal((flags & CLAMPED_FLAG) != 0, clamped)
    np.testing.assert_array_equal((flags & SLEW_FLAG) != 0, slewed)
    assert state[0] == out[-1]


def test_block_processing_equals_per_sample():
    rng = np.random.default_rng(4)
    x = rng.normal(0.0, 30.0, 400)
    whole = LimiterStage(-20.0, 30.0, 2e5, FS)
    one = LimiterStage(-20.0, 30.0, 2e5, FS)
    out_w, f_w = np.empty_like(x), np.zeros(x.size, np.uint8)
    whole.process(x, out_w, f_w)
    out_1, f_1 = np.empty_like(x), np.zeros(x.size, np.uint8)
    for i in range(0, x.size, 7):
        one.process(x[i:i + 7], out_1[i:i + 7], f_1[i:i + 7])
    np.testing.assert_array_equal(out_w, out_1)
    np.testing.assert_array_equal(f_w, f_1)
    assert whole.last_v == one.last_v == out_w[-1]


def test_flags_are_or_ed_not_cleared():
    lim = LimiterStage(-1.0, 1.0, 1e9, FS)
    flags = np.full(3, telemetry.FLAG_ARMED, np.uint8)
    out = np.empty(3)
    lim.process(np.array([0.5, 2.0, -0.5]), out, flags)
    assert flags.tolist() == [1, 1 | CLAMPED_FLAG, 1]
    assert out.tolist() == [0.5, 1.0, -0.5]


def test_step_through_slew_limit_is_a_ramp():
    lim = LimiterStage(-40.0, 40.0, 4e5, FS)  # 20 V per sample
    out = np.empty(5)
    lim.process(np.full(5, 30.0), out)
    np.testing.assert_allclose(out, [20.0, 30.0, 30.0, 30.0, 30.0])


def test_reset_and_state():
    lim = LimiterStage(-5.0, 5.0, 1e3, 1e3, initial_v=2.0)
    assert lim.state.tolist() == [2.0] and lim.max_step_v == 1.0
    s = lim.state
    s[0] = 99.0
    assert lim.last_v == 2.0, "state must be a copy"
    lim.reset(-1.0)
    assert lim.last_v == -1.0
    with pytest.raises(ConfigError, match=r"initial_v: 6.0 V must be finite and inside \[-5.0, 5.0\]"):
        lim.reset(6.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"v_min": 1.0, "v_max": 1.0}, r"v_min: 1.0 V must be below v_max = 1.0 V"),
        ({"slew_v_per_s": 0.0}, r"slew_v_per_s: must be > 0 V/s, got 0.0"),
        ({"sample_rate_hz": float("nan")}, r"sample_rate_hz: must be a finite number, got nan"),
        ({"initial_v": 50.0}, r"initial_v: 50.0 V must be finite and inside"),
        ({"slew_flag": 256}, r"slew_flag: must be a uint8 bit mask"),
    ],
)
def test_invalid_parameters(kwargs, match):
    args = {"v_min": -1.0, "v_max": 1.0, "slew_v_per_s": 1.0, "sample_rate_hz": 1.0, **kwargs}
    with pytest.raises(ConfigError, match=match):
        LimiterStage(**args)


def test_shape_mismatch():
    lim = LimiterStage(-1.0, 1.0, 1.0, 1.0)
    with pytest.raises(ModelError, match="must equal the shape of x"):
        lim.process(np.zeros(3), np.zeros(4))
