"""Tests of piezo_hil.stages.lag: the amplifier lag per sample and its exact inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.stages.lag import LagStage, _lag_inverse_kernel_py, _lag_kernel_py, lag_inverse_kernel, lag_kernel, lag_rate

FS = 20000.0
TAU = 3.954801e-4


def _signal(n=3000, seed=2):
    return np.cumsum(np.random.default_rng(seed).normal(0.0, 1.0, n))


def test_a_step_is_the_sampled_exponential():
    """Independent formula: y[k+1] = 1 - exp(-(k + 1) dt / tau) for a unit step from rest."""
    lag = LagStage(TAU, FS)
    out = np.empty(200)
    lag.process(np.ones(200), out)
    k = np.arange(1, 201)
    np.testing.assert_allclose(out, -np.expm1(-k / (FS * TAU)), rtol=0, atol=1e-14)
    assert lag.rate == lag_rate(TAU, FS) == -math.expm1(-1.0 / (FS * TAU))


@pytest.mark.parametrize("y0", [0.0, 3.5, -12.0])
def test_the_inverse_after_the_lag_gives_the_input_back(y0):
    x = _signal()
    lag, inv = LagStage(TAU, FS, y0), LagStage(TAU, FS, y0, inverse=True)
    y, back = np.empty_like(x), np.empty_like(x)
    lag.process(x, y)
    inv.process(y, back)
    np.testing.assert_allclose(back, x, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(lag.state, inv.state)  # both end at the amplifier's output


def test_the_lag_after_the_inverse_gives_the_desired_output():
    w = _signal(seed=4)
    inv, lag = LagStage(TAU, FS, 1.0, inverse=True), LagStage(TAU, FS, 1.0)
    u, y = np.empty_like(w), np.empty_like(w)
    inv.process(w, u)
    lag.process(u, y)
    np.testing.assert_allclose(y, w, rtol=0, atol=1e-9)


@pytest.mark.parametrize("inverse", [False, True])
def test_block_equals_sample_by_sample_and_numba_equals_python(inverse):
    x = _signal(1000)
    whole, single = LagStage(TAU, FS, inverse=inverse), LagStage(TAU, FS, inverse=inverse)
    a, b = np.empty_like(x), np.empty_like(x)
    whole.process(x, a)
    for k in range(x.shape[0]):
        single.process(x[k:k + 1], b[k:k + 1])
    np.testing.assert_array_equal(a, b)
    (p,) = LagStage(TAU, FS, inverse=inverse).kernel_args
    c = np.empty_like(x)
    (_lag_inverse_kernel_py if inverse else _lag_kernel_py)(x, p.copy(), c)
    np.testing.assert_allclose(a, c, rtol=0, atol=1e-12)
    d = x.copy()
    (lag_inverse_kernel if inverse else lag_kernel)(d, p.copy(), d)  # in place
    np.testing.assert_array_equal(a, d)


def test_bind_moves_the_state_into_a_shared_array():
    lag = LagStage(TAU, FS, 2.0)
    big = np.zeros(7)
    lag.bind(big[2:5])
    assert big[4] == 2.0
    lag.process(np.array([3.0]), np.empty(1))
    assert big[4] == lag.state[0] != 2.0


@pytest.mark.parametrize("tau, fs, state, message", [
    (0.0, FS, 0.0, r"lag time_constant_s: must be a finite number > 0, got 0.0"),
    (math.nan, FS, 0.0, r"lag time_constant_s: .*nan"),
    (TAU, -1.0, 0.0, r"lag sample_rate_hz: must be a finite number > 0, got -1.0"),
    (TAU, FS, math.inf, r"lag state: must be finite, got inf"),
])
def test_bad_parameters_raise(tau, fs, state, message):
    with pytest.raises(ModelError, match=message):
        LagStage(tau, fs, state)
    with pytest.raises(ModelError, match="out: shape"):
        LagStage(TAU, FS).process(np.zeros(3), np.zeros(4))
