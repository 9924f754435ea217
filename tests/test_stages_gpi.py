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
    _poly_kernel_py,
    gpi_inverse_kernel,
    poly_inverse_kernel,
    poly_kernel,
    poly_pack,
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
@pytest.mark.parametrize("poly", [(), (0.0015,), (-0.01,), (0.0015, 1e-4), (-0.002, 3e-4, 1e-6), (0.004, -1e-4, 2e-6, 1e-8)])
def test_poly_inverse_residual_is_machine_precision(kernel, poly):
    m = model(poly)
    pp = poly_pack(m)
    y = np.concatenate((np.linspace(-40.0, 40.0, 20001), np.random.default_rng(1).uniform(-30, 30, 5000)))
    q = np.empty_like(y)
    kernel(y, pp, q)
    assert np.abs(m.output_poly(q) - y).max() <= 1e-12 * 40.0
    np.testing.assert_allclose(q, m.inverse_output(y), rtol=0, atol=1e-12 * 40.0)  # the bracketed Newton's answer


@pytest.mark.parametrize("kernel", [poly_kernel, _poly_kernel_py], ids=["numba", "python"])
@pytest.mark.parametrize("poly", [(), (0.0015,), (-0.002, 3e-4, 1e-6)])
def test_poly_kernel_is_the_models_output_polynomial(kernel, poly):
    m = model(poly)
    q = np.linspace(-40.0, 40.0, 4001)
    out = np.empty_like(q)
    kernel(q, poly_pack(m), out)
    np.testing.assert_allclose(out, m.output_poly(q), rtol=0, atol=1e-12)
    back = np.empty_like(q)
    poly_inverse_kernel(out, poly_pack(m), back)
    np.testing.assert_allclose(back, q, rtol=0, atol=1e-9)  # inverse after direct: the input back


def test_the_pack_uses_the_analytic_inverse_where_there_is_one_and_a_checked_table_else():
    assert poly_pack(model(()))[0] == 1.0 and poly_pack(model((0.0015,)))[0] == 2.0
    pp = poly_pack(model((-0.002, 3e-4, 1e-6)))
    m = int(pp[8])
    assert pp[0] == 3.0 and 1 <= pp[7] <= 4 and int(pp[9 + m + 1]) >= 65 and pp.shape[0] == 9 + m + 2 + int(pp[9 + m + 1])


def test_a_nearly_flat_polynomial_is_refused_at_build_time():
    # P'(q) = 1 - 2 c q + 3 d q^2 has its minimum 1 - c^2 / (3 d) = 1e-10 at q = 18.3, inside the range:
    # P^-1 has a cube-root corner there that no table plus a few Newton steps makes exact
    d = 1e-3
    c = np.sqrt(3.0 * d * (1.0 - 1e-10))
    m = AsymmetricPIModel(model().pi, (-c, d), (-25.0, 25.0))
    with pytest.raises(ModelError, match=r"AsymmetricPIModel.poly: P\^-1 not within 1e-12 .*nearly flat"):
        poly_pack(m)


def test_numba_and_python_kernels_agree():
    m = model()
    stage = AsymmetricPIInverseStage(m)
    pp, rhz = stage.kernel_args
    y = desired()
    out_a, out_b = np.empty_like(y), np.empty_like(y)
    ra, rb = rhz.copy(), rhz.copy()
    gpi_inverse_kernel(y, pp, ra, out_a)
    _gpi_inverse_kernel_py(y, pp, rb, out_b)
    np.testing.assert_allclose(out_a, out_b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-12)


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
