"""Tests of piezo_hil.stages.creep: the creep elements per sample against the numerics, and the inverse."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep import CreepModel, creep_final_state, creep_inverse_run, creep_run
from piezo_hil.stages.creep import CreepStage, _creep_inverse_kernel_py, _creep_kernel_py, creep_inverse_kernel, creep_kernel

FS = 20000.0
MODEL = CreepModel(fractions=(0.01, 0.03, 0.002), time_constants_s=(0.005, 0.1, 20.0))


def _signal(n=3000, seed=2):
    return np.cumsum(np.random.default_rng(seed).normal(0.0, 0.2, n))


@pytest.mark.parametrize("inverse", [False, True])
def test_the_stage_is_the_numerics(inverse):
    x = _signal()
    c0 = np.array([0.1, -0.2, 0.05])
    out = np.empty_like(x)
    stage = CreepStage(MODEL, FS, c0, inverse=inverse)
    stage.process(x, out)
    ref = (creep_inverse_run if inverse else creep_run)(x, 1.0 / FS, MODEL, c0)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
    s = ref if inverse else x
    np.testing.assert_allclose(stage.state, creep_final_state(s, 1.0 / FS, MODEL, c0), rtol=0, atol=1e-12)


def test_the_inverse_after_the_direct_model_gives_the_input_back_and_ends_in_its_state():
    s = _signal(seed=5)
    direct, inverse = CreepStage(MODEL, FS, [0.3, 0.0, -0.1]), CreepStage(MODEL, FS, [0.3, 0.0, -0.1], inverse=True)
    p, back = np.empty_like(s), np.empty_like(s)
    direct.process(s, p)
    inverse.process(p, back)
    np.testing.assert_allclose(back, s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(inverse.state, direct.state, rtol=0, atol=1e-12)


@pytest.mark.parametrize("inverse", [False, True])
def test_block_equals_sample_by_sample_and_numba_equals_python(inverse):
    x = _signal(800)
    whole, single = CreepStage(MODEL, FS, inverse=inverse), CreepStage(MODEL, FS, inverse=inverse)
    a, b = np.empty_like(x), np.empty_like(x)
    whole.process(x, a)
    for k in range(x.shape[0]):
        single.process(x[k:k + 1], b[k:k + 1])
    np.testing.assert_array_equal(a, b)
    (p,) = CreepStage(MODEL, FS, inverse=inverse).kernel_args
    c = np.empty_like(x)
    (_creep_inverse_kernel_py if inverse else _creep_kernel_py)(x, p.copy(), c)
    np.testing.assert_allclose(a, c, rtol=0, atol=1e-12)
    d = x.copy()
    (creep_inverse_kernel if inverse else creep_kernel)(d, p.copy(), d)
    np.testing.assert_array_equal(a, d)


def test_bad_inputs_raise():
    with pytest.raises(ModelError, match="model: expected a CreepModel, got tuple"):
        CreepStage((0.01,), FS)
    with pytest.raises(ModelError, match=r"creep sample_rate_hz: must be a finite number > 0, got 0"):
        CreepStage(MODEL, 0)
    with pytest.raises(ModelError, match=r"creep state: expected shape \(3,\), got \(2,\)"):
        CreepStage(MODEL, FS, [0.0, 0.0])
    with pytest.raises(ModelError, match=r"creep state: must be finite"):
        CreepStage(MODEL, FS, [0.0, np.nan, 0.0])
