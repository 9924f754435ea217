"""Tests of piezo_hil.stages.pi: the PI kernel and PIStage."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_hil.errors import ModelError
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages import PIStage
from piezo_hil.stages.pi import _pi_kernel_py, pi_kernel

BLOCK = 20  # samples per 1 ms block at 20 kHz, the daemon's shape


def model_15() -> PIModel:
    rng = np.random.default_rng(5)
    s = np.cumsum(np.concatenate(([0.25], rng.uniform(-0.01, 0.04, 14))))  # positive partial sums
    return PIModel(np.arange(15) * 40.0 / 15, np.diff(s, prepend=0.0))


def drive(n: int = 4_000, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 20_000.0
    return 40.0 * np.sin(2 * np.pi * 7.0 * t) + rng.normal(0.0, 2.0, n)


@pytest.mark.parametrize("kernel", [pi_kernel, _pi_kernel_py], ids=["numba", "python"])
def test_kernel_equals_numpy_reference(kernel):
    m = model_15()
    z0 = m.final_state(drive(300, seed=9))
    x = drive()
    state = z0.copy()
    out = np.empty_like(x)
    kernel(x, np.array(m.thresholds), np.array(m.weights), state, out)
    np.testing.assert_allclose(out, m.run(x, z0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(state, m.final_state(x, z0), rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(1, 10).flatmap(
        lambda n: st.tuples(
            st.lists(st.floats(0.01, 10.0), min_size=n - 1, max_size=n - 1),
            st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n),
            st.lists(st.floats(-100.0, 100.0), min_size=0, max_size=50),
        )
    )
)
def test_numba_and_python_kernels_agree(case):
    steps, h, x = case
    r = np.concatenate(([0.0], np.cumsum(steps)))
    h = np.array(h)
    x = np.array(x, dtype=np.float64)
    z_a, z_b = np.zeros(r.shape[0]), np.zeros(r.shape[0])
    out_a, out_b = np.empty_like(x), np.empty_like(x)
    pi_kernel(x, r, h, z_a, out_a)
    _pi_kernel_py(x, r, h, z_b, out_b)
    np.testing.assert_allclose(out_a, out_b, rtol=1e-15, atol=1e-12)
    np.testing.assert_array_equal(z_a, z_b)


def test_block_equals_sample_by_sample():
    m = model_15()
    x = drive(2_000)
    whole = PIStage(m)
    out_whole = np.empty_like(x)
    whole.process(x, out_whole)

    single = PIStage(m)
    out_single = np.empty_like(x)
    for k in range(x.shape[0]):
        single.process(x[k : k + 1], out_single[k : k + 1])
    np.testing.assert_array_equal(out_single, out_whole)

    blocks = PIStage(m)
    out_blocks = np.empty_like(x)
    for k in range(0, x.shape[0], BLOCK):
        blocks.process(x[k : k + BLOCK], out_blocks[k : k + BLOCK])
    np.testing.assert_array_equal(out_blocks, out_whole)
    np.testing.assert_array_equal(blocks.state, whole.state)


def test_uneven_blocks_match_model_run():
    m = model_15()
    x = drive(1_000)
    stage = PIStage(m)
    out = np.empty_like(x)
    cuts = [0, 1, 4, 37, 38, 500, 999, 1_000]
    for a, b in zip(cuts[:-1], cuts[1:]):
        stage.process(x[a:b], out[a:b])
    np.testing.assert_allclose(out, m.run(x), rtol=0, atol=1e-12)


def test_inverse_of_cancels_direct_from_matched_state():
    m = model_15()
    z = m.final_state(drive(500, seed=4))  # the actuator is mid-loop, not at rest
    plant = PIStage(m, z)
    comp = PIStage.inverse_of(m, z)
    assert comp.model == m.inverse()
    y_ref = 6.0 * np.sin(np.linspace(0.0, 8 * np.pi, 2_000)) + 1.0
    v = np.empty_like(y_ref)
    y = np.empty_like(y_ref)
    for k in range(0, y_ref.shape[0], BLOCK):
        comp.process(y_ref[k : k + BLOCK], v[k : k + BLOCK])
        plant.process(v[k : k + BLOCK], y[k : k + BLOCK])
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-9 * np.ptp(y_ref))
    # the two states stay matched
    np.testing.assert_allclose(comp.state, m.inverse_state(plant.state), rtol=0, atol=1e-9)


def test_inverse_of_defaults_to_rest():
    m = model_15()
    comp = PIStage.inverse_of(m)
    np.testing.assert_array_equal(comp.state, np.zeros(15))
    y_ref = np.linspace(0.0, 8.0, 200)
    v = np.empty_like(y_ref)
    comp.process(y_ref, v)
    np.testing.assert_allclose(m.run(v), y_ref, rtol=0, atol=1e-12)


def test_inverse_of_refuses_non_invertible_model():
    m = PIModel([0.0, 1.0], [0.5, -0.6])
    with pytest.raises(ModelError, match=r"partial sum S_1"):
        PIStage.inverse_of(m)


def test_state_is_a_copy_and_reset():
    m = model_15()
    stage = PIStage(m)
    x = drive(100)
    out = np.empty_like(x)
    stage.process(x, out)
    s = stage.state
    s[:] = 99.0
    assert not np.any(stage.state == 99.0)
    np.testing.assert_allclose(stage.state, m.final_state(x), atol=1e-12)
    assert stage.output() == pytest.approx(out[-1], abs=1e-12)
    stage.reset()
    np.testing.assert_array_equal(stage.state, np.zeros(15))
    z = m.final_state(x)
    stage.reset(z)
    z[:] = 0.0  # the stage keeps its own copy
    np.testing.assert_allclose(stage.state, m.final_state(x), atol=1e-12)


def test_process_leaves_input_and_allows_in_place():
    m = model_15()
    x = drive(200)
    keep = x.copy()
    out = np.empty_like(x)
    PIStage(m).process(x, out)
    np.testing.assert_array_equal(x, keep)
    PIStage(m).process(x, x)
    np.testing.assert_array_equal(x, out)


def test_constructor_and_process_validation():
    m = model_15()
    with pytest.raises(ModelError, match=r"model: expected a PIModel, got list"):
        PIStage([0.0, 1.0])
    with pytest.raises(ModelError, match=r"state: expected shape \(15,\), got \(3,\)"):
        PIStage(m, np.zeros(3))
    with pytest.raises(ModelError, match=r"state\[2\]: must be finite, got nan"):
        PIStage(m, np.array([0.0, 0.0, np.nan] + [0.0] * 12))
    stage = PIStage(m)
    with pytest.raises(ModelError, match=r"out: shape \(19,\) must equal the shape of x, \(20,\)"):
        stage.process(np.zeros(20), np.zeros(19))
    with pytest.raises(ModelError, match=r"state\[1\]: \|z_1 - z_0\| = 50.0 exceeds r_1 - r_0"):
        PIStage.inverse_of(m, np.array([0.0, 50.0] + [0.0] * 13))


def test_model_arrays_unchanged_by_stage():
    m = model_15()
    r, h = m.thresholds.copy(), m.weights.copy()
    stage = PIStage(m)
    stage.process(drive(100), np.empty(100))
    assert stage.model is m
    np.testing.assert_array_equal(m.thresholds, r)
    np.testing.assert_array_equal(m.weights, h)
