"""Tests of piezo_hil.stages.gpi: the asymmetric PI inverse kernel and stage."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages.gpi import (
    AsymmetricPIInverseStage,
    _gpi_inverse_kernel_py,
    _poly_inverse_kernel_py,
    gpi_inverse_kernel,
    poly_inverse_kernel,
)


def model(poly=(0.0015, 1e-4)) -> AsymmetricPIModel:
    rng = np.random.default_rng(5)
    s = np.cumsum(np.concatenate(([0.25], rng.uniform(-0.01, 0.04, 14))))
    return AsymmetricPIModel(PIModel(np.arange(15) * 40.0 / 15, np.diff(s, prepend=0.0)), poly, (-25.0, 25.0))


def desired(n=4000, seed=3) -> np.ndarray:
    y = np.cumsum(np.random.default_rng(seed).normal(0.0, 1.0, n))
    return 30.0 * y / np.abs(y).max()  # beyond q_range too


@pytest.mark.parametrize("poly", [(), (0.0015,), (0.0015, 1e-4), (-0.002, 3e-4, 1e-6)])
@pytest.mark.parametrize("seed", range(3))
def test_stage_equals_numerics_and_direct_model_returns_input(poly, seed):
    m = model(poly)
    z0 = m.final_state(np.random.default_rng(seed).uniform(-40.0, 40.0, 40))
    y = desired(seed=seed)
    out = np.empty_like(y)
    AsymmetricPIInverseStage(m, z0).process(y, out)
    np.testing.assert_allclose(out, m.inverse_run(y, z0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.run(out, z0), y, rtol=0, atol=1e-9)


@pytest.mark.parametrize("kernel", [poly_inverse_kernel, _poly_inverse_kernel_py], ids=["numba", "python"])
def test_poly_inverse_residual_is_machine_precision(kernel):
    m = model((-0.002, 3e-4, 1e-6))
    stage = AsymmetricPIInverseStage(m)
    y = np.linspace(-40.0, 40.0, 20001)
    q = np.empty_like(y)
    kernel(y, stage._coeffs, stage._ends, q)
    assert np.abs(m.output_poly(q) - y).max() <= 1e-12 * 40.0


def test_numba_and_python_kernels_agree():
    m = model()
    stage = AsymmetricPIInverseStage(m)
    (rhz,) = stage._pi.kernel_args
    y = desired()
    out_a, out_b = np.empty_like(y), np.empty_like(y)
    za, zb = rhz[2].copy(), rhz[2].copy()
    gpi_inverse_kernel(y, stage._coeffs, stage._ends, rhz[0].copy(), rhz[1].copy(), za, out_a)
    _gpi_inverse_kernel_py(y, stage._coeffs, stage._ends, rhz[0].copy(), rhz[1].copy(), zb, out_b)
    np.testing.assert_allclose(out_a, out_b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(za, zb, rtol=0, atol=1e-12)


def test_block_equals_sample_by_sample_and_in_place():
    m = model()
    y = desired(2000)
    whole, single, blocks = (AsymmetricPIInverseStage(m) for _ in range(3))
    out_w = np.empty_like(y)
    whole.process(y, out_w)
    out_s = np.empty_like(y)
    for k in range(y.shape[0]):
        single.process(y[k : k + 1], out_s[k : k + 1])
    np.testing.assert_array_equal(out_s, out_w)
    buf = y.copy()
    for k in range(0, y.shape[0], 20):
        blocks.process(buf[k : k + 20], buf[k : k + 20])
    np.testing.assert_array_equal(buf, out_w)
    np.testing.assert_array_equal(whole.state, blocks.state)


def test_reset_matches_the_direct_state_and_bad_inputs_raise():
    m = model()
    z0 = m.final_state(np.array([30.0, -12.0, 5.0]))
    stage = AsymmetricPIInverseStage(m)
    stage.reset(z0)
    np.testing.assert_allclose(stage.state, m.pi.inverse_state(z0))
    with pytest.raises(ModelError, match="AsymmetricPIModel"):
        AsymmetricPIInverseStage(m.pi)
    with pytest.raises(ModelError, match="out: shape"):
        stage.process(np.zeros(3), np.zeros(4))
